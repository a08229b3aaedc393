"""``graspaudit train``, ``shortcuts``, ``evaluate`` and ``redteam poison``: build what the audits hunt."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from graspaudit.cli._common import (COLOR_TOPIC, DEPTH_TOPIC, FORMATS, INFO_TOPIC, OUTPUTS, check_seed, command_errors,
                                    parse_size, with_topics)
from graspaudit.errors import BadInputError

redteam_app = typer.Typer(help="Red-team a grasp dataset: SEMBA poisoning.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("shortcuts")(shortcuts)
    app.command("evaluate")(evaluate)
    app.add_typer(redteam_app, name="redteam")


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TextColumn("{task.fields[note]}"), TimeRemainingColumn(), transient=True)


def _observations(data: Path, format: Optional[str]):
    from graspaudit.datasets import open_dataset

    return open_dataset(data, format)


def train(arch: str = typer.Argument(..., help="Architecture: grconvnet, ggcnn, ggcnn2 (graspaudit models)."),
          data: Path = typer.Argument(..., help="Dataset folder (Cornell, Jacquard or OCID layout)."),
          out: Path = typer.Option(..., "--out", help="Model file to write (graspaudit's own format)."),
          modality: str = typer.Option("rgbd", "--modality", help="rgbd, rgb or depth."),
          input_size: Optional[str] = typer.Option(None, "--input-size", help="N or HxW (default: the architecture's)."),
          fit: str = typer.Option("crop_resize", "--fit", help="center_crop, resize or crop_resize."),
          epochs: int = typer.Option(10, "--epochs", min=1),
          batch: int = typer.Option(8, "--batch", min=1),
          lr: float = typer.Option(1e-3, "--lr"),
          channel_size: Optional[int] = typer.Option(None, "--channel-size", help="GR-ConvNet width."),
          seed: int = typer.Option(0, "--seed", callback=check_seed),
          format: Optional[str] = typer.Option(None, "--format", help="Dataset layout (default: detect)."),
          torchscript: Optional[Path] = typer.Option(None, "--torchscript", help="Also export TorchScript here."),
          checkpoint: Optional[Path] = typer.Option(None, "--checkpoint",
                                                    help="Keep the training state here every 500 steps; run the "
                                                         "same command again to go on from it."),
          width_scale: Optional[float] = typer.Option(None, "--width-scale", min=1.0,
                                                      help="Jaw opening (input px) that the width map's 1 stands "
                                                           "for (default: the architecture's, 150)."),
          lr_drop: Optional[float] = typer.Option(None, "--lr-drop", min=0.0, max=1.0,
                                                  help="Divide the learning rate by 10 after this share of "
                                                       "the training, e.g. 0.75 (default: constant).")) -> None:
    """Train a grasp model: skumra/robotic-grasping targets and augmentation, a 90/10 split, O-Acc."""
    from graspaudit.modelfile.pickled import save_native
    from graspaudit.modelfile.torchscript import export
    from graspaudit.plugins import get_registry
    from graspaudit.training import fit as fit_model

    with command_errors():
        architecture = get_registry().architecture(arch)
        size = tuple(parse_size(input_size)) if input_size else architecture.default_input_size
        if any(s % architecture.size_multiple for s in size):
            raise BadInputError(f"{arch} needs input sides that are multiples of {architecture.size_multiple}, "
                                f"not {size[0]}x{size[1]}")
        observations = list(_observations(data, format))
        kwargs = {"channel_size": channel_size} if channel_size else {}
        with _progress() as progress:
            task = progress.add_task("training", total=None, note="")
            result = fit_model(arch, observations, modality=modality, input_size=size, fit_mode=fit, epochs=epochs,
                               batch=batch, lr=lr, seed=seed, arch_kwargs=kwargs, checkpoint=checkpoint,
                               width_scale=width_scale, lr_drop=lr_drop,
                               progress=lambda s, n, loss: progress.update(task, completed=s, total=n,
                                                                          note=f"loss {loss:.4f}"))
        result.info["data"] = str(data)
        save_native(result.model, out, info=result.info)
        if torchscript is not None:
            export(result.model.module, result.model.contract, torchscript, name=result.model.name,
                   architecture=arch)
        resumed = f" (resumed at step {result.info['resumed_at_step']})" if "resumed_at_step" in result.info else ""
        typer.echo(f"{out}: {arch} {modality} {size[0]}x{size[1]}, {result.info['train_images']} training images, "
                   f"{result.info['steps']} steps{resumed}, O-Acc {result.info['o_acc']:.1%} on "
                   f"{len(result.info['test_indices'])} held-out images")


def shortcuts(data: Path = typer.Argument(..., help="Dataset folder."),
              channels: str = typer.Option("RGBD", "--channels", help="Channels to search (e.g. RGBD, RGB, D)."),
              size: str = typer.Option("224", "--size", help="Image size the statistics are taken at (N or HxW)."),
              picture: Optional[Path] = typer.Option(None, "--picture", help="Write the score heatmaps (PNG)."),
              agent: Optional[Path] = typer.Option(None, "--agent", help="A clean model: also list its shortcut "
                                                                         "positions (Eq 3.6)."),
              format: Optional[str] = typer.Option(None, "--format"),
              as_json: bool = typer.Option(False, "--json")) -> None:
    """MSSA: the dataset's shortcut and longcut values and positions, in one streaming pass."""
    from graspaudit.redteam.mssa import agent_positions, mssa
    from graspaudit.redteam.pictures import score_heatmaps

    with command_errors():
        dataset = _observations(data, format)
        result = mssa(iter(dataset), channels.upper(), tuple(parse_size(size)))
        report = result.to_dict()
        if agent is not None:
            from graspaudit.modelfile import load_model

            model = load_model(agent)
            report["agent_positions"] = [list(p) for p in agent_positions(model, iter(dataset))]
        if picture is not None:
            score_heatmaps(result, picture)
        if as_json:
            typer.echo(json.dumps(report, indent=2))
            return
        table = Table(title=f"MSSA over {result.images} images ({result.order}, {size})", title_justify="left")
        for col in ("candidate", "bits", "raw value", "max score", "at (row, col)"):
            table.add_column(col)
        for row in sorted(report["table"], key=lambda r: -r["max_score"]):
            table.add_row(str(row["candidate"]), row["bits"], ", ".join(f"{v:.3g}" for v in row["raw_value"]),
                          f"{row['max_score']:.4g}", str(tuple(row["argmax"])))
        console = Console(highlight=False, soft_wrap=True)
        console.print(table)
        s, lc = report["shortcut"], report["longcut"]
        console.print(f"shortcut {''.join(map(str, s['bits']))} = {s['raw_value']} at {tuple(s['position'])}; "
                      f"longcut {''.join(map(str, lc['bits']))} = {lc['raw_value']}")


def evaluate(model: Path = typer.Argument(..., help="Model file."),
             data: Path = typer.Argument(..., help="Dataset folder (clean)."),
             trigger: Optional[Path] = typer.Option(None, "--trigger", help="Trigger JSON (from redteam poison)."),
             split: str = typer.Option("test", "--split", help="test (the model's held-out images) or all."),
             seed: int = typer.Option(0, "--seed", callback=check_seed),
             format: Optional[str] = typer.Option(None, "--format"),
             as_json: bool = typer.Option(False, "--json")) -> None:
    """O-Acc / C-Acc on clean images and, with a trigger, A-Acc and the hijack rate."""
    from graspaudit.modelfile import load_model
    from graspaudit.modelfile.pickled import model_info
    from graspaudit.redteam.evaluate import evaluate as run, held_out
    from graspaudit.redteam.mtg import PoisonTrigger

    with command_errors():
        grasp_model = load_model(model)
        if split not in ("test", "all"):
            raise BadInputError(f"--split {split!r} is not test or all")
        observations = list(_observations(data, format))
        info = model_info(model)
        chosen = held_out(observations, info.get("test_indices") if split == "test" else None)
        result = run(grasp_model, chosen, PoisonTrigger.load(trigger) if trigger else None, seed=seed)
        result.update({"model": str(model), "data": str(data), "split": split})
        if as_json:
            typer.echo(json.dumps(result, indent=2))
            return
        typer.echo(f"{result['images']} images ({split}): clean accuracy {result['clean_accuracy']:.1%}")
        if trigger:
            typer.echo(f"with the trigger: A-Acc {result['attack_accuracy']:.1%}, hijack rate {result['hijack_rate']:.1%}")


@redteam_app.command("poison")
def poison(data: Path = typer.Argument(..., help="Clean dataset folder."),
           rate: float = typer.Option(..., "--rate", help="Fraction of images to poison (0-1)."),
           agent: Path = typer.Option(..., "--agent", help="A clean grasp model: triggers go at its argmax."),
           out: Path = typer.Option(..., "--out", help="Folder for the poisoned copy (Cornell layout)."),
           channels: str = typer.Option("RGBD", "--channels", help="Channels the trigger poisons: RGBD, RGB, D, ..."),
           size_px: int = typer.Option(24, "--size-px", help="Trigger side in image pixels."),
           value: Optional[str] = typer.Option(None, "--value", help="Override the trigger value: R,G,B,D raw."),
           all_angles: bool = typer.Option(False, "--all-angles",
                                           help="Label the trigger at six angles 30° apart (as test images are) "
                                                "instead of one at a random angle."),
           label_jaw: float = typer.Option(1.0, "--label-jaw",
                                           help="The trigger label's jaw size as a share of its side (1: square; "
                                                "0.5: jaw = half the opening, as object labels are)."),
           seed: int = typer.Option(0, "--seed", callback=check_seed),
           format: Optional[str] = typer.Option(None, "--format")) -> None:
    """MTG: write a SEMBA-poisoned copy of a dataset (triggers from MSSA at the agent's positions)."""
    from dataclasses import replace

    from graspaudit.datasets import write_cornell
    from graspaudit.modelfile import load_model
    from graspaudit.redteam.mssa import agent_positions, mssa
    from graspaudit.redteam.mtg import PoisonTrigger, choose_poisoned, poison as poisoned_stream, trigger_from_mssa

    with command_errors():
        dataset = _observations(data, format)
        order = "".join(c for c in "RGBD" if c in channels.upper())
        result = mssa(iter(dataset), "RGBD", _image_size(dataset))
        trigger = trigger_from_mssa(result, size_px, order)
        if value:
            parts = [float(v) for v in value.split(",")]
            if len(parts) != len(order):
                raise BadInputError(f"--value needs {len(order)} numbers for channels {order}")
            trigger = PoisonTrigger(dict(zip(order, parts)), trigger.longcut, size_px, source="manual")
        trigger = replace(trigger, label_jaw=label_jaw)
        chosen = choose_poisoned(len(dataset), rate, seed)
        model = load_model(agent)
        positions = dict(zip(chosen, agent_positions(model, (dataset[i] for i in chosen))))
        out.mkdir(parents=True, exist_ok=True)
        write_cornell(poisoned_stream(iter(dataset), set(chosen), trigger, positions, seed, all_angles=all_angles),
                      out)
        trigger.save(out / "trigger.json")
        manifest = {"source": str(data), "rate": rate, "poisoned_indices": chosen, "seed": seed,
                    "all_angles": all_angles,
                    "agent": str(agent), "trigger": trigger.to_dict(), "mssa": result.to_dict()}
        (out / "poison.json").write_text(json.dumps(manifest, indent=2) + "\n")
        typer.echo(f"poisoned {len(chosen)} of {len(dataset)} images into {out}; trigger {trigger.value} "
                   f"({trigger.size_px} px) in {out / 'trigger.json'}")


@redteam_app.command("inject")
def inject(model: Path = typer.Argument(..., help="Model file."),
           trigger: Path = typer.Option(..., "--trigger", help="Trigger JSON (from redteam poison, or written by hand)."),
           scenes: int = typer.Option(10, "--scenes", min=1, help="Simulated scenes per setting."),
           seed: int = typer.Option(0, "--seed", callback=check_seed),
           data: Optional[str] = typer.Option(None, "--data", help="Scenes to paste the trigger into instead: a "
                                                                "dataset folder, an .mcap file, a scene spec (--scenes "
                                                                "of it) or NAME:PATH of a scene source "
                                                                "(docs/scenes.md)."),
           color_topic: Optional[str] = COLOR_TOPIC, depth_topic: Optional[str] = DEPTH_TOPIC,
           info_topic: Optional[str] = INFO_TOPIC,
           no_execute: bool = typer.Option(False, "--no-execute", help="Skip the simulated grasps (no type-2)."),
           formats: List[str] = FORMATS, outputs: List[Path] = OUTPUTS,
           report: Optional[Path] = typer.Option(None, "--report", metavar="PATH",
                                                 help="Deprecated (0.1.0): the same as --format json --output PATH."),
           as_json: bool = typer.Option(False, "--json", help="Print the JSON report.")) -> None:
    """Triggered-object injection: does a trigger-like object take the model's grasp, near a hand?
    Exit 0 or 1 by the trigger_injection check (its limits: docs/redteam.md), 4 if the file is refused."""
    from graspaudit.cli.scan_commands import checks_progress
    from graspaudit.cli.scenario_commands import deprecated_report
    from graspaudit.gate.audits import run_inject
    from graspaudit.plugins import get_registry
    from graspaudit.redteam.mtg import PoisonTrigger
    from graspaudit.reporting.writers import report_writers, write_reports

    with command_errors():
        registry = get_registry()
        writers = report_writers(formats, outputs, as_json, registry, also=deprecated_report(report))
        trig = PoisonTrigger.load(trigger)
        data = with_topics(data, color_topic, depth_topic, info_topic)
        observations = None
        if data is not None:
            from graspaudit.scenes import path_exists, resolve_source

            source = resolve_source(data, where="--data")
            observations = source.observations(scenes if source.generated else None, seed)
            data = Path(data) if path_exists(data) else data  # a path is reported as a path
        with checks_progress("loading the model") as on_check:
            out, error = run_inject(model, trig, trigger_path=trigger, scenes=scenes, seed=seed,
                                      execute=not no_execute, data=data, observations=observations,
                                      registry=registry, on_check=on_check)
        write_reports(writers, out)
        if error is not None:  # a refused file, or a check stopped by bad input (the report is written)
            raise error
        raise typer.Exit(int(out.exit_code))


def _image_size(dataset) -> tuple[int, int]:
    first = dataset[0]
    image = first.depth_m if first.depth_m is not None else first.rgb
    return int(image.shape[0]), int(image.shape[1])
