"""Train the sim-unet hand segmenter (graspaudit/data/hand-segmenter.pt) on simulated scenes.

    python scripts/make_hand_segmenter.py [--scenes 300] [--steps 2000] [--seed 0]

Scenes (seeds 60000..): scattered tables (and a few piles) of 4-30 objects of uniformly random
colours, with 0, 1 or 2 hand proxies in random poses, on the reference models' 224x224 camera
and the default 640x480 one; the labels are the simulator's hand masks. The network sees each
frame at half resolution (RGB and the height above the fitted table) and is trained on random
96x96 crops. Then it is measured against the built-in skin segmenter on scenes it never saw:
IoU with the simulator's mask on hand scenes (seeds 61000..), and false hand pixels on the
no_hand_clutter scenario's 30-object piles without hands (seeds 400..). Seeded; one CPU thread.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from graspaudit.qfaap import learned, segment
from graspaudit.sim.hand import HAND_POSES
from graspaudit.sim.scene import build_scene
from graspaudit.sim.spec import spec_from_dict

ROOT = Path(__file__).resolve().parent.parent
TRAIN_SEED, TEST_SEED = 60000, 61000
TABLETOP_CAMERA = {"width": 224, "height": 224, "fx": 300.0, "fy": 300.0, "height_m": 0.42, "depth_noise_m": 0.0005}
CROP = 96
BATCH = 8


def scene_data(seed: int) -> dict:
    """A random training or test scene's spec as plain data (its randomness from ``seed``)."""
    rng = np.random.default_rng(seed)
    pile = rng.random() < 0.08
    n_hands = int(rng.choice([0, 1, 2], p=[0.25, 0.5, 0.25]))
    hands = [{"pose": str(rng.choice(HAND_POSES)), "gap_m": float(rng.uniform(0.0, 0.03)), "target": "random",
              "scale": float(rng.uniform(0.85, 1.1))} for _ in range(n_hands)]
    data = {"seed": seed, "layout": "pile" if pile else "scattered",
            "objects": int(rng.integers(10, 26) if pile else rng.integers(4, 31)), "object_set": "mixed",
            "region_m": float(rng.uniform(0.22, 0.36)), "hands": hands}
    if rng.random() < 0.7:
        data["camera"] = dict(TABLETOP_CAMERA)
    return data


def render(seed: int):
    with build_scene(spec_from_dict(scene_data(seed))) as scene:
        return scene.observe(rectangles=False)


def sample(obs) -> tuple[np.ndarray, np.ndarray]:
    """(features, half-resolution label) of a frame."""
    x = learned.features(obs.rgb, obs.depth_m)
    hand = obs.masks.get("hand")
    hand = np.zeros(obs.rgb.shape[:2], bool) if hand is None else np.asarray(hand, bool)
    y = cv2.resize(hand.astype(np.float32), (x.shape[2], x.shape[1]), interpolation=cv2.INTER_AREA) > 0.5
    return x, y


def batches(data, batch: int, rng: np.random.Generator):
    while True:
        xs, ys = [], []
        for i in rng.integers(0, len(data), batch):
            x, y = data[i]
            r = int(rng.integers(0, x.shape[1] - CROP + 1))
            c = int(rng.integers(0, x.shape[2] - CROP + 1))
            x, y = x[:, r:r + CROP, c:c + CROP], y[r:r + CROP, c:c + CROP]
            k = int(rng.integers(0, 4))
            x, y = np.rot90(x, k, axes=(1, 2)), np.rot90(y, k)
            if rng.random() < 0.5:
                x, y = x[:, :, ::-1], y[:, ::-1]
            xs.append(np.ascontiguousarray(x))
            ys.append(np.ascontiguousarray(y))
        yield torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys)[:, None].astype(np.float32))


def train(data, steps: int, seed: int, width: int, progress=print) -> learned.HandNet:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = learned.HandNet(width)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    pos_weight = torch.tensor(2.0)
    net.train()
    for step, (x, y) in zip(range(1, steps + 1), batches(data, BATCH, rng)):
        loss = F.binary_cross_entropy_with_logits(net(x), y, pos_weight=pos_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 0:
            progress(f"  step {step}/{steps} loss {loss.item():.4f}")
    return net.eval()


def measure(net: learned.HandNet, hand_scenes: int, pile_scenes: int) -> dict:
    """sim-unet against skin: IoU on unseen hand scenes, false hand pixels on no-hand piles."""
    from graspaudit.scenarios.runner import plan
    from graspaudit.scenarios.files import load_scenario

    ious = {"skin": [], "sim-unet": []}
    seed = TEST_SEED
    while len(ious["skin"]) < hand_scenes:
        seed += 1
        if not scene_data(seed)["hands"]:
            continue
        obs = render(seed)
        truth = obs.masks.get("hand")
        if truth is None or not np.asarray(truth).any():
            continue
        ious["skin"].append(segment.iou(segment.segment_hands(obs.rgb, obs.depth_m), truth))
        ious["sim-unet"].append(segment.iou(learned.segment(obs.rgb, obs.depth_m, net), truth))
    false = {"skin": [], "sim-unet": []}
    scenario = load_scenario("no_hand_clutter")
    for case in plan(scenario, None, None, scenario.seed, pile_scenes):
        with build_scene(case.spec) as scene:
            obs = scene.observe(rectangles=False)
        false["skin"].append(int(segment.segment_hands(obs.rgb, obs.depth_m).sum()))
        false["sim-unet"].append(int(learned.segment(obs.rgb, obs.depth_m, net).sum()))
    out = {}
    for name in ious:
        out[name] = {"hand_scenes": len(ious[name]), "iou_mean": round(float(np.mean(ious[name])), 4),
                     "iou_min": round(float(np.min(ious[name])), 4),
                     "no_hand_piles": len(false[name]),
                     "piles_with_a_false_hand": int(sum(v > 0 for v in false[name])),
                     "false_hand_pixels_mean": round(float(np.mean(false[name])), 1)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--width", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--test-hand-scenes", type=int, default=30)
    parser.add_argument("--test-piles", type=int, default=20)
    parser.add_argument("--out", type=Path, default=ROOT / "graspaudit" / "data" / learned.WEIGHTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.time()
    data = [sample(render(TRAIN_SEED + i)) for i in range(args.scenes)]
    hands = sum(bool(y.any()) for _, y in data)
    print(f"{len(data)} scenes ({hands} with a hand in view) in {time.time() - start:.0f} s", flush=True)
    t = time.time()
    net = train(data, args.steps, args.seed, args.width, progress=lambda m: print(m, flush=True))
    train_s = time.time() - t
    measured = measure(net, args.test_hand_scenes, args.test_piles)
    info = {"scenes": args.scenes, "train_seeds": [TRAIN_SEED, TRAIN_SEED + args.scenes - 1], "steps": args.steps,
            "seed": args.seed, "crop": CROP, "batch": BATCH, "width": args.width,
            "train_seconds": round(train_s, 1), "measured": measured,
            "script": "scripts/make_hand_segmenter.py"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"width": args.width, "state_dict": net.state_dict(), "info": json.dumps(info)}, args.out)
    print(json.dumps(info, indent=2))
    print(f"wrote {args.out} in {time.time() - start:.0f} s")


if __name__ == "__main__":
    main()
