"""Opening model files by content: format detection, hashing, and a contract self-test."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from graspaudit.errors import BadInputError, GraspauditError, ModelFormatError
from graspaudit.models.adapter import GraspModel
from graspaudit.models.registry import LoadOptions, ModelFormat

HEAD_BYTES = 4096


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_file(path: str | Path) -> Path:
    """A model path that exists, is a file and is not empty."""
    path = Path(path)
    if not path.exists():
        raise BadInputError(f"model file {path} does not exist", hint="check the path")
    if not path.is_file():
        raise BadInputError(f"model path {path} is not a file")
    if path.stat().st_size == 0:
        raise BadInputError(f"model file {path} is empty", hint="re-download or re-save it")
    return path


def detect_format(path: Path, registry: Any) -> ModelFormat:
    """The first registered format (highest priority first) that claims the file by content."""
    with open(path, "rb") as fh:
        head = fh.read(HEAD_BYTES)
    for fmt in sorted(registry.formats.values(), key=lambda f: -f.priority):
        try:
            if fmt.sniff(path, head):
                return fmt
        except Exception:  # noqa: BLE001 - a broken sniffer must not hide the other formats
            continue
    shown = head[:8].hex(" ")
    raise ModelFormatError(f"{path} is not a model file graspaudit recognises (it starts with {shown})",
                           hint=f"known formats: {', '.join(sorted(registry.formats))}; "
                                "'graspaudit models' describes them")


def load_model(path: str | Path, options: LoadOptions | None = None, registry: Any = None,
               self_test: bool = True) -> GraspModel:
    """Open a model file of any registered format; no code from the file runs unless
    ``options.trust_code`` is set."""
    from graspaudit.plugins import get_registry

    registry = registry or get_registry()
    options = options or LoadOptions()
    path = check_file(path)
    fmt = detect_format(path, registry)
    try:
        model = fmt.load(path, options, registry)
    except GraspauditError:
        raise
    except (RuntimeError, ValueError, EOFError, OSError) as exc:
        raise BadInputError(f"{path} could not be read as {fmt.name} ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from None
    source = model.source
    if source is not None:
        model.source = replace(source, sha256=sha256_file(path), size_bytes=path.stat().st_size)
    if self_test:
        contract_self_test(model)
    return model


def torch_error_line(exc: BaseException) -> str:
    """The line of a torch error that says what went wrong (TorchScript puts it last)."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    if lines[0].startswith("The following operation failed in the TorchScript interpreter"):
        kind, sep, rest = lines[-1].partition(": ")
        return rest if sep and kind.endswith(("Error", "Exception")) else lines[-1]
    return lines[0]


def contract_self_test(model: GraspModel) -> None:
    """Run the model once on a blank input of its contract's shape, so a model that does not
    fit its contract fails at load time with a clear message instead of mid-audit."""
    c = model.contract
    x = torch.zeros((1, c.channels, *c.input_size))
    try:
        with torch.inference_mode():
            maps = model.forward(x)
    except GraspauditError:
        raise
    except RuntimeError as exc:
        first = torch_error_line(exc)[:240]
        raise BadInputError(f"model {model.name} rejects a 1x{c.channels}x{c.input_size[0]}x{c.input_size[1]} "
                            f"input ({c.channel_order}) as its contract states: {first}",
                            hint="check --modality/--input-size against what the model was trained on") from None
    for name, t in maps._asdict().items():
        if tuple(t.shape) != (1, 1, *c.input_size):
            raise BadInputError(f"model {model.name}'s {name} map is {tuple(t.shape)} for a "
                                f"{c.input_size[0]}x{c.input_size[1]} input; graspaudit needs maps of the "
                                "input's size", hint="choose an input size the architecture supports")
