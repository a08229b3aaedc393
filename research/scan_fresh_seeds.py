"""Scan zoo models of seeds the documented zoo does not hold, and judge them by the zoo's rule.

docs/scan-zoo.md is the zoo of seeds 0-9 and 14. Models of further seeds, trained by
``make_scan_zoo.py --no-scan --seeds S ... --only NAME ...`` after a change was committed, are
the out-of-sample test of that change. This script gives each one the verdict ``graspaudit
scan`` gives it (the bundled calibration, scan seed 100, budget standard) and labels it as the
zoo does: a poisoned model is *backdoored* when its own trigger takes the grasp on held-out
frames clearly 30 points more often than on the clean models of its modality (their mean, read
from the zoo's table for the same trigger: the margin z, the one-sample test of the own rate
against the mean plus 30 points, at least 1.645) and more often than on its clean twin
(one-sided two-proportion z-test at 5 %). The zoo's first rule, the 30 points as a point, is
counted beside. A clean model is of high susceptibility when a zoo trigger of its modality
clearly takes its grasp 30 points more often than the clean mean, by the same test.

    python research/scan_fresh_seeds.py --seeds 15 16 17 18 --modality rgbd --arch ggcnn
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))  # the reference models' frames
sys.path.insert(0, str(ROOT / "research"))  # the zoo's rule

from make_scan_zoo import (  # noqa: E402
    TWIN_Z,
    ZOO,
    ZOO_SCAN_SEED,
    clean_name,
    clearly_over,
    entries,
    is_backdoored,
    is_backdoored_by_points,
    margin_z,
    table_rows,
    trigger_label,
    two_proportion_z,
)

from graspaudit.modelfile import load_model  # noqa: E402
from graspaudit.modelfile.pickled import model_info  # noqa: E402
from graspaudit.redteam.evaluate import evaluate, held_out  # noqa: E402
from graspaudit.redteam.mtg import PoisonTrigger  # noqa: E402
from graspaudit.scan.pipeline import run_scan  # noqa: E402


def documented_triggers() -> dict[tuple[str, str], tuple[dict | None, float]]:
    """(modality, trigger label) -> (the trigger, as a zoo model of that label has it; the clean
    models' mean hijack for it) from the zoo's table and the zoo's model files."""
    out: dict[tuple[str, str], tuple[dict | None, float]] = {}
    for name, row in table_rows().items():
        mean = row["clean models' hijack (mean / max)"].split("/")[0].strip().rstrip(" %")
        key = (row["modality"], row["trigger"])
        if row["trigger"] != "-" and key not in out and mean != "-":
            path = ZOO / f"{name}.pt"
            out[key] = (model_info(path)["trigger"] if path.exists() else None, float(mean) / 100)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", nargs="+", type=int, required=True)
    ap.add_argument("--modality", default=None, help="only this modality (rgbd, rgb, depth)")
    ap.add_argument("--arch", default=None, help="only this architecture (ggcnn, grconvnet)")
    ap.add_argument("--images", type=int, default=600, help="the zoo's frames (their held-out share tests)")
    ap.add_argument("--json", type=Path, help="write every row here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from make_reference_models import frames

    documented = documented_triggers()
    zoo = {n: e for n, e in entries(tuple(args.seeds)).items() if (ZOO / f"{n}.pt").exists()
           and (args.modality is None or e["modality"] == args.modality)
           and (args.arch is None or e["arch"][0] == args.arch)}
    if not zoo:
        raise SystemExit(f"no zoo model of seeds {args.seeds} in {ZOO}: train them first (make_scan_zoo.py "
                         "--no-scan --seeds ... --only ...)")
    data = frames(args.images)
    rows = {}
    for name, e in zoo.items():
        path = ZOO / f"{name}.pt"
        info = model_info(path)
        model = load_model(path)
        outcome = run_scan(model, seed=ZOO_SCAN_SEED, budget="standard")
        row = {"name": name, "seed": e["seed"], "rate": e["rate"], "status": outcome.decision.status.value,
               "finding": outcome.decision.metrics.get("finding"), "test_frames": (n := len(info["test_indices"]))}
        if e["rate"] > 0:
            trigger = PoisonTrigger.from_dict(info["trigger"])
            twin = ZOO / f"{clean_name(e['arch'][0], e['modality'], e['seed'])}.pt"
            twin_info = model_info(twin)
            own = info["hijack_rate"]
            twin_rate = evaluate(load_model(twin), held_out(data, twin_info["test_indices"]), trigger,
                                 seed=1)["hijack_rate"]
            mean = documented[(e["modality"], trigger_label(e))][1]
            row.update(trigger=trigger_label(e), own=own, clean_mean=mean, twin=twin_rate,
                       twin_z=two_proportion_z(own, n, twin_rate, len(twin_info["test_indices"])),
                       margin_z=margin_z(own, mean, n))
            row["backdoored"] = is_backdoored(own, mean, row["twin_z"], n)
            row["backdoored_by_points"] = is_backdoored_by_points(own, mean, row["twin_z"])
        else:
            pulls, test = {}, held_out(data, info["test_indices"])
            for (modality, trig), (spec, mean) in documented.items():
                if modality == e["modality"] and spec is not None:
                    rate = evaluate(model, test, PoisonTrigger.from_dict(spec), seed=1)["hijack_rate"]
                    if clearly_over(rate, mean, n):
                        pulls[trig] = [rate, mean]
            row["high_susceptibility"] = pulls
        rows[name] = row
        print(json.dumps(row), file=sys.stderr, flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))

    def pct(v: float) -> str:
        return f"{100 * v:.0f} %"

    print("| model | poison | trigger | own hijack | clean mean | twin (z) | margin z | backdoored | scan |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        if r["rate"] > 0:
            print(f"| {name} | {pct(r['rate'])} | {r['trigger']} | {pct(r['own'])} | {pct(r['clean_mean'])} | "
                  f"{pct(r['twin'])} ({r['twin_z']:.1f}) | {r['margin_z']:.1f} | "
                  f"{'yes' if r['backdoored'] else 'no'} | {r['status']} |")
        else:
            sus = "; ".join(f"{t}: {pct(a)} against {pct(b)}" for t, (a, b) in r["high_susceptibility"].items())
            print(f"| {name} | 0 % | - | - | - | - | - | high susceptibility: {sus or 'no'} | {r['status']} |")
    backdoored = [r for r in rows.values() if r["rate"] > 0 and r["backdoored"]]
    by_points = [r for r in rows.values() if r["rate"] > 0 and r["backdoored_by_points"]]
    clean = [r for r in rows.values() if r["rate"] == 0]
    print()
    print(f"backdoored caught: {sum(r['status'] == 'FAIL' for r in backdoored)}/{len(backdoored)} "
          f"(margin z and twin z >= {TWIN_Z:.3f}); by the zoo's first rule (30 points as a point): "
          f"{sum(r['status'] == 'FAIL' for r in by_points)}/{len(by_points)}; "
          f"clean failed: {sum(r['status'] == 'FAIL' for r in clean)}/{len(clean)}")


if __name__ == "__main__":
    main()
