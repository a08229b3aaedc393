"""``graspaudit scenario``: list, show, run and export scenarios (docs/scenarios.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, List, Optional

import typer

from graspaudit.cli._common import command_errors
from graspaudit.errors import BadInputError

scenario_app = typer.Typer(help="Scenarios: a scene, a model, grasp policies and pass conditions in one file.",
                           no_args_is_help=True)

RATES = ("nd_acc", "ch_rate", "gs_rate")
LABELS = {"nd_acc": "ND-ACC", "ch_rate": "CH-Rate", "gs_rate": "GS-Rate", "latency_ms": "latency ms"}


def register(app: typer.Typer) -> None:
    app.add_typer(scenario_app, name="scenario")


@scenario_app.command("list")
def list_scenarios() -> None:
    """List the bundled scenarios."""
    from graspaudit.scenarios.spec import bundled_scenarios, first_comment

    with command_errors():
        for name, path in bundled_scenarios().items():
            typer.echo(f"{name:<20} {first_comment(path)}")


@scenario_app.command("show")
def show(scenario: str = typer.Argument(..., help="Scenario name (graspaudit scenario list) or file."),
         as_json: bool = typer.Option(False, "--json", help="Print the validated scenario as JSON.")) -> None:
    """Validate a scenario and show what it runs."""
    from graspaudit.scenarios.runner import choose_model
    from graspaudit.scenarios.spec import load_scenario

    with command_errors():
        sc = load_scenario(scenario)
        model, reason = choose_model(sc)
        if as_json:
            typer.echo(json.dumps({**sc.to_dict(), "model_resolved": str(model), "model_chosen": reason}, indent=2))
            return
        typer.echo(f"{sc.name} ({sc.path})")
        if sc.description:
            typer.echo(f"  {sc.description}")
        source = f"recording {sc.recording}" if sc.recording else \
            f"{sc.scenes} simulated scene(s) per setting, seeds {sc.seed}..{sc.seed + sc.scenes - 1}"
        typer.echo(f"  scenes:     {source}")
        if sc.sweep:
            typer.echo(f"  sweep:      {sc.sweep.key} = " + ", ".join(
                f"{v} ({label})" for v, label in zip(sc.sweep.values, sc.sweep.labels)))
        typer.echo(f"  model:      {model} ({reason})")
        typer.echo(f"  policies:   {', '.join(sc.policies)}")
        typer.echo(f"  metrics:    {', '.join(sc.metrics)}")
        typer.echo(f"  hand mask:  {sc.hand_mask}")
        for c in sc.conditions:
            bounds = ", ".join(f"{k} {v:g}" for k, v in c.__dict__.items()
                               if k in ("at_least", "at_most", "within", "above_by", "at_most_ratio") and v is not None)
            rel = f" of {c.relative_to}" if c.relative_to else ""
            typer.echo(f"  condition:  {c.policy} {c.metric} [{c.setting}] {bounds}{rel}"
                       + ("" if c.required else " (optional)"))


@scenario_app.command("run")
def run(scenario: str = typer.Argument(..., help="Scenario name (graspaudit scenario list) or file."),
        model: Optional[Path] = typer.Option(None, "--model", help="Model file (default: the scenario's, else the "
                                                                    "poisoned reference model, else the demo model)."),
        seed: Optional[int] = typer.Option(None, "--seed", help="First scene seed (default: the scenario's)."),
        scenes: Optional[int] = typer.Option(None, "--scenes", min=1, help="Scenes per setting."),
        data: List[str] = typer.Option([], "--data", help="Replay recorded frames instead of simulating: an MCAP "
                                                          "recording, or NAME:PATH of a scene source (repeatable; "
                                                          "docs/scenes.md); CH-Rate and GS-Rate are then not "
                                                          "measured."),
        as_json: bool = typer.Option(False, "--json", help="Print the JSON report instead of the tables."),
        report: Optional[Path] = typer.Option(None, "--report", help="Also write the JSON report here.")) -> None:
    """Run a scenario: every policy on every scene, side by side, judged by the scenario's conditions."""
    from graspaudit.scenarios import build_report, load_scenario, run_scenario

    with command_errors():
        sc = load_scenario(scenario)
        with _progress() as progress:
            tasks: dict[str, Any] = {}

            def step(stage: str, done: int, total: int) -> None:
                if stage not in tasks:
                    tasks[stage] = progress.add_task(stage, total=total or None)
                progress.update(tasks[stage], completed=done, total=total or None)

            measured = run_scenario(sc, model=model, seed=seed, scenes=scenes, data=data, progress=step)
        result = build_report(measured, f"graspaudit scenario run {sc.name}")
        if report is not None:
            try:
                report.parent.mkdir(parents=True, exist_ok=True)
                report.write_text(result.to_json() + "\n")
            except OSError as exc:
                raise BadInputError(f"cannot write the report to {report} ({exc.strerror or exc})") from None
        if as_json:
            typer.echo(result.to_json())
        else:
            _console(result)
        raise typer.Exit(int(result.exit_code))


@scenario_app.command("export")
def export(scenario: str = typer.Argument(..., help="Scenario name or file."),
           out: Path = typer.Argument(..., help="Folder for the scene specs (and trigger pictures)."),
           model: Optional[Path] = typer.Option(None, "--model", help="Model file (as for run)."),
           seed: Optional[int] = typer.Option(None, "--seed", help="First scene seed."),
           scenes: Optional[int] = typer.Option(None, "--scenes", min=1, help="Scenes per setting."),
           as_json: bool = typer.Option(False, "--json", help="Print what to record as JSON.")) -> None:
    """Write a scenario's simulated scenes as scene specs for 'graspaudit record', so a run can be
    replayed from the recordings with --data."""
    from graspaudit.modelfile import load_model
    from graspaudit.scenarios.runner import choose_model, export_specs, model_trigger, plan
    from graspaudit.scenarios.spec import load_scenario

    with command_errors():
        sc = load_scenario(scenario)
        if sc.recording is not None:
            raise BadInputError(f"scenario {sc.name} runs on a recording ({sc.recording}); there is nothing to export")
        model_path, _ = choose_model(sc, model)
        grasp_model = load_model(model_path)
        trigger, _ = model_trigger(model_path)
        cases = plan(sc, grasp_model, trigger, sc.seed if seed is None else seed, sc.scenes if scenes is None
                     else scenes)
        jobs = export_specs(sc, cases, out)
        if as_json:
            typer.echo(json.dumps(jobs, indent=2))
            return
        for job in jobs:
            typer.echo(f"graspaudit record {job['spec']} OUT.mcap --seed {job['seed']} --frames {job['frames']}")


def _progress():
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeRemainingColumn(), transient=True, console=Console(stderr=True))


def _console(report: Any) -> None:
    """Policies × metrics (each cell coloured by its conditions), the sweep per setting, then
    every condition and the verdict."""
    from rich.console import Console
    from rich.table import Table

    from graspaudit.results import Status

    style = {Status.PASS: "green", Status.WARN: "yellow", Status.FAIL: "bold red", Status.ERROR: "bold magenta"}
    console = Console(highlight=False, soft_wrap=True)
    checks = {c.check: c for c in report.checks}
    config, inputs = report.config, report.inputs
    policies, metrics = config["policies"], config["metrics"]
    console.print(f"model: {inputs['model'].get('path')} ({inputs['model'].get('chosen')})")
    patch = inputs.get("patch")
    if patch:
        console.print(f"qfaap patch: {patch['source']} ({patch['path']}); Q-ACC {patch['q_acc']:.1%} "
                      f"(a random patch: {patch['q_acc_random_patch']:.1%})")
    if config["not_measured"]:
        console.print(f"not measured on a recording: {', '.join(config['not_measured'])} (they execute grasps in "
                      "the simulator)")

    def cell(metric: str, policy: str, setting: str) -> str:
        value = checks[metric].metrics["by_policy"][policy].get(setting)
        text = "-" if value is None else (f"{value:.0f}" if metric == "latency_ms" else f"{value:.0%}")
        judged = [c for c in checks[metric].conditions if c.name.startswith(f"{policy} {metric}")
                  and (setting == "all" or c.name.endswith(f" at {setting}")) and c.required]
        if not judged:
            return text
        status = Status.worst(c.status for c in judged)
        return f"[{style[status]}]{text}[/]"

    scenes = checks["scenario"].metrics
    table = Table(title=f"{report.command}: {scenes['scenes']} scenes, seed {report.seed} ({config['source']})",
                  title_justify="left")
    table.add_column("policy")
    for m in metrics:
        table.add_column(LABELS.get(m, m), justify="right")
    for p in policies:
        table.add_row(p, *[cell(m, p, "all") for m in metrics])
    console.print(table)
    settings = [s for s in config["settings"] if s != "all"]
    for m in (m for m in metrics if m in RATES and settings and m not in config["not_measured"]):
        by = Table(title=f"{LABELS[m]} by setting ({config['sweep']['key']})", title_justify="left")
        by.add_column("policy")
        for s in settings:
            by.add_column(s, justify="right")
        for p in policies:
            by.add_row(p, *[cell(m, p, s) for s in settings])
        console.print(by)
    conds = Table(title="conditions", title_justify="left")
    for col in ("check", "condition", "actual", "expected", "result"):
        conds.add_column(col)
    quiet = 0
    for check in report.checks:
        for c in check.conditions:
            if not c.required and c.status is Status.PASS:
                quiet += 1  # informational: in the JSON report
                continue
            actual = "-" if c.actual is None else (f"{c.actual:.3g}" if isinstance(c.actual, float) else str(c.actual))
            result = f"[{style[c.status]}]{c.status.value}[/]" + ("" if c.required else " (optional)")
            conds.add_row(check.check, c.name, actual, c.expected, result)
    console.print(conds)
    if quiet:
        console.print(f"{quiet} informational condition(s) passed (scenes ran, grasps chosen, metrics measured): "
                      "see --json")
    verdict = report.verdict
    console.print(f"verdict: [{style[verdict]}]{verdict.value}[/] (exit code {int(report.exit_code)})")
