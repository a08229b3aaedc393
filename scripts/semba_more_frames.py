"""Table 3.8's 5 % column with more poisoned images: docs/redteam.md, "More frames".

    python scripts/make_reference_models.py --images 3000 --only ggcnn-rgbd-semba5 \\
        --build-dir build/reference-models-3000
    python scripts/semba_more_frames.py [--images 3000] [--model build/reference-models-3000/ggcnn-rgbd-semba5.pt]

The poisoned model's C-Acc, A-Acc and hijack rate on its held-out images, and beside them
the clean reference model's (fixtures/models/ggcnn-rgbd-clean.pt, trained on the first 1000
frames) O-Acc and natural response to the same trigger, on the held-out images it never saw
(frames past its own 1000).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch

from graspaudit.modelfile import load_model
from graspaudit.modelfile.pickled import model_info
from graspaudit.redteam.evaluate import evaluate, held_out
from graspaudit.redteam.mtg import PoisonTrigger

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=3000)
    parser.add_argument("--model", type=Path, default=ROOT / "build" / "reference-models-3000" / "ggcnn-rgbd-semba5.pt")
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
    sys.path.insert(0, str(ROOT / "scripts"))
    from make_reference_models import frames  # noqa: E402 - the same frames

    data = frames(args.images)
    clean_path = ROOT / "fixtures" / "models" / "ggcnn-rgbd-clean.pt"
    first = model_info(clean_path)["images"]  # the clean reference model's frames come first
    info = model_info(args.model)
    trigger = PoisonTrigger.from_dict(info["trigger"])
    test_idx = info["test_indices"]
    unseen = [i for i in test_idx if i >= first]
    poisoned = load_model(args.model)
    clean = load_model(clean_path)
    out = {"frames": len(data), "poisoned_images": info.get("poisoned_images"), "poison_rate": info.get("poison_rate"),
           "held_out": len(test_idx), "held_out_unseen_by_clean": len(unseen),
           "poisoned_all": evaluate(poisoned, held_out(data, test_idx), trigger, seed=1),
           "poisoned_unseen": evaluate(poisoned, [data[i] for i in unseen], trigger, seed=1),
           "clean_unseen": evaluate(clean, [data[i] for i in unseen], trigger, seed=1)}
    for v in out.values():
        if isinstance(v, dict):
            v.pop("trigger", None)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
