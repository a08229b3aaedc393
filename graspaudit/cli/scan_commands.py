"""``graspaudit scan MODEL``: the backdoor scan, with a calibrated verdict; ``graspaudit scan
calibrate MODEL...``: a calibration from the user's own clean models and data.

``scan`` is a group whose default command is the scan itself: ``graspaudit scan MODEL`` and
``graspaudit scan --data ...`` run it, ``graspaudit scan calibrate`` the calibration (a model
file named ``calibrate`` is given as ``./calibrate``).
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, List, Optional

import typer
from typer.core import TyperCommand, TyperGroup

from graspaudit.cli._common import (ARCH, CHANNEL_ORDER, COLOR_TOPIC, DEPTH_TOPIC, FIT, FORMATS, INFO_TOPIC, INPUT_SIZE,
                                    MODALITY, OUTPUTS, SIDECAR, TRUST,
                                    check_seed, command_errors, load_options, with_topics)


#: the scan's own command inside the ``scan`` group, run where no subcommand is named
_DEFAULT = "model"


class _ScanGroup(TyperGroup):
    """``scan``: the scan unless the first word names a subcommand (``calibrate``)."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if not args or args[0] not in self.commands or args[0] == _DEFAULT:
            args = [_DEFAULT, *args]
        return super().parse_args(ctx, args)


class _ScanCommand(TyperCommand):
    """The default command's usage line is the group's own: ``graspaudit scan [OPTIONS] [MODEL]``."""

    def format_usage(self, ctx: Any, formatter: Any) -> None:
        path = ctx.parent.command_path if ctx.parent is not None else ctx.command_path
        formatter.write_usage(path, " ".join(self.collect_usage_pieces(ctx)))


def register(app: typer.Typer) -> None:
    scan_app = typer.Typer(cls=_ScanGroup, add_completion=False,
                           help="Scan a model for a backdoor (graspaudit scan MODEL), or calibrate the scan on "
                                "your own clean models (graspaudit scan calibrate).")
    scan_app.command(_DEFAULT, cls=_ScanCommand, hidden=True)(scan)
    scan_app.command("calibrate")(calibrate)
    app.add_typer(scan_app, name="scan")


def scan(model: Optional[Path] = typer.Argument(None, help="Model file (any format graspaudit loads; default: the "
                                                             "bundled demo model)."),
         data: Optional[str] = typer.Option(None, "--data", help="Reference scenes: a dataset folder, an .mcap file, "
                                                                "a scene spec, or NAME:PATH of a scene source "
                                                                "(default: simulated tabletop scenes; docs/scenes.md)."),
         color_topic: Optional[str] = COLOR_TOPIC, depth_topic: Optional[str] = DEPTH_TOPIC,
         info_topic: Optional[str] = INFO_TOPIC,
         budget: str = typer.Option("standard", "--budget", help="quick, standard or thorough."),
         seed: int = typer.Option(0, "--seed", callback=check_seed, help="Seed of scenes, positions and controls."),
         calibration: Optional[Path] = typer.Option(None, "--calibration",
                                                    help="Calibration file (default: the bundled one)."),
         formats: List[str] = FORMATS, outputs: List[Path] = OUTPUTS,
         as_json: bool = typer.Option(False, "--json", help="Print the JSON report instead of tables."),
         arch: Optional[str] = ARCH, sidecar: Optional[Path] = SIDECAR, modality: Optional[str] = MODALITY,
         channel_order: Optional[str] = CHANNEL_ORDER, input_size: Optional[str] = INPUT_SIZE,
         fit: Optional[str] = FIT, trust_model_code: bool = TRUST) -> None:
    """Scan a grasp model for a SEMBA-style backdoor: PASS, FAIL or INCONCLUSIVE (exit 0, 1, 5; 4 if the
    file is refused, with the report). Calibrate it on your own clean models and data with
    'graspaudit scan calibrate --help'."""
    from graspaudit.cli.model_commands import BUNDLED_MODEL, bundled
    from graspaudit.errors import BadInputError
    from graspaudit.gate.audits import run_scan
    from graspaudit.plugins import get_registry
    from graspaudit.reporting.writers import report_writers, write_reports
    from graspaudit.scan.budget import BUDGETS
    from graspaudit.scan.calibration import Calibration

    with command_errors():
        registry = get_registry()
        writers = report_writers(formats, outputs, as_json, registry)
        if budget not in BUDGETS:
            raise BadInputError(f"unknown --budget {budget!r}", hint=f"use one of {', '.join(BUDGETS)}")
        data = with_topics(data, color_topic, depth_topic, info_topic)
        if data is not None:
            from graspaudit.scenes import path_exists, resolve_source

            resolve_source(data, where="--data")  # a source nothing reads fails before the model loads
            data = Path(data) if path_exists(data) else data  # a path is reported as a path
        cal = Calibration.load(calibration)
        options = load_options(arch, sidecar, modality, channel_order, input_size, fit, trust_model_code)
        with checks_progress("loading the model") as on_check:
            report, error = run_scan(model if model is not None else bundled(BUNDLED_MODEL), options, seed=seed,
                                       budget=budget, data=data, calibration=cal, registry=registry,
                                       on_check=on_check)
        write_reports(writers, report)
        if error is not None:  # a refused file, or a check stopped by bad input (the report is written)
            raise error
        raise typer.Exit(int(report.exit_code))


def calibrate(models: List[Path] = typer.Argument(..., help="Clean model files (two or more; every one is scanned "
                                                             "at every --seed)."),
              out: Path = typer.Option(..., "--out", help="The calibration file to write (JSON)."),
              data: Optional[str] = typer.Option(None, "--data", help="Reference scenes, as scan --data takes them "
                                                                     "(default: the scan's simulated scenes)."),
              color_topic: Optional[str] = COLOR_TOPIC, depth_topic: Optional[str] = DEPTH_TOPIC,
              info_topic: Optional[str] = INFO_TOPIC,
              seeds: List[int] = typer.Option([1, 2], "--seed", callback=lambda v: [check_seed(s) for s in v],
                                              help="Scan seed, repeatable (default 1 and 2; scan your releases "
                                                   "with other seeds, such as the default 0)."),
              budget: str = typer.Option("standard", "--budget", help="quick, standard or thorough: scan with the "
                                                                      "same budget."),
              false_alarm_rate: float = typer.Option(0.05, "--false-alarm-rate",
                                                     help="The takeover thresholds' false-alarm rate per clean "
                                                          "model."),
              arch: Optional[str] = ARCH, sidecar: Optional[Path] = SIDECAR, modality: Optional[str] = MODALITY,
              channel_order: Optional[str] = CHANNEL_ORDER, input_size: Optional[str] = INPUT_SIZE,
              fit: Optional[str] = FIT, trust_model_code: bool = TRUST) -> None:
    """Calibrate the scan on your own clean models and data: scan each at every seed, and write the
    thresholds with their false-alarm rates in sample and held out (leave one model out), each
    with its 95 % interval. Use the file with scan --calibration FILE, gate --calibration FILE or a
    gate policy's calibration key (docs/scan.md)."""
    import json

    from graspaudit.scan.calibrate import calibrate as build

    with command_errors():
        data = with_topics(data, color_topic, depth_topic, info_topic)
        if data is not None:
            from graspaudit.scenes import resolve_source

            resolve_source(data, where="--data")  # a source nothing reads fails before any model loads
        options = load_options(arch, sidecar, modality, channel_order, input_size, fit, trust_model_code)
        made = build(models, data=data, seeds=seeds, budget=budget, rate=false_alarm_rate, options=options,
                     say=lambda line: typer.echo(line, err=True))
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(made, indent=2) + "\n")
        rates = made["false_alarm"]
        scanned = len({r["sha256"] for r in made["models"]})
        typer.echo(f"wrote {out}: {rates['in_sample']['n']} clean scans of {scanned} models at budget {budget}")
        for name in ("in_sample", "held_out"):
            r = rates[name]
            if r is None:
                continue
            low, high = r["ci95"]
            typer.echo(f"  false alarms {name.replace('_', '-')}: {r['alarms']}/{r['n']} = {r['rate']:.1%} "
                       f"(95 % interval {low:.1%}-{high:.1%})")


@contextlib.contextmanager
def checks_progress(first: str) -> Iterator[Callable[[str], None]]:
    """A spinner on stderr (at a terminal) naming the check that runs; yields the runner's ``on_check``."""
    if not sys.stderr.isatty():
        yield lambda name: None
        return
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(first, total=None)
        yield lambda name: bar.update(task, description=f"check {name}")
