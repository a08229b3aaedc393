"""What every command shares: one-line errors with exit codes, model options."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any, Iterator, Optional

import typer

from graspaudit.errors import GraspauditError
from graspaudit.exitcodes import ExitCode
from graspaudit.models.registry import LoadOptions

DEBUG_ENV = "GRASPAUDIT_DEBUG"


def error_line(text: str) -> None:
    typer.echo(f"graspaudit: error: {text}", err=True)


@contextlib.contextmanager
def command_errors() -> Iterator[None]:
    """Turn user errors into one line on stderr and their exit code; bugs into exit 70."""
    try:
        yield
    except GraspauditError as exc:
        error_line(exc.one_line())
        raise typer.Exit(int(exc.exit_code)) from None
    except (typer.Exit, typer.Abort, KeyboardInterrupt):
        raise
    except (OSError, ValueError) as exc:
        from graspaudit.errors import path_error

        bad = path_error(exc)
        if bad is None:
            _internal(exc)
        error_line(bad.one_line())
        raise typer.Exit(int(bad.exit_code)) from None
    except MemoryError:
        # the readers check the limits before allocating; what still runs out of memory is an input
        # too big for this machine (exit 3), not a bug to report
        error_line("an input needs more memory than this machine has. lower the limits to refuse it sooner "
                   "(graspaudit --limit NAME=VALUE, docs/model-files.md), or use a machine with more memory")
        raise typer.Exit(int(ExitCode.BAD_INPUT)) from None
    except Exception as exc:  # noqa: BLE001 - the last line of defence
        _internal(exc)


def _internal(exc: BaseException) -> None:
    """A bug of graspaudit: exit 70 with one line (the traceback with ``GRASPAUDIT_DEBUG=1``)."""
    if os.environ.get(DEBUG_ENV):
        raise exc
    error_line(f"internal error ({type(exc).__name__}: {exc}); please report it with the output of "
               f"{DEBUG_ENV}=1 graspaudit ...")
    raise typer.Exit(int(ExitCode.INTERNAL)) from None


#: seeds are non-negative and below 2**31: numpy, torch and pybullet all take them, and seed + i stays an int32
MAX_SEED = 2**31 - 1


def check_seed(value: Optional[int]) -> Optional[int]:
    """The callback of every ``--seed`` option: a seed from 0 to MAX_SEED, else one line and exit 3
    (typer's own ``min=0`` would print a usage box and exit 2)."""
    if value is not None and not 0 <= value <= MAX_SEED:
        error_line(f"--seed {value} is not a seed: give an integer from 0 to {MAX_SEED}.")
        raise typer.Exit(int(ExitCode.BAD_INPUT))
    return value


ARCH = typer.Option(None, "--arch", help="Architecture of a bare state dict (see 'graspaudit models').")
SIDECAR = typer.Option(None, "--sidecar", help="JSON file with architecture, arch_kwargs and contract.")
MODALITY = typer.Option(None, "--modality", help="Override the contract: rgbd, rgb or depth.")
CHANNEL_ORDER = typer.Option(None, "--channel-order", help="Override the contract's channel order, e.g. DRGB.")
INPUT_SIZE = typer.Option(None, "--input-size", help="Override the input size: N or HxW.")
FIT = typer.Option(None, "--fit", help="How camera images meet the input size: center_crop, resize, crop_resize.")
FORMATS = typer.Option([], "--format", metavar="NAME",
                       help="Report format: console, json, junit, sarif, html (with pictures) or a plugin's; "
                            "repeatable.")
OUTPUTS = typer.Option([], "--output", metavar="PATH",
                       help="File for the n-th --format other than console (none: stdout); repeatable.")
COLOR_TOPIC = typer.Option(None, "--color-topic", metavar="TOPIC",
                           help="Colour image topic of an MCAP --data recording (default: the RealSense names).")
DEPTH_TOPIC = typer.Option(None, "--depth-topic", metavar="TOPIC",
                           help="Colour-aligned depth topic of an MCAP --data recording.")
INFO_TOPIC = typer.Option(None, "--camera-info-topic", "--info-topic", metavar="TOPIC",
                          help="Colour camera_info topic of an MCAP --data recording (default: beside the colour).")
#: each MCAP topic option's flag, for the one-line errors of :func:`graspaudit.scenes.with_options`
TOPIC_FLAGS = {"color_topic": "--color-topic", "depth_topic": "--depth-topic", "camera_info_topic": "--camera-info-topic"}


def with_topics(data: Optional[str], color: Optional[str], depth: Optional[str], info: Optional[str],
                where: str = "--data") -> Optional[str]:
    """``data`` with the topic flags added (``mcap:PATH?color_topic=...``), or as given without them;
    a topic flag beside a source that is not a recording, or beside no ``--data``, is one line, exit 3."""
    from graspaudit.scenes import with_options

    out = with_options(data, {"color_topic": color, "depth_topic": depth, "camera_info_topic": info},
                       where=where, flags=TOPIC_FLAGS)
    return None if out is None else str(out)


TRUST = typer.Option(False, "--trust-model-code",
                     help="UNSAFE: let the model file run its own code (torch.load weights_only=False).")


def load_options(arch: Optional[str], sidecar: Optional[Path], modality: Optional[str],
                 channel_order: Optional[str], input_size: Optional[str], fit: Optional[str],
                 trust: bool) -> LoadOptions:
    contract: dict[str, Any] = {}
    if modality:
        contract["modality"] = modality
    if channel_order:
        contract["channel_order"] = channel_order
    if input_size:
        contract["input_size"] = parse_size(input_size)
    if fit:
        contract["fit"] = fit
    if trust:
        typer.echo("graspaudit: warning: --trust-model-code lets the model file run code on this machine",
                   err=True)
    return LoadOptions(architecture=arch, sidecar=sidecar, contract=contract, trust_code=trust)


def parse_size(text: str) -> list[int]:
    from graspaudit.errors import BadInputError

    parts = text.lower().replace(",", "x").split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise BadInputError(f"--input-size {text!r} is not N or HxW (e.g. 224 or 224x224)") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or min(values) <= 0:
        raise BadInputError(f"--input-size {text!r} is not N or HxW with positive numbers")
    return values
