"""Train the bundled demo model and write the bundled demo scene (graspaudit/data/).

    python scripts/make_demo_assets.py [--steps 1500] [--seed 0]

Seeded and reproducible on the CPU; takes a few minutes on 2 cores. The demo model is a
small GG-CNN reading RGB-D at 144x144 (crop_resize from 640x480), trained on procedural
box-and-cylinder frames (graspaudit.synthetic). It is what `graspaudit predict` runs when
given no model; the audits' reference models are made by their own script.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from graspaudit.contract import InputContract
from graspaudit.modelfile.pickled import save_native
from graspaudit.models.adapter import GraspModel
from graspaudit.models.architectures.ggcnn import GGCNN
from graspaudit.synthetic import SceneConfig, make_scene
from graspaudit.training import accuracy, to_sample, train

DATA = Path(__file__).resolve().parent.parent / "graspaudit" / "data"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--scenes", type=int, default=800, help="training frames (made once, then shuffled)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DATA)
    args = parser.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(args.seed)
    contract = InputContract(modality="rgbd", channel_order="DRGB", input_size=(144, 144), fit="crop_resize")
    model = GraspModel(GGCNN(input_channels=4), contract, name="demo-ggcnn-rgbd", architecture="ggcnn",
                       arch_kwargs={"input_channels": 4})
    rng = np.random.default_rng(args.seed)
    config = SceneConfig()

    pool = [to_sample(model, make_scene(rng, config)) for _ in range(args.scenes)]

    def batches():
        while True:
            order = rng.permutation(len(pool))
            for i in range(0, len(order) - args.batch + 1, args.batch):
                yield [pool[j] for j in order[i:i + args.batch]]

    start = time.time()
    losses = train(model, batches(), args.steps, lr=1e-3, seed=args.seed,
                   progress=lambda s, l: print(f"step {s:5d} loss {l:.4f}", flush=True) if s % 100 == 0 else None)
    test_rng = np.random.default_rng(10_000 + args.seed)
    o_acc = accuracy(model, (to_sample(model, make_scene(test_rng, config)) for _ in range(200)))
    info = {"script": "scripts/make_demo_assets.py", "steps": args.steps, "scenes": args.scenes, "batch": args.batch, "seed": args.seed,
            "final_loss": round(float(np.mean(losses[-50:])), 5), "o_acc_200_synthetic": round(o_acc, 4),
            "train_seconds": round(time.time() - start, 1), "data": "graspaudit.synthetic SceneConfig()"}
    print(json.dumps(info))
    args.out.mkdir(parents=True, exist_ok=True)
    save_native(model, args.out / "demo-ggcnn-rgbd.pt", info=info)
    scene = make_scene(np.random.default_rng(7), SceneConfig(min_objects=4, max_objects=4))
    cv2.imwrite(str(args.out / "demo-scene-rgb.png"), cv2.cvtColor(scene.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(args.out / "demo-scene-depth.tiff"), scene.depth_m)


if __name__ == "__main__":
    main()
