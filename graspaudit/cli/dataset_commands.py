"""``graspaudit dataset``: summarise a grasp dataset, or write a simulated one."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer
from rich.progress import Progress

from graspaudit.cli._common import check_seed, command_errors
from graspaudit.errors import BadInputError

dataset_app = typer.Typer(help="Grasp datasets: Cornell, Jacquard, OCID-grasp.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(dataset_app, name="dataset")


@dataset_app.command("info")
def info(folder: Path = typer.Argument(..., help="Dataset folder."),
         format: Optional[str] = typer.Option(None, "--format", help="cornell, jacquard or ocid (default: detect)."),
         max_samples: Optional[int] = typer.Option(None, "--max-samples", help="Read at most this many samples."),
         as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """Detect a dataset's layout and summarise it (samples, rectangles, depth, bad files)."""
    from graspaudit.datasets import open_dataset

    with command_errors():
        summary = open_dataset(folder, format, strict=False).info(max_samples=max_samples)
        if as_json:
            typer.echo(json.dumps(summary, indent=2))
            return
        for key, value in summary.items():
            if isinstance(value, list) and len(value) > 6:
                value = f"{value[:6]} ... ({len(value)} in all)"
            typer.echo(f"{key:<28} {value}")


@dataset_app.command("synth")
def synth(format: str = typer.Option("cornell", "--format", help="Layout to write (cornell)."),
          n: int = typer.Option(..., "--n", min=1, help="Number of images."),
          out: Path = typer.Option(..., "--out", help="Folder to write into."),
          spec: str = typer.Option("dataset_default", "--spec", help="Scene spec file or bundled name."),
          seed: Optional[int] = typer.Option(None, "--seed", callback=check_seed, help="First seed (default: the spec's); image i uses seed+i."),
          overwrite: bool = typer.Option(False, "--overwrite", help="Replace files already there.")) -> None:
    """Render N simulated scenes and write them, with their ground-truth grasps, as a dataset."""
    from graspaudit.sim.spec import resolve_spec
    from graspaudit.datasets import WRITERS
    from graspaudit.sim.scene import build_scene

    with command_errors():
        if format.lower() not in WRITERS:
            raise BadInputError(f"graspaudit cannot write the {format!r} layout", hint=f"use {', '.join(WRITERS)}")
        base = resolve_spec(spec, seed)
        skipped: list[int] = []

        def frames(progress: Progress, task):
            for i in range(n * 3):  # a frame without any ground-truth grasp is skipped, not written
                if progress.tasks[task].completed >= n:
                    return
                with build_scene(replace(base, seed=base.seed + i)) as scene:
                    observation = scene.observe()
                if not observation.ground_truth["grasp_rectangles"]:
                    skipped.append(base.seed + i)
                    continue
                observation.meta["seed"] = base.seed + i
                progress.advance(task)
                yield observation

        with Progress(transient=True) as progress:
            task = progress.add_task("rendering scenes", total=n)
            written = WRITERS[format.lower()](frames(progress, task), out, overwrite=overwrite)
        images = sum(1 for p in written if p.name.endswith("r.png"))
        if images < n:
            raise BadInputError(f"only {images} of {n} scenes had a graspable object",
                                hint="use a spec with more or smaller objects")
        typer.echo(f"wrote {images} images ({len(written)} files) to {out} in the {format} layout "
                   f"(spec {base.digest()}, seeds from {base.seed}; skipped seeds without grasps: {skipped or 'none'})")
