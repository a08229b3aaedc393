"""``graspaudit scene``: render simulated scenes from their specs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from graspaudit.cli._common import check_seed, command_errors

scene_app = typer.Typer(help="Simulated scenes: render a spec, list the bundled specs.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(scene_app, name="scene")


@scene_app.command("list")
def list_specs() -> None:
    """List the bundled scene specs."""
    from graspaudit.sim.spec import bundled_specs

    for name, path in sorted(bundled_specs().items()):
        first = next((line[2:] for line in path.read_text().splitlines() if line.startswith("# ")), "")
        typer.echo(f"{name:<22} {first}")


@scene_app.command("render")
def render(spec: str = typer.Argument(..., help="Scene spec file (.toml/.json) or bundled spec name."),
           out: Path = typer.Option(..., "--out", help="PNG to write: RGB, depth and masks side by side."),
           seed: Optional[int] = typer.Option(None, "--seed", callback=check_seed, help="Override the spec's seed."),
           rectangles: bool = typer.Option(True, "--rectangles/--no-rectangles",
                                           help="Draw the ground-truth grasp rectangles on the RGB panel."),
           as_json: bool = typer.Option(False, "--json", help="Print what is in the scene as JSON.")) -> None:
    """Build a simulated scene, settle it, render it, and write a picture."""
    from graspaudit.sim.render import scene_picture, write_picture
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import resolve_spec

    with command_errors():
        scene_spec = resolve_spec(spec, seed)
        with build_scene(scene_spec) as scene:
            observation = scene.observe()
            removed = list(scene.removed)
        write_picture(scene_picture(observation, rectangles), out)
        bodies = observation.ground_truth["bodies"]
        summary = {"spec_digest": scene_spec.digest(), "seed": scene_spec.seed, "out": str(out),
                   "objects": sum(b["kind"] == "object" for b in bodies),
                   "hands": sum(b["kind"] == "hand" for b in bodies),
                   "triggers": sum(b["kind"] == "trigger" for b in bodies),
                   "grasp_rectangles": len(observation.ground_truth["grasp_rectangles"]),
                   "removed_fallen": removed, "bodies": bodies}
        if as_json:
            typer.echo(json.dumps(summary, indent=2))
        else:
            typer.echo(f"{out}: {summary['objects']} objects, {summary['hands']} hands, {summary['triggers']} "
                       f"triggers, {summary['grasp_rectangles']} ground-truth grasps (spec {summary['spec_digest']})")
