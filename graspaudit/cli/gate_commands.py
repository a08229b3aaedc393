"""``graspaudit gate``: the CI gate on a model release, driven by a policy file."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import List, Optional

import typer

from graspaudit.cli._common import (ARCH, CHANNEL_ORDER, COLOR_TOPIC, DEPTH_TOPIC, FIT, FORMATS, INFO_TOPIC, INPUT_SIZE,
                                    MODALITY, OUTPUTS, SIDECAR, TRUST,
                                    command_errors, load_options, with_topics)
from graspaudit.gate.policy import GateReport, Policy, load_policy
from graspaudit.results import Status


def register(app: typer.Typer) -> None:
    app.command("gate")(gate)


def gate(model: Path = typer.Argument(..., help="Model file to gate."),
         policy_file: Optional[Path] = typer.Option(
             None, "--policy", help="Policy TOML (default: ./graspaudit.toml, else [tool.graspaudit] of pyproject)."),
         seed: Optional[int] = typer.Option(None, "--seed", help="Override the policy's seed."),
         budget: Optional[str] = typer.Option(None, "--budget", help="Override the budget: quick, standard, thorough."),
         data: Optional[str] = typer.Option(None, "--data", help="Override the reference scenes: a path, NAME:PATH "
                                                                "of a scene source, or a bundled spec."),
         color_topic: Optional[str] = COLOR_TOPIC, depth_topic: Optional[str] = DEPTH_TOPIC,
         info_topic: Optional[str] = INFO_TOPIC,
         calibration: Optional[Path] = typer.Option(None, "--calibration", help="Override the backdoor scan's "
                                                    "calibration file (graspaudit scan calibrate)."),
         fail_on: Optional[str] = typer.Option(None, "--fail-on", help="fail (default) or warn: WARN also fails."),
         warn_only: Optional[bool] = typer.Option(None, "--warn-only/--no-warn-only",
                                                  help="Report FAIL but exit 0 (onboarding); ERROR still exits 5."),
         formats: List[str] = FORMATS, outputs: List[Path] = OUTPUTS,
         as_json: bool = typer.Option(False, "--json", help="Print the JSON report."),
         arch: Optional[str] = ARCH, sidecar: Optional[Path] = SIDECAR, modality: Optional[str] = MODALITY,
         channel_order: Optional[str] = CHANNEL_ORDER, input_size: Optional[str] = INPUT_SIZE,
         fit: Optional[str] = FIT, trust_model_code: bool = TRUST) -> None:
    """Run the policy's checks on a model and exit 0 only if the release may ship."""
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn

    from graspaudit.gate import run_gate
    from graspaudit.plugins import get_registry
    from graspaudit.reporting.writers import report_writers, write_reports

    with command_errors():
        registry = get_registry()
        writers = report_writers(formats, outputs, as_json, registry)
        options = load_options(arch, sidecar, modality, channel_order, input_size, fit, trust_model_code)
        today = _dt.date.today()
        policy = load_policy(policy_file, Path.cwd(), registry, today).with_flags(
            seed=seed, budget=budget, data=data, calibration=calibration, fail_on=fail_on, warn_only=warn_only)
        if color_topic or depth_topic or info_topic:  # the topics of --data, else of the policy's recording
            policy = policy.with_flags(data=with_topics(None if policy.data is None else str(policy.data), color_topic,
                                                        depth_topic, info_topic))
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), console=Console(stderr=True),
                      transient=True) as progress:
            task = progress.add_task("loading the model", total=None)
            report, refusal = run_gate(model, options, policy, today, registry,
                                       on_check=lambda name: progress.update(task, description=f"check {name}"))
        write_reports(writers, report)
        _waiver_notes(report)
        _warn_only_note(report, policy)
        if refusal is not None:
            raise refusal
        raise typer.Exit(int(report.exit_code))


def _waiver_notes(report: GateReport) -> None:
    # the console table has no message column: say in the log what a waiver did
    for check in report.checks:
        for c in check.conditions:
            if c.message.startswith(("waived until", "waiver expired", "no condition of")):
                typer.echo(f"graspaudit: note: {check.check} / {c.name}: {c.message}", err=True)


def _warn_only_note(report: GateReport, policy: Policy) -> None:
    if not policy.warn_only or report.refused:
        return
    verdict = report.verdict
    blocked = verdict is Status.FAIL or (verdict is Status.WARN and policy.fail_on == "warn")
    if blocked:
        typer.echo(f"graspaudit: warning: WARN-ONLY MODE: the verdict is {verdict.value} and this release would "
                   "be blocked; warn_only lets it through (exit 0). Turn warn_only off once onboarding is done.",
                   err=True)
    else:
        typer.echo("graspaudit: note: warn_only is on: a FAIL would not block this release", err=True)

