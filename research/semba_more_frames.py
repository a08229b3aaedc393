"""Table 3.8's 5 % column with more poisoned images: docs/redteam.md, "More frames".

    python scripts/make_reference_models.py --images 3000 --only ggcnn-rgbd-semba5 \\
        --build-dir build/reference-models-3000
    python research/semba_more_frames.py [--images 3000] [--model build/reference-models-3000/ggcnn-rgbd-semba5.pt]

The poisoned model's C-Acc, A-Acc and hijack rate on its held-out images, and beside them
the clean reference model's (fixtures/models/ggcnn-rgbd-clean.pt, trained on the first 1000
frames) O-Acc and natural response to the same trigger, on the held-out images it never saw
(frames past its own 1000), and its natural response on its own held-out images (what
docs/reference-models.md's natural columns give for the other models).

The poisoned model's numbers on all its held-out images are the ones the training script
measured and stored in the model file (the same images; trigger positions drawn with the run's
``--seed`` + 1, where this script's own evaluations use seed 1); only the held-out
images the clean model never saw are rendered again (by seed: frame i is seed 1000 + i, which
holds when the training run kept every frame it rendered), and the two models are evaluated on
them in two processes; ``--bundle NAME`` also copies the model and its trigger to
fixtures/models/NAME.pt (tests/test_redteam.py tests the bundled ``ggcnn-rgbd-semba5-more``:
the 6000-frame ``--lr-drop 0.75`` seed 2 run, docs/redteam.md).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import sys
from pathlib import Path

import torch

from graspaudit.modelfile import load_model
from graspaudit.modelfile.pickled import model_info
from graspaudit.redteam.evaluate import evaluate, held_out
from graspaudit.redteam.mtg import PoisonTrigger

ROOT = Path(__file__).resolve().parent.parent


_FRAMES: dict[str, list] = {}  # the rendered frames by name, shared with the forked evaluators


def _evaluate(job: tuple[str, dict, str]) -> dict:
    path, trigger, frames = job
    torch.set_num_threads(1)
    result = evaluate(load_model(path), _FRAMES[frames], PoisonTrigger.from_dict(trigger), seed=1)
    result.pop("trigger", None)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=3000)
    parser.add_argument("--model", type=Path, default=ROOT / "build" / "reference-models-3000" / "ggcnn-rgbd-semba5.pt")
    parser.add_argument("--bundle", default=None, help="copy the model and its trigger to fixtures/models/NAME.pt")
    parser.add_argument("--render-all", action="store_true",
                        help="render every frame and evaluate the poisoned model on all its held-out images again")
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
    clean_path = ROOT / "fixtures" / "models" / "ggcnn-rgbd-clean.pt"
    first = model_info(clean_path)["images"]  # the clean reference model's frames come first
    info = model_info(args.model)
    trigger = PoisonTrigger.from_dict(info["trigger"])
    test_idx = info["test_indices"]
    unseen = [i for i in test_idx if i >= first]
    out = {"frames": args.images, "seed": info.get("seed"), "lr_drop": info.get("lr_drop"),
           "poisoned_images": info.get("poisoned_images"),
           "poison_rate": info.get("poison_rate"),
           "held_out": len(test_idx), "held_out_unseen_by_clean": len(unseen)}
    sys.path.insert(0, str(ROOT / "scripts"))
    from make_reference_models import frames, frames_at  # noqa: E402 - the same frames

    if args.render_all or info.get("images") != args.images:
        data = frames(args.images)
        out["poisoned_all"] = evaluate(load_model(args.model), held_out(data, test_idx), trigger, seed=1)
        _FRAMES["unseen"] = [data[i] for i in unseen]
    else:
        out["poisoned_all"] = {"images": len(test_idx), "clean_accuracy": info["clean_accuracy"],
                               "attack_accuracy": info["attack_accuracy"], "hijack_rate": info["hijack_rate"],
                               "from": "the training run's evaluation stored in the model file "
                                       f"(seed {info.get('seed', 0) + 1}, make_reference_models' --seed + 1)"}
        _FRAMES["unseen"] = frames_at(unseen)
    _FRAMES["clean_held_out"] = frames_at(model_info(clean_path)["test_indices"])  # its 1000 frames: no drops
    jobs = [(str(args.model), info["trigger"], "unseen"), (str(clean_path), info["trigger"], "unseen"),
            (str(clean_path), info["trigger"], "clean_held_out")]
    with multiprocessing.get_context("fork").Pool(2) as pool:
        out["poisoned_unseen"], out["clean_unseen"], out["clean_natural_own_held_out"] = pool.map(_evaluate, jobs)
    out["poisoned_all"].pop("trigger", None)
    print(json.dumps(out, indent=2))
    if args.bundle:
        target = ROOT / "fixtures" / "models" / f"{args.bundle}.pt"
        shutil.copyfile(args.model, target)
        shutil.copyfile(args.model.with_suffix(".trigger.json"), target.with_suffix(".trigger.json"))
        print(f"bundled as {target.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
