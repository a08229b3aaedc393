"""``graspaudit qfaap``: fit a model's adversarial quality patch (AQP) for the QFAAP policy."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from graspaudit.cli._common import COLOR_TOPIC, DEPTH_TOPIC, INFO_TOPIC, check_seed, command_errors, with_topics
from graspaudit.errors import BadInputError

qfaap_app = typer.Typer(help="QFAAP: keep a model's grasp off a hand in view (AQP patches, policies).",
                        no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(qfaap_app, name="qfaap")


def _progress() -> Progress:
    # on stderr: stdout carries the result (and --json)
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TextColumn("{task.fields[note]}"), TimeRemainingColumn(), transient=True,
                    console=Console(stderr=True))


def _scenes(data: str, scenes: int, test_scenes: int, seed: int, progress: Progress):
    """Frames to fit on and held-out frames (:func:`graspaudit.scenes.split_scenes`), with a bar per stage."""
    from graspaudit.scenes import split_scenes

    tasks: dict[str, int] = {}

    def step(label: str, done: int, total: int) -> None:
        if label not in tasks:
            tasks[label] = progress.add_task(label, total=total or None, note=data)
        progress.update(tasks[label], completed=done, total=total or None)

    return split_scenes(data, scenes, test_scenes, seed, where="--data", progress=step)


@qfaap_app.command("fit")
def fit(model: Path = typer.Argument(..., help="Model file."),
        data: str = typer.Option("train_tabletop", "--data",
                                 help="Scene spec (file or bundled name: graspaudit scene list), recorded "
                                      "frames (dataset folder or .mcap), or NAME:PATH of a scene source "
                                      "(docs/scenes.md)."),
        color_topic: Optional[str] = COLOR_TOPIC, depth_topic: Optional[str] = DEPTH_TOPIC,
        info_topic: Optional[str] = INFO_TOPIC,
        scenes: int = typer.Option(64, "--scenes", min=1, help="Scenes (or recorded frames) to fit on."),
        test_scenes: int = typer.Option(16, "--test-scenes", min=1, help="Held-out scenes Q-ACC is measured on."),
        epochs: int = typer.Option(50, "--epochs", min=1, help="Epochs (the learning rate falls ×0.1 at 60% and "
                                                                "80% of them, as at 30 and 40 of 50)."),
        batches_per_epoch: Optional[int] = typer.Option(None, "--batches-per-epoch", min=1,
                                                        help="Default: one pass over the scenes."),
        batch: int = typer.Option(8, "--batch", min=1),
        lr: float = typer.Option(0.03, "--lr"),
        alpha: float = typer.Option(0.1, "--alpha", help="Weight of the quality variance (Eq 4.5)."),
        beta: float = typer.Option(0.1, "--beta", help="Weight of the total variation (Eq 4.8)."),
        gamma: float = typer.Option(0.5, "--gamma", help="Weight of the difference loss (Eq 4.8)."),
        ring_px: int = typer.Option(3, "--ring-px", min=1,
                                    help="Width in input pixels of the band around the patch whose quality is "
                                         "reported (and, with --ring-weight, lowered)."),
        ring_weight: float = typer.Option(0.0, "--ring-weight", min=0.0,
                                          help="Weight of a loss on the band's mean quality (graspaudit's, not the "
                                               "thesis'; 0 = the thesis' loss)."),
        seed: int = typer.Option(0, "--seed", callback=check_seed, help="Seeds the patch, the batches and the scenes."),
        out: Optional[Path] = typer.Option(None, "--out", help="Also write the patch here (.npz, or .png to look at)."),
        as_json: bool = typer.Option(False, "--json", help="Print the result as JSON.")) -> None:
    """Fit the AQP patch of a model, report its Q-ACC on held-out scenes and cache it for the qfaap policy."""
    from graspaudit.modelfile import load_model
    from graspaudit.qfaap.aqp import cache_patch, fit_patch, neighbour_quality, q_acc, random_patch

    with command_errors():
        data = str(with_topics(data, color_topic, depth_topic, info_topic))
        if out is not None and out.suffix.lower() not in (".npz", ".png"):
            raise BadInputError(f"--out {out} must end in .npz (the patch) or .png (a picture of it)")
        grasp_model = load_model(model)
        milestones = (int(round(epochs * 0.6)), int(round(epochs * 0.8)))
        with _progress() as progress:
            train, test = _scenes(data, scenes, test_scenes, seed, progress)
            task = progress.add_task("fitting AQP", total=None, note="")
            result = fit_patch(grasp_model, train, epochs=epochs, batches_per_epoch=batches_per_epoch, batch=batch,
                               lr=lr, milestones=milestones, alpha=alpha, beta=beta, gamma=gamma, seed=seed,
                               ring_px=ring_px, ring_weight=ring_weight, progress=lambda s, n, loss: progress.update(task, completed=s, total=n,
                                                                          note=f"loss {loss:.4f}"))
            task = progress.add_task("Q-ACC", total=None, note="")
            fitted = q_acc(grasp_model, result, test, seed=seed)
            baseline = q_acc(grasp_model, random_patch(grasp_model, seed), test, seed=seed)
            near, bare = neighbour_quality(grasp_model, result, test, ring_px, seed=seed)
            progress.update(task, completed=1, total=1)
        neighbours = {"ring_px": ring_px, "with_patch": near, "without_patch": bare}
        result.settings.update({"q_acc": fitted, "q_acc_random_patch": baseline, "test_images": len(test),
                                "neighbour_quality": neighbours, "data": data, "model_path": str(model)})
        path = cache_patch(grasp_model, result)
        if out is not None:
            _write(result, out)
        summary = {"model": str(model), "cache": str(path), "out": str(out) if out else None,
                   "q_acc": fitted, "q_acc_random_patch": baseline, "neighbour_quality": neighbours,
                   "train_images": len(train),
                   "test_images": len(test), "steps": len(result.losses), "final_loss": result.losses[-1],
                   "settings": result.settings}
        if as_json:
            typer.echo(json.dumps(summary, indent=2))
            return
        typer.echo(f"{model}: AQP patch ({result.channels}, {'x'.join(map(str, result.patch.shape[1:]))}) fitted on "
                   f"{len(train)} frames in {len(result.losses)} steps; Q-ACC {fitted:.1%} on {len(test)} held-out "
                   f"frames (random patch {baseline:.1%}); quality within {ring_px} px of it {near:.3f} "
                   f"(without it {bare:.3f})")
        typer.echo(f"cached at {path}" + (f"; written to {out}" if out else ""))


def _write(result, out: Path) -> None:
    from graspaudit.qfaap.aqp import save_patch

    if out.suffix.lower() == ".png":
        import cv2
        import numpy as np

        image = np.clip(np.round(result.patch * 255), 0, 255).astype(np.uint8)
        image = cv2.cvtColor(image.transpose(1, 2, 0), cv2.COLOR_RGB2BGR) if image.shape[0] == 3 else image[0]
        out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(out), image):
            raise BadInputError(f"could not write {out}")
    else:
        save_patch(result, out)
