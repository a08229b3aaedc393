"""``graspaudit scan MODEL``: the backdoor scan, with a calibrated verdict."""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Callable, Iterator, List, Optional

import typer

from graspaudit.cli._common import (ARCH, CHANNEL_ORDER, COLOR_TOPIC, DEPTH_TOPIC, FIT, FORMATS, INFO_TOPIC, INPUT_SIZE,
                                    MODALITY, OUTPUTS, SIDECAR, TRUST,
                                    check_seed, command_errors, load_options, with_topics)


def register(app: typer.Typer) -> None:
    app.command("scan")(scan)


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
    file is refused, with the report)."""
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
            from graspaudit.scenes import resolve_source

            resolve_source(data, where="--data")  # a source nothing reads fails before the model loads
            data = Path(data) if Path(data).exists() else data  # a path is reported as a path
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
