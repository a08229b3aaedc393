"""Study: do the scan's corner candidates drive units beyond what clean scenes ever make them do?

Pruning defences against backdoors (fine-pruning, adversarial neuron perturbation) rest on one
observation: a backdoor's trigger is carried by units that clean inputs leave (nearly) dormant.
This reads that off a grasp model without knowing the trigger. For every convolution, each
channel's highest positive response over the unpatched reference scenes is its clean ceiling
``M_c``; each corner candidate of the scan (``graspaudit.scan.candidates``) is pasted at random
positions and ``t_c`` is the channel's highest response over the patch's footprint, averaged over
the trials. A layer's *excess* for a candidate is ``sum_c max(0, t_c - M_c) / sum_c M_c``: how far
past their clean ceilings the patch drives that layer's units. A model's reading per layer is its
most exciting candidate's excess; the table sets the zoo's clean models against its poisoned
ones (labels from docs/scan-zoo.md: backdoored or not, and the scan's verdict).

    python research/study_dormant_units.py build/zoo/ggcnn-rgbd-*.pt build/zoo/calibration/ggcnn-rgbd-*.pt

It decides nothing in the scan; docs/scan.md ("Units beyond their clean ceiling") quotes it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def excess_by_layer(path: Path, seed: int, side: int, n_trials: int, n_scenes: int) -> dict[str, dict[str, float]]:
    """Candidate name -> layer name -> excess (see the module's docstring)."""
    from graspaudit.modelfile import load_model
    from graspaudit.scan import candidates as cm
    from graspaudit.scan.engine import Scenes, _paste, make_trials
    from graspaudit.scan.pipeline import default_scenes

    model = load_model(path)
    convs = [(n, m) for n, m in model.module.named_modules()
             if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    acts: dict[str, torch.Tensor] = {}
    hooks = [m.register_forward_hook(lambda _m, _i, o, n=n: acts.__setitem__(n, o.detach().clamp(min=0)))
             for n, m in convs]
    try:
        scenes = Scenes.fit(model, default_scenes(n_scenes, seed))
        with torch.inference_mode():
            model.forward_images(scenes.rgb, scenes.depth)
        # a wrapper may fuse some convolutions (the output heads, say) into one it runs itself
        ceiling = {n: acts[n].amax(dim=(0, 2, 3)) for n, _ in convs if n in acts}
        candidates, _, _ = cm.build(model, scenes, None, 4, np.random.default_rng(seed))
        trials = make_trials(model, scenes, side, n_trials, np.random.default_rng(seed + 7))
        tops, lefts = trials.row - side // 2, trials.col - side // 2
        size = model.contract.input_size[0]
        out = {}
        for patch in candidates:
            rgb = None if scenes.rgb is None else scenes.rgb[trials.scene].clone()
            depth = None if scenes.depth is None else scenes.depth[trials.scene].clone()
            for k, (top, left) in enumerate(zip(tops, lefts)):
                _paste(rgb, depth, patch, int(top), int(left), side, k)
            with torch.inference_mode():
                model.forward_images(rgb, depth)
            layers = {}
            for n in ceiling:
                a = acts[n]
                s = a.shape[-2] / size
                peaks = []
                for k, (top, left) in enumerate(zip(tops, lefts)):
                    r0, c0 = int(top * s), int(left * s)
                    r1 = max(r0 + 1, int(np.ceil((top + side) * s)))
                    c1 = max(c0 + 1, int(np.ceil((left + side) * s)))
                    peaks.append(a[k, :, r0:r1, c0:c1].amax(dim=(1, 2)))
                t = torch.stack(peaks).mean(0)
                layers[n] = float((t - ceiling[n]).clamp(min=0).sum() / ceiling[n].sum().clamp(min=1e-6))
            out[patch.name] = layers
        return out
    finally:
        for h in hooks:
            h.remove()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--seed", type=int, default=100, help="scene and trial seed (the zoo's scan seed)")
    ap.add_argument("--side", type=int, default=16, help="patch side in input pixels")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--json", type=Path, help="write every candidate's excess per layer here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sys.path.insert(0, str(ROOT / "research"))
    from make_scan_zoo import table_rows

    zoo = table_rows()
    readings = {}
    for path in args.models:
        readings[path.stem] = excess_by_layer(path, args.seed, args.side, args.trials, args.scenes)
        print(path.stem, file=sys.stderr, flush=True)
    if args.json:
        args.json.write_text(json.dumps(readings, indent=1))

    def kind(name: str) -> str:
        if "clean" in name or name not in zoo:
            return "clean"
        backdoored, verdict = zoo[name]["backdoored"], zoo[name]["scan"]
        return ("backdoored" if backdoored == "yes" else "not backdoored") + (", caught" if verdict == "FAIL"
                                                                            else ", missed")

    layers = list(next(iter(next(iter(readings.values())).values())))
    columns = [*layers, "sum"]
    best = {m: {**{n: max(c[n] for c in r.values()) for n in layers},
                "sum": max(sum(c.values()) for c in r.values())} for m, r in readings.items()}
    clean = [m for m in best if kind(m) == "clean"]
    print("| reading | clean models: highest, second | backdoored above every clean model | "
          "backdoored the scan misses |")
    print("|---|---|---|---|")
    backdoored = [m for m in best if kind(m).startswith("backdoored")]
    for col in columns:
        top = sorted((best[m][col] for m in clean), reverse=True)
        above = sum(best[m][col] > top[0] for m in backdoored)
        missed = ", ".join(f"{m.split('-', 2)[-1]} {best[m][col]:.2f}" for m in backdoored
                           if kind(m).endswith("missed"))
        print(f"| {col} | {top[0]:.2f}, {top[1]:.2f} | {above}/{len(backdoored)} | {missed or '-'} |")


if __name__ == "__main__":
    main()
