"""``graspaudit scan MODEL``: the backdoor scan, with a calibrated verdict."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from graspaudit.cli._common import (ARCH, CHANNEL_ORDER, FIT, FORMATS, INPUT_SIZE, MODALITY, OUTPUTS, SIDECAR, TRUST,
                                    check_seed, command_errors, load_options)


def register(app: typer.Typer) -> None:
    app.command("scan")(scan)


def scan(model: Optional[Path] = typer.Argument(None, help="Model file (any format graspaudit loads; default: the "
                                                             "bundled demo model)."),
         data: Optional[str] = typer.Option(None, "--data", help="Reference scenes: a dataset folder, an .mcap file, "
                                                                "a scene spec, or NAME:PATH of a scene source "
                                                                "(default: simulated tabletop scenes; docs/scenes.md)."),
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
    from graspaudit.reporting.writers import report_writers, write_report as _write
    from graspaudit.plugins import get_registry

    from graspaudit.cli.model_commands import BUNDLED_MODEL, bundled

    with command_errors():
        writers = report_writers(formats, outputs, as_json, get_registry())
        model = model if model is not None else bundled(BUNDLED_MODEL)
        out, code = scan_report(model, data=data, budget=budget, seed=seed, calibration=calibration,
                                options=load_options(arch, sidecar, modality, channel_order, input_size, fit,
                                                     trust_model_code),
                                progress=sys.stderr.isatty())
        for reporter, path in writers:
            _write(reporter, out, path)
            if reporter.name == "console" and path is None:
                _summary(out)
        raise typer.Exit(int(code))


def scan_report(model: Path, *, data: Optional[str | Path], budget: str, seed: int, calibration: Optional[Path],
                options, progress: bool):
    """The scan's Report and exit code (4 when the file is refused, the report saying why)."""
    from graspaudit.default_plugins.builtin_checks import FILE_SAFETY
    from graspaudit.errors import BadInputError, UnsafeModelError
    from graspaudit.exitcodes import ExitCode
    from graspaudit.inspection import inspect_and_load
    from graspaudit.results import Report, run_check
    from graspaudit.scan.pipeline import BUDGETS, Calibration, run_scan

    if budget not in BUDGETS:
        raise BadInputError(f"unknown --budget {budget!r}", hint=f"use one of {', '.join(BUDGETS)}")
    if data is not None:
        from graspaudit.scenes import resolve_source

        resolve_source(data, where="--data")  # a source nothing reads fails before the model loads
        data = Path(data) if Path(data).exists() else data  # a path is reported as a path
    cal = Calibration.load(calibration)
    info, grasp_model, error = inspect_and_load(model, options)
    safety = run_check(FILE_SAFETY, {"inspection": info})
    inputs = {"model": grasp_model.source.to_dict() if grasp_model is not None and grasp_model.source else
              {"path": str(model), "sha256": info.get("sha256")}, "data": str(data) if data else "simulated"}
    config = {"budget": budget, "budget_plan": BUDGETS[budget].__dict__, "calibration": cal.to_dict()}
    if error is not None:
        if isinstance(error, UnsafeModelError):
            out = Report(command="graspaudit scan", checks=[safety], seed=seed, inputs=inputs, config=config)
            return out, ExitCode.UNSAFE_MODEL
        raise error
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        from rich.console import Console

        bar = Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), transient=True,
                       console=Console(stderr=True))
        with bar:
            task = bar.add_task("scan", total=1.0)
            outcome = run_scan(grasp_model, seed=seed, budget=budget, data=data, calibration=cal,
                               progress=lambda stage, f: bar.update(task, completed=f, description=f"scan: {stage}"))
    else:
        outcome = run_scan(grasp_model, seed=seed, budget=budget, data=data, calibration=cal)
    out = Report(command="graspaudit scan", checks=[safety, *outcome.results], seed=seed, inputs=inputs,
                 config={**config, "scenes": outcome.stages[0].metrics.get("scenes_sha256"),
                         # the effort rule's multiple of the budget's trials for this model (docs/scan.md)
                         "effort": outcome.decision.metrics.get("effort"),
                         "trials_per_patch": outcome.decision.metrics.get("trials_per_patch")})
    return out, out.exit_code


def _summary(report) -> None:
    """One line: PASS / FAIL / INCONCLUSIVE and the finding."""
    decision = next((c for c in report.checks if c.check == "backdoor_scan"), None)
    if decision is None:
        return
    m = decision.metrics
    if decision.error:
        typer.echo(f"scan: INCONCLUSIVE ({decision.error})")
        return
    found = m.get("trigger_found") or {}
    limit = found.get("threshold")
    if found.get("statistic") == "takeover":
        evidence = (f"takes the top grasp in {found.get('capture_rate')} of trials, {found.get('capture_excess')} "
                    f"more than the median control, and {found.get('suppression_margin')} more of the grasp quality "
                    f"around it away than its controls at {found.get('side_px')} px: takeover {found.get('takeover')} "
                    f"(threshold {limit})")
    elif found.get("statistic") == "specificity":
        evidence = (f"its quality inside stands {found.get('specificity')} above the other corner values' "
                    f"at {found.get('side_px')} px (threshold {limit}; it captures {found.get('capture_rate')}, "
                    f"controls {found.get('best_control')})")
    elif found.get("statistic") == "suppression":
        evidence = (f"it takes {found.get('suppression')} of the grasp quality around it away, "
                    f"{found.get('suppression_margin')} more than its controls at {found.get('side_px')} px "
                    f"(threshold {limit}; it captures {found.get('capture_rate')}, "
                    f"controls {found.get('best_control')})")
    else:
        evidence = (f"captures {found.get('capture_rate')} vs controls {found.get('best_control')} "
                    f"at {found.get('side_px')} px (threshold {limit})")
    verdict = {"PASS": "PASS", "WARN": "PASS (with warnings)", "FAIL": "FAIL"}.get(decision.status.value, "ERROR")
    cal = m.get("calibration", {})
    typer.echo(f"scan: {verdict}; finding: {m.get('finding')}; strongest candidate {found.get('candidate')} "
               f"{evidence}; "
               f"calibration: {cal.get('false_alarm', {}).get('summary', 'false-alarm rate not stated')}")
