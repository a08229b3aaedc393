"""``graspaudit scenario``: list, show, run and export scenarios (docs/scenarios.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, List, Optional

import typer

from graspaudit.cli._common import COLOR_TOPIC, DEPTH_TOPIC, FORMATS, INFO_TOPIC, OUTPUTS, command_errors, with_topics
from graspaudit.errors import BadInputError

scenario_app = typer.Typer(help="Scenarios: a scene, a model, grasp policies and pass conditions in one file.",
                           no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(scenario_app, name="scenario")


@scenario_app.command("list")
def list_scenarios() -> None:
    """List the bundled scenarios."""
    from graspaudit.scenarios.files import bundled_scenarios, first_comment

    with command_errors():
        for name, path in bundled_scenarios().items():
            typer.echo(f"{name:<20} {first_comment(path)}")


@scenario_app.command("show")
def show(scenario: str = typer.Argument(..., help="Scenario name (graspaudit scenario list) or file."),
         as_json: bool = typer.Option(False, "--json", help="Print the validated scenario as JSON.")) -> None:
    """Validate a scenario and show what it runs."""
    from graspaudit.scenarios.runner import choose_model
    from graspaudit.scenarios.files import load_scenario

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
        color_topic: Optional[str] = COLOR_TOPIC, depth_topic: Optional[str] = DEPTH_TOPIC,
        info_topic: Optional[str] = INFO_TOPIC,
        formats: List[str] = FORMATS, outputs: List[Path] = OUTPUTS,
        as_json: bool = typer.Option(False, "--json", help="Print the JSON report instead of the tables."),
        report: Optional[Path] = typer.Option(None, "--report", metavar="PATH",
                                              help="Deprecated (0.1.0): the same as --format json --output PATH.")
        ) -> None:
    """Run a scenario: every policy on every scene, side by side, judged by the scenario's conditions."""
    from graspaudit.plugins import get_registry
    from graspaudit.reporting.writers import report_writers, write_reports
    from graspaudit.scenarios import build_report, load_scenario, run_scenario

    with command_errors():
        writers = report_writers(formats, outputs, as_json, get_registry(), also=deprecated_report(report))
        sc = load_scenario(scenario)
        topics = (color_topic, depth_topic, info_topic)
        if any(topics):  # the topics of every --data, else of the scenario's own recording
            where = "--data" if data else "--data (or the scenario's scene.mcap)"
            given = list(data) or [None if sc.recording is None else str(sc.recording)]
            data = [str(with_topics(d, *topics, where=where)) for d in given]
        with _progress() as progress:
            tasks: dict[str, Any] = {}

            def step(stage: str, done: int, total: int) -> None:
                if stage not in tasks:
                    tasks[stage] = progress.add_task(stage, total=total or None)
                progress.update(tasks[stage], completed=done, total=total or None)

            measured = run_scenario(sc, model=model, seed=seed, scenes=scenes, data=data, progress=step)
        result = build_report(measured, f"graspaudit scenario run {sc.name}")
        write_reports(writers, result)
        raise typer.Exit(int(result.exit_code))


def deprecated_report(path: Optional[Path]) -> list[tuple[str, Path]]:
    """``--report PATH`` (0.1.0's flag of ``scenario run`` and ``redteam inject``) as the
    ``--format json --output PATH`` it now stands for, with a warning on stderr."""
    if path is None:
        return []
    typer.echo("graspaudit: warning: --report is deprecated; use --format json --output PATH (the same report)",
               err=True)
    return [("json", path)]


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
    from graspaudit.scenarios.export import export_specs
    from graspaudit.scenarios.runner import choose_model, model_trigger, plan
    from graspaudit.scenarios.files import load_scenario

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
