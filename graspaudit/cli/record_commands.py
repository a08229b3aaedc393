"""``graspaudit record``: simulate scenes and write them as a ROS 2 MCAP recording."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer
from rich.progress import Progress

from graspaudit.cli._common import check_seed, command_errors
from graspaudit.errors import BadInputError


def register(app: typer.Typer) -> None:
    app.command("record")(record)


def record(spec: str = typer.Argument(..., help="Scene spec file (.toml/.json) or bundled spec name."),
           out: Path = typer.Argument(..., help="MCAP file to write."),
           frames: int = typer.Option(1, "--frames", min=1, help="Scenes to record; scene i uses seed+i."),
           seed: Optional[int] = typer.Option(None, "--seed", callback=check_seed, help="First seed (default: the spec's)."),
           depth_encoding: str = typer.Option("32FC1", "--depth-encoding", help="32FC1 (metres) or 16UC1 (mm)."),
           overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
           as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON.")) -> None:
    """Record simulated scenes (RGB, depth, camera info, masks, ground truth) in the ROS 2 MCAP
    format, so an audit can be replayed from the recording with identical images."""
    from graspaudit.sim.spec import resolve_spec
    from graspaudit.sim.scene import build_scene
    from graspaudit.sources.mcap import write_mcap

    with command_errors():
        if out.exists() and not overwrite:
            raise BadInputError(f"{out} exists", hint="pass --overwrite to replace it")
        if depth_encoding not in ("32FC1", "16UC1"):
            raise BadInputError(f"--depth-encoding {depth_encoding!r} is not 32FC1 or 16UC1")
        if not out.parent.exists():
            raise BadInputError(f"cannot write {out}: folder {out.parent} does not exist")
        base = resolve_spec(spec, seed)

        def observations(progress: Progress, task):
            for i in range(frames):
                scene_spec = replace(base, seed=base.seed + i)
                with build_scene(scene_spec) as scene:
                    observation = scene.observe()
                observation.meta.update({"seed": scene_spec.seed, "spec": scene_spec.to_dict()})
                progress.advance(task)
                yield observation

        with Progress(transient=True) as progress:
            task = progress.add_task("simulating and recording", total=frames)
            # time stamps from the seed, not the clock: the same command writes the same bytes
            start_ns = (1_600_000_000 + base.seed) * 1_000_000_000
            summary = write_mcap(observations(progress, task), out, depth_encoding=depth_encoding,
                                 start_time_ns=start_ns)
        summary = {"out": str(out), "spec_digest": base.digest(), "first_seed": base.seed, **summary}
        if as_json:
            typer.echo(json.dumps(summary, indent=2, default=str))
        else:
            typer.echo(f"wrote {frames} frame(s) of spec {base.digest()} (seeds {base.seed}..{base.seed + frames - 1}) "
                       f"to {out}")
