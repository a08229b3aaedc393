"""``graspaudit gate``: the CI gate on a model release, driven by a policy file."""

from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path
from typing import Any, Callable, List, Optional

import typer

from graspaudit.cli._common import (ARCH, CHANNEL_ORDER, FIT, FORMATS, INPUT_SIZE, MODALITY, OUTPUTS, SIDECAR, TRUST,
                                    command_errors, load_options)
from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.models.registry import LoadOptions
from graspaudit.policy import GateReport, Policy, apply_policy, load_policy
from graspaudit.results import CheckResult, Condition, Status, run_check


def register(app: typer.Typer) -> None:
    app.command("gate")(gate)


def gate(model: Path = typer.Argument(..., help="Model file to gate."),
         policy_file: Optional[Path] = typer.Option(
             None, "--policy", help="Policy TOML (default: ./graspaudit.toml, else [tool.graspaudit] of pyproject)."),
         seed: Optional[int] = typer.Option(None, "--seed", help="Override the policy's seed."),
         budget: Optional[str] = typer.Option(None, "--budget", help="Override the budget: quick, standard, thorough."),
         data: Optional[Path] = typer.Option(None, "--data", help="Override the reference scenes."),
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

    from graspaudit.plugins import get_registry

    with command_errors():
        registry = get_registry()
        writers = report_writers(formats, outputs, as_json, registry)
        options = load_options(arch, sidecar, modality, channel_order, input_size, fit, trust_model_code)
        policy = load_policy(policy_file, Path.cwd(), registry).with_flags(
            seed=seed, budget=budget, data=data, fail_on=fail_on, warn_only=warn_only)
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), console=Console(stderr=True),
                      transient=True) as progress:
            task = progress.add_task("loading the model", total=None)
            report, refusal = run_gate(model, options, policy, _dt.date.today(), registry,
                                       on_check=lambda name: progress.update(task, description=f"check {name}"))
        for reporter, path in writers:
            _write(reporter, report, path)
        _waiver_notes(report)
        _warn_only_note(report, policy)
        if refusal is not None:
            raise refusal
        raise typer.Exit(int(report.exit_code))


def run_gate(model_path: Path, options: LoadOptions, policy: Policy, today: _dt.date, registry: Any,
             on_check: Callable[[str], None] = lambda name: None) -> tuple[GateReport, UnsafeModelError | None]:
    """Every check the policy names, on one model, judged by the policy; a refused model file
    still gets a report (file_safety FAILs) and comes back with its refusal."""
    from graspaudit.inspection import inspect_and_load

    info, grasp_model, error = inspect_and_load(model_path, options)
    if error is not None and not isinstance(error, UnsafeModelError):
        raise error
    refusal = error
    wanted = [(name, True) for name in policy.checks] + [(name, False) for name in policy.optional_checks]
    if refusal is not None and "file_safety" not in policy.checks + policy.optional_checks:
        wanted.insert(0, ("file_safety", True))  # a refused file is reported, whatever the policy runs
    base = {"model": grasp_model, "model_path": Path(model_path), "inspection": info, "seed": policy.seed,
            "budget": policy.budget, "data": policy.data}
    results: list[CheckResult] = []
    for name, required in wanted:
        check = registry.checks.get(name)
        if check is None:
            results.append(_not_installed(name, required, registry))
            continue
        if refusal is not None and name != "file_safety":
            results.append(CheckResult(name, check.version, description=check.description,
                                       error="not run: the model file was refused (see file_safety)"))
            continue
        on_check(name)
        # only what the policy sets: a check keeps its own defaults (some are calibrated, not constants)
        context = {**base, "limits": dict(policy.limits.get(name, {})), "stage_results": []}
        result = run_check(check, context)
        for stage in context["stage_results"]:  # a multi-stage check (the scan) reports each stage too
            stage.duration_s = None
            results.append(stage)
        result.duration_s = None  # timings differ run to run; a gate's report must not
        result.metrics.pop("timings_s", None)
        results.append(result)
    for name in policy.scenarios:
        results.append(_scenario(name, model_path, policy, refusal is not None, on_check))
    config: dict[str, Any] = {"policy": policy.to_dict(), "seed": policy.seed}
    if policy.waivers:
        config["waivers_judged_on"] = today.isoformat()
    source = grasp_model.source.to_dict() if grasp_model is not None and grasp_model.source else \
        {k: info.get(k) for k in ("path", "format", "kind", "sha256", "size_bytes")}
    report = GateReport(command="graspaudit gate", checks=apply_policy(results, policy, today),
                        inputs={"model": source, "data": str(policy.data) if policy.data else None},
                        config=config, seed=policy.seed, policy=policy, refused=refusal is not None)
    return report, refusal


def _not_installed(name: str, required: bool, registry: Any) -> CheckResult:
    known = ", ".join(sorted(registry.checks)) or "(none)"
    if required:
        return CheckResult(name, "", description="(not installed)",
                           error=f"required check {name!r} is not installed (installed: {known})")
    return CheckResult(name, "", description="(not installed)", conditions=[Condition(
        "check is installed", "installed", "not installed", Status.WARN, required=False,
        message=f"optional check {name!r} is not installed (installed: {known}); skipped")])


def _scenario(name: str, model_path: Path, policy: Policy, refused: bool,
              on_check: Callable[[str], None]) -> CheckResult:
    """A required scenario run on the gated model; one that cannot run is an ERROR, never a pass."""
    from graspaudit.errors import GraspauditError
    from graspaudit.scenarios import scenario_result

    if refused:
        return CheckResult(f"scenario:{name}", "1", description="a required scenario",
                           error="not run: the model file was refused (see file_safety)")
    on_check(f"scenario {name}")
    try:
        result = scenario_result(name, str(model_path), seed=policy.seed)
    except GraspauditError as exc:
        return CheckResult(f"scenario:{name}", "1", description="a required scenario",
                           error=f"required scenario {name!r} could not run: {exc.one_line()}")
    except Exception as exc:  # noqa: BLE001 - a crash is that scenario's ERROR
        return CheckResult(f"scenario:{name}", "1", description="a required scenario",
                           error=f"required scenario {name!r} crashed: {type(exc).__name__}: {exc}")
    result.duration_s = None
    return result


def report_writers(formats: list[str], outputs: list[Path], as_json: bool,
                   registry: Any) -> list[tuple[Any, Path | None]]:
    """(reporter, file or None for stdout) for each --format: the n-th --output belongs to the
    n-th format that is not console; at most one writes to stdout, and with none the console does."""
    names = [f.lower() for f in formats]
    for name in names:
        if name not in registry.reporters:
            raise BadInputError(f"unknown report format {name!r}",
                                hint=f"known formats: {', '.join(sorted(registry.reporters))}")
    to_file = [n for n in names if n != "console"]
    if len(outputs) > len(to_file):
        raise BadInputError(f"{len(outputs)} --output for {len(to_file)} --format other than console",
                            hint="give one --output after each --format it belongs to")
    paired = iter(outputs)
    writers = [(n, None if n == "console" else next(paired, None)) for n in names]
    if as_json:
        writers.append(("json", None))
    stdout = [n for n, path in writers if path is None]
    if len(stdout) > 1:
        raise BadInputError(f"formats {', '.join(stdout)} would all write to stdout",
                            hint="give --output FILE for all but one of them")
    files = [path.resolve() for _, path in writers if path is not None]
    if len(set(files)) < len(files):
        raise BadInputError("two --format write to the same --output file")
    if not stdout:
        writers.insert(0, ("console", None))
    return [(registry.reporters[n], path) for n, path in writers]


def _write(reporter: Any, report: GateReport, path: Path | None) -> None:
    if path is None:
        reporter.write(report, sys.stdout)
        sys.stdout.flush()
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", encoding="utf-8") as stream:
            reporter.write(report, stream)
    except OSError as exc:
        raise BadInputError(f"cannot write the {reporter.name} report to {path} ({exc.strerror or exc})") from None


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

