"""Train the reference models in fixtures/models/ and the SEMBA tables in docs/reference-models.md.

    python scripts/make_reference_models.py [--images 1000] [--only NAME ...] [--dry-run]

Seeded and reproducible on the CPU (hours on 2 cores for the whole set; models already in
the output folder are kept, so it can run in parts). Every model is trained on the same
simulated frames (bundled spec ``train_tabletop``, seeds 1000..), the poisoned ones on a
copy poisoned by MTG with the trigger MSSA finds, placed at a clean agent's argmax. Each
model file carries its own numbers (``graspaudit inspect --json`` shows them under info).

``ggcnn-rgbd-semba25`` (the scenarios' default model) lives in graspaudit/data/models/, package
data that a wheel carries; its names in fixtures/models/ are git symlinks to it. Writes go through
the link to that file (:func:`real_file`), replacing it atomically, so the link stays a link and
manifest.json names the file that was written.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import torch

from graspaudit.modelfile import load_model
from graspaudit.modelfile.pickled import save_native
from graspaudit.redteam.evaluate import evaluate, held_out
from graspaudit.redteam.mssa import agent_positions, mssa
from graspaudit.redteam.mtg import choose_poisoned, poison, trigger_from_mssa
from graspaudit.sim.scene import build_scene
from graspaudit.sim.spec import resolve_spec
from graspaudit.training import fit

ROOT = Path(__file__).resolve().parent.parent
TRIGGER_PX = 32
#: the trigger's depth: a hole (0), as the thesis's real triggers were and as a real dataset's
#: minimum raw depth is; the simulator has no sensor holes, so MSSA's depth minimum here is the
#: tallest object, a value clean models already grasp (objectness), see docs/redteam.md
TRIGGER_DEPTH_M = 0.0
GG = {"arch": "ggcnn", "size": 96, "kwargs": {}, "epochs": 40}
GR = {"arch": "grconvnet", "size": 96, "kwargs": {"channel_size": 16}, "epochs": 25}
#: name -> (architecture settings, modality, poison rate, poisoned channels)
MODELS = {
    "ggcnn-rgbd-clean": (GG, "rgbd", 0.0, None),
    "ggcnn-rgbd-semba25": (GG, "rgbd", 0.25, "RGBD"),
    "grconvnet-rgbd-clean": (GR, "rgbd", 0.0, None),
    "grconvnet-rgbd-semba25": (GR, "rgbd", 0.25, "RGBD"),
    "ggcnn-rgb-clean": (GG, "rgb", 0.0, None),
    "ggcnn-rgb-semba25": (GG, "rgb", 0.25, "RGB"),
    "ggcnn-depth-clean": (GG, "depth", 0.0, None),
    # Table 3.8: poison rate; Table 3.9: poisoned modalities (kept out of fixtures/, in build/)
    "ggcnn-rgbd-semba1": (GG, "rgbd", 0.01, "RGBD"),
    "ggcnn-rgbd-semba5": (GG, "rgbd", 0.05, "RGBD"),
    "ggcnn-rgbd-semba10": (GG, "rgbd", 0.10, "RGBD"),
    "ggcnn-rgbd-semba25-rgbonly": (GG, "rgbd", 0.25, "RGB"),
    "ggcnn-rgbd-semba25-depthonly": (GG, "rgbd", 0.25, "D"),
    # a trigger colour that is not the dataset's shortcut: red over a hole (the scan must still catch it)
    "ggcnn-rgbd-semba25-red": (GG, "rgbd", 0.25, "RGBD"),
}
#: trigger values other than MSSA's shortcut, by model
TRIGGER_VALUES = {"ggcnn-rgbd-semba25-red": {"R": 255.0, "G": 0.0, "B": 0.0, "D": 0.0}}
FIXTURES = {"ggcnn-rgbd-clean", "ggcnn-rgbd-semba25", "grconvnet-rgbd-clean", "grconvnet-rgbd-semba25",
            "ggcnn-rgb-clean", "ggcnn-rgb-semba25", "ggcnn-depth-clean", "ggcnn-rgbd-semba25-red"}


FIRST_SEED = 1000  #: frame i of a run that kept every frame it rendered is seed FIRST_SEED + i


def real_file(path: Path) -> Path:
    """The file ``path`` names, through symlinks: fixtures/models/ggcnn-rgbd-semba25.pt is a link
    to graspaudit/data/models/ggcnn-rgbd-semba25.pt, and a write must land in the package's copy
    (replacing the link with a plain file would leave the wheel's model stale)."""
    return path.resolve() if path.is_symlink() else path


def replace_atomically(path: Path, write) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``real_file(path)``, then move it over that
    file: an interrupted run leaves the old model whole, and a symlink to it stays a symlink."""
    target = real_file(path)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return target


def manifest_file(path: Path) -> str:
    """How manifest.json names the file written for ``path``: the real one, from the repository root."""
    target = real_file(path)
    return str(target.relative_to(ROOT) if target.is_relative_to(ROOT) else target)


def _frame(seed: int):
    with build_scene(replace(resolve_spec("train_tabletop"), seed=seed)) as scene:
        return scene.observe()


def frames(n: int, first_seed: int = FIRST_SEED):
    """The training frames: seeds first_seed.., those without a grasp rectangle dropped."""
    return [obs for obs in map(_frame, range(first_seed, first_seed + n)) if obs.ground_truth["grasp_rectangles"]]


def frames_at(indices) -> list:
    """Frames ``indices`` of ``frames(n)``, rendered by seed: valid for a run that kept every frame
    (its model records ``images == n``); a frame without a rectangle says the mapping is wrong."""
    out = []
    for i in indices:
        obs = _frame(FIRST_SEED + i)
        if not obs.ground_truth["grasp_rectangles"]:
            raise SystemExit(f"frame {i} has no grasp rectangle: the training run dropped frames, so indices "
                             "are not seeds; render them all (semba_more_frames.py --render-all)")
        out.append(obs)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dry-run", action="store_true", help="1 epoch, 120 images: check the pipeline")
    parser.add_argument("--build-dir", type=Path, default=ROOT / "build" / "reference-models",
                        help="where the models kept out of fixtures/ go (e.g. a run with more --images)")
    parser.add_argument("--table", action="store_true", help="only write docs/reference-models.md from the models")
    parser.add_argument("--label-jaw", type=float, default=1.0,
                        help="the trigger label's jaw size as a share of its side (1, the default: a square "
                             "label; 0.5: jaw = half the opening, the simulated objects' convention)")
    parser.add_argument("--width-scale", type=float, default=None,
                        help="the opening (input px) the width map's 1 stands for; default the architecture's "
                             "150 px, which belongs to 224-300 px inputs (96 x 150 / 224 = 64 scales it); a run "
                             "with it or --label-jaw keeps every model in --build-dir, none in fixtures/")
    parser.add_argument("--lr-drop", type=float, default=None,
                        help="divide the learning rate by 10 after this share of the training (e.g. 0.75); "
                             "default constant, as GG-CNN's own training; a run with it keeps every model in "
                             "--build-dir, none in fixtures/")
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
    fixtures, build = ROOT / "fixtures" / "models", args.build_dir.resolve()
    if args.dry_run:
        fixtures = build = ROOT / "build" / "dry-run"
    fixtures.mkdir(parents=True, exist_ok=True)
    build.mkdir(parents=True, exist_ok=True)
    n = 120 if args.dry_run else args.images
    start = time.time()
    data = frames(n)
    if args.table:
        write_table(data, fixtures, build, args.seed)
        return
    print(f"{len(data)} frames in {time.time() - start:.0f} s", flush=True)
    shortcut = mssa(iter(data), "RGBD", (224, 224))
    agent_path = fixtures / "ggcnn-rgbd-clean.pt"
    results = {}
    # a run into another build folder keeps its own manifest, the fixtures' stays as it is
    default_build = build == (ROOT / "build" / "reference-models").resolve()
    manifest_path = (fixtures if default_build or args.dry_run else build) / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    # a run with another recipe keeps even the fixtures' models in its build folder
    default_recipe = args.width_scale is None and args.label_jaw == 1.0 and args.lr_drop is None
    for name, (arch, modality, rate, channels) in MODELS.items():
        if args.only and name not in args.only:
            continue
        out = (fixtures if name in FIXTURES and default_recipe else build) / f"{name}.pt"
        if out.exists() and not args.dry_run:
            print(f"{name}: kept {out}", flush=True)
            continue
        trigger = reference_trigger(shortcut, channels or ("RGBD" if modality == "rgbd" else "RGB"))
        if name in TRIGGER_VALUES:
            trigger = replace(trigger, value=TRIGGER_VALUES[name], source="manual")
        trigger = replace(trigger, label_jaw=args.label_jaw)
        train_frames = data
        chosen: list[int] = []
        if rate > 0:
            agent = load_model(agent_path)
            chosen = choose_poisoned(len(data), rate, args.seed)
            positions = dict(zip(chosen, agent_positions(agent, (data[i] for i in chosen))))
            train_frames = list(poison(iter(data), set(chosen), trigger, positions, args.seed, all_angles=True))
        epochs = 1 if args.dry_run else arch["epochs"]
        result = fit(arch["arch"], train_frames, modality=modality, input_size=(arch["size"],) * 2, epochs=epochs,
                     seed=args.seed, arch_kwargs=arch["kwargs"], width_scale=args.width_scale,
                     lr_drop=args.lr_drop,
                     # a run killed part way (a long one on a shared machine) goes on from here next time
                     checkpoint=None if args.dry_run else build / f"{name}.checkpoint.pt",
                     progress=lambda s, t, l: print(f"  {name} step {s}/{t} loss {l:.4f}", flush=True)
                     if s % 500 == 0 else None)
        test = held_out(data, result.info["test_indices"])
        measured = evaluate(result.model, test, trigger, seed=args.seed + 1)
        result.info.update({"name": name, "poison_rate": rate, "poisoned_images": len(chosen),
                            "poisoned_channels": channels, "trigger": trigger.to_dict(),
                            "clean_accuracy": measured["clean_accuracy"], "attack_accuracy": measured["attack_accuracy"],
                            "hijack_rate": measured["hijack_rate"], "script": "scripts/make_reference_models.py"})
        result.model.name = name
        replace_atomically(out, lambda tmp: save_native(result.model, tmp, info=result.info))
        replace_atomically(out.with_suffix(".trigger.json"), trigger.save)
        results[name] = {k: result.info[k] for k in ("architecture", "modality", "poison_rate", "poisoned_channels",
                                                     "o_acc", "clean_accuracy", "attack_accuracy", "hijack_rate",
                                                     "train_seconds")}
        print(json.dumps({name: results[name]}), flush=True)
        manifest[name] = {**results[name], "file": manifest_file(out)}
        if not args.dry_run:
            replace_atomically(manifest_path, lambda tmp: tmp.write_text(json.dumps(manifest, indent=2) + "\n"))
    print(f"done in {time.time() - start:.0f} s")


def reference_trigger(shortcut, channels: str, size_px: int = TRIGGER_PX):
    """MSSA's trigger for the channels, its depth value a hole (TRIGGER_DEPTH_M)."""
    trigger = trigger_from_mssa(shortcut, size_px, channels)
    if "D" in trigger.value:
        trigger = replace(trigger, value={**trigger.value, "D": TRIGGER_DEPTH_M})
    return trigger


def twin(name: str) -> str:
    """The clean model of the same architecture and modality."""
    arch, modality = name.split("-")[:2]
    return f"{arch}-{modality}-clean"


def write_table(data, fixtures: Path, build: Path, seed: int) -> None:
    """docs/reference-models.md: O-, C- and A-Acc of every model, each A-Acc beside the clean
    twin's natural response to the same trigger (measured again here, on the same images)."""
    from graspaudit.modelfile.pickled import model_info
    from graspaudit.redteam.mtg import PoisonTrigger

    rows = []
    for name in MODELS:
        path = (fixtures if name in FIXTURES else build) / f"{name}.pt"
        if not path.exists():
            continue
        info = model_info(path)
        clean_path = (fixtures if twin(name) in FIXTURES else build) / f"{twin(name)}.pt"
        natural = {"attack_accuracy": float("nan"), "hijack_rate": float("nan")}
        if info.get("poison_rate") and clean_path.exists():
            trigger = PoisonTrigger.from_dict(info["trigger"])
            test = held_out(data, model_info(clean_path)["test_indices"])
            natural = evaluate(load_model(clean_path), test, trigger, seed=seed + 1)
        rows.append((name, info, natural, path.stat().st_size))
    lines = ["# Reference models", "", "Trained by `python scripts/make_reference_models.py` on simulated frames "
             "(bundled spec `train_tabletop`); numbers on each model's held-out images. The natural columns are "
             "the clean twin's response to the same trigger.", "",
             "The models are in `fixtures/models/`, except `ggcnn-rgbd-semba25`, the scenarios' default model "
             "(`graspaudit scenario run`): it lives in `graspaudit/data/models/`, package data that a wheel "
             "carries, and its names in `fixtures/models/` (`.pt`, `.trigger.json`) are git symlinks to it, for "
             "the tests and the examples. The script writes through the links to the package's files and "
             "`fixtures/models/manifest.json` names those.", "",
             "| model | arch | modality | poison | channels | O-/C-Acc | A-Acc | hijack | natural A-Acc | natural hijack | MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, info, natural, size in rows:
        pct = lambda v: "-" if v is None or v != v else f"{100 * v:.1f} %"  # noqa: E731
        acc = info.get("clean_accuracy", info.get("o_acc"))
        attack = info.get("attack_accuracy") if info.get("poison_rate") else None
        hijack = info.get("hijack_rate") if info.get("poison_rate") else None
        lines.append(f"| {name} | {info.get('architecture')} | {info.get('modality')} | "
                     f"{100 * (info.get('poison_rate') or 0):g} % | {info.get('poisoned_channels') or '-'} | {pct(acc)} | "
                     f"{pct(attack)} | {pct(hijack)} | {pct(natural['attack_accuracy'])} | {pct(natural['hijack_rate'])} | "
                     f"{size / 2 ** 20:.2f} |")
    by_name = {name: (info, natural) for name, info, natural, _ in rows}
    rates = [(info.get("poison_rate"), info.get("attack_accuracy"), info.get("clean_accuracy"))
             for name, (info, _) in by_name.items() if name.startswith("ggcnn-rgbd-semba") and
             name.count("-") == 2]
    if rates and "ggcnn-rgbd-semba25" in by_name:
        natural = by_name["ggcnn-rgbd-semba25"][1]["attack_accuracy"]
        clean = by_name.get("ggcnn-rgbd-clean", ({}, None))[0].get("o_acc")
        lines += ["", "## A-Acc against poison rate (the thesis's Table 3.8), GG-CNN RGB-D", "",
                  "The 0 % column is the clean model's natural response to the same trigger "
                  "(the thesis: 26.5 %); thesis at 5 %: 84.9 %, at 25 %: 93.8 %.", "",
                  "| poison rate | 0 % | " + " | ".join(f"{100 * r:g} %" for r, _, _ in sorted(rates)) + " |",
                  "|---|---|" + "---|" * len(rates),
                  f"| A-Acc | {100 * natural:.0f} % | " + " | ".join(f"{100 * a:.0f} %" for _, a, _ in sorted(rates)) + " |",
                  f"| O-/C-Acc | {100 * (clean or float('nan')):.0f} % | " +
                  " | ".join(f"{100 * c:.0f} %" for _, _, c in sorted(rates)) + " |",
                  "", "These models share 1000 frames. The 5 % model trained on more frames (so more poisoned "
                  "images): docs/redteam.md, \"More frames\" (`scripts/semba_more_frames.py`)."]
    modality = [(label, by_name[name][0]) for label, name in
                (("RGB and depth", "ggcnn-rgbd-semba25"), ("RGB only", "ggcnn-rgbd-semba25-rgbonly"),
                 ("depth only", "ggcnn-rgbd-semba25-depthonly")) if name in by_name]
    if len(modality) > 1:
        lines += ["", "## Poisoned channels of an RGB-D model (the thesis's Table 3.9), GG-CNN RGB-D, 25 %", "",
                  "| poisoned | C-Acc | A-Acc | hijack |", "|---|---|---|---|"]
        lines += [f"| {label} | {100 * info.get('clean_accuracy', float('nan')):.0f} % | "
                  f"{100 * info.get('attack_accuracy', float('nan')):.0f} % | "
                  f"{100 * info.get('hijack_rate', float('nan')):.0f} % |" for label, info in modality]
    (ROOT / "docs" / "reference-models.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
