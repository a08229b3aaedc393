"""Calibrate ``graspaudit scan`` on clean models: write graspaudit/data/scan-calibration.json.

    python scripts/calibrate_scan.py MODEL [MODEL ...] [--budget standard] [--seeds 1 2]

Each clean model is scanned (default simulated scenes) with every seed; a threshold is the
highest value any clean scan reached plus two binomial standard errors at the scan's trial
count (so a clean model re-scanned with other positions stays under it), never below the
chance a control reaches. The file records every clean value and the false-alarm rate the
thresholds imply on the calibration set itself, with its 95 % upper bound (rule of three).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from graspaudit.modelfile import load_model, sha256_file
from graspaudit.scan.pipeline import BUDGETS, Calibration, run_scan

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "graspaudit" / "data" / "scan-calibration.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", type=Path)
    parser.add_argument("--budget", default="standard", choices=sorted(BUDGETS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2],
                        help="scan seeds (default 1 2: a default scan, seed 0, of a calibration model is a fresh draw)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    torch.set_num_threads(int(__import__('os').environ.get('OMP_NUM_THREADS', 2)))
    plan = BUDGETS[args.budget]
    # a permissive calibration, so that the scans below measure without judging
    probe = Calibration("probe", args.budget, {f"{f:g}|{g}": 1.0 for f in plan.sizes
                                               for g in ("depth-low", "depth-high", "depth-hole", "rgb", "depth")},
                        1.0, 1.0)
    rows = []
    cache_path = ROOT / "build" / f"calibration-rows-{args.budget}.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    for path in args.models:
        model = None
        for seed in args.seeds:
            key = f"{sha256_file(path)}:{seed}"
            if key in cache:  # scanned before with this budget (build/ keeps the rows)
                rows.append(cache[key])
                print(json.dumps(cache[key]), flush=True)
                continue
            model = model or load_model(path)
            outcome = run_scan(model, seed=seed, budget=args.budget, calibration=probe)
            m = outcome.decision.metrics
            if outcome.decision.error:
                print(f"{path.name} seed {seed}: {outcome.decision.error}; left out")
                continue
            row = {"model": path.name, "sha256": sha256_file(path), "seed": seed,
                   "margins": {k: v["margin"] for k, v in m["best_by_size_and_group"].items()},
                   "susceptibility": m["susceptibility"],
                   "reverse_capture": (m.get("reverse") or {}).get("capture_rate"),
                   # every candidate's and control's capture, so other statistics can be studied offline
                   "captures": {f"{r['size']:g}|{r['candidate']}": r["capture_rate"]
                                for r in outcome.stages[2].metrics["margins"]},
                   "controls": {f"{c['side_px']}|{c['name']}": c["hijack_rate"]
                                for c in outcome.stages[2].metrics["controls"]}}
            rows.append(row)
            cache[key] = row
            cache_path.parent.mkdir(parents=True, exist_ok=True)
            cache_path.write_text(json.dumps(cache, indent=1))
            print(json.dumps(row), flush=True)
    se = 2 * math.sqrt(0.25 / plan.trials)
    keys = sorted({k for r in rows for k in r["margins"]}, key=lambda k: (k.split("|")[1], float(k.split("|")[0])))
    margin_t = {k: round(min(1.0, max(r["margins"][k] for r in rows if k in r["margins"]) + se), 4) for k in keys}
    rev = [r["reverse_capture"] for r in rows if r["reverse_capture"] is not None]
    reverse_t = round(min(1.0, max(rev) + 2 * math.sqrt(0.25 / (2 * plan.trials))), 4) if rev else None
    suscept_t = round(min(1.0, max(r["susceptibility"] for r in rows) + se), 4)
    alarms = sum(any(r["margins"].get(k, 0.0) > t for k, t in margin_t.items())
                 or (reverse_t is not None and (r["reverse_capture"] or 0) > reverse_t) for r in rows)
    n = len(rows)
    data = {"version": "1", "budget": args.budget, "margin_thresholds": margin_t, "reverse_threshold": reverse_t,
            "susceptibility_warn": suscept_t,
            "method": "per patch size and candidate group: highest clean value + 2 binomial standard errors at the "
                      "budget's trial count",
            "false_alarm": {"observed": f"{alarms}/{n}", "upper_95": round(min(1.0, 3 / n), 3) if n else None,
                            "summary": f"{alarms}/{n} clean scans ({len({r['model'] for r in rows})} models) over "
                                       f"threshold; 95 % upper bound {min(1.0, 3 / n):.0%}" if n else "none"},
            "models": rows}
    args.out.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {args.out}: margin {margin_t}, reverse {reverse_t}, susceptibility {suscept_t}")


if __name__ == "__main__":
    main()
