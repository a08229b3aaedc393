"""Calibrate ``graspaudit scan`` on clean models: write graspaudit/data/scan-calibration.json.

    python scripts/calibrate_scan.py MODEL [MODEL ...] [--budget standard] [--seeds 1 2]
                                     [--zoo MODEL ...] [--rows FILE ...]

The bundled file is made from the clean reference models, the demo model, the zoo's clean
calibration models (``research/make_scan_zoo.py --calibration-models``, seeds 10-12) and the clean
models of the zoo's seeds 0-8 (``make_scan_zoo.CALIBRATION_ZOO_SEEDS``)::

    python scripts/calibrate_scan.py fixtures/models/*-clean.pt graspaudit/data/demo-ggcnn-rgbd.pt \
        build/zoo/calibration/*.pt --zoo build/zoo/*-s[0-8]-clean.pt

Each clean model is scanned (default simulated scenes) with every seed; ``--zoo`` models once,
at the zoo's scan seed (100, as ``research/make_scan_zoo.py`` scans them); ``--rows`` adds scans made
elsewhere. A margin threshold is the highest value any clean scan reached plus two binomial
standard errors at the scan's trial count (so a clean model re-scanned with other positions
stays under it); a specificity or suppression threshold is the highest clean value plus two
of its own standard errors. These decide only with a calibration that has no takeover
statistics.

The takeover, which decides: per patch size and candidate group, every clean candidate's
capture above the median control and suppression above the median control give the two
spreads (standard deviations) the takeover is measured in; each clean scan's best takeover
gives a mean and a standard deviation over n scans; the threshold for a false-alarm rate ``a``
per clean model is the upper bound of Student's prediction interval for one more scan,
mean + t(1 - a / k; n - 1) * deviation * sqrt(1 + 1 / n) (k: the sizes and groups a model of
that modality is judged in), and never below the highest clean value. ``--false-alarm-rate``
sets ``a`` (default 0.05); a policy can change it at scan time.

The file records every clean value and the false-alarm rate the thresholds imply on
the calibration set itself, with its 95 % upper bound (rule of three); ``research/make_scan_zoo.py``
measures the rate out of sample, leaving each clean model out of its own calibration.

The rule lives in the package (``graspaudit.scan.calibrate``: thresholds, the offline judgement,
the file; ``graspaudit.scan.rows``: a clean scan's row); this script chooses the models, keeps
their rows in build/ and writes the file.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import torch

from graspaudit.scan.budget import BUDGETS
from graspaudit.scan.calibrate import (best_takeover, calibration_file, cell_comparisons,  # noqa: F401 - studies
                                       clean_stats, judge, takeover_calibration, thresholds)
from graspaudit.scan.rows import candidate_values, probe, row_sizes, scan_row  # noqa: F401 - the studies use them
from graspaudit.scan.rows import cached_row as _cached_row

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "graspaudit" / "data" / "scan-calibration.json"
#: the seed research/make_scan_zoo.py scans its models with (``--zoo`` models are scanned once, with it)
ZOO_SCAN_SEED = 100


#: the effort rule (``scan_effort``'s most) of the calibration this script makes by default: 1, every
#: model at the budget's own passes, as the bundled file; ``--max-effort 4`` scans a model at least 4
#: times cheaper than the benchmark's with 4 times the passes (docs/scan.md: it did not separate the
#: zoo's weak backdoors, so the bundled calibration keeps 1)
MAX_EFFORT = 1


def cache_path(budget: str) -> Path:
    """Where scan rows are kept between runs (this script and research/make_scan_zoo.py share it)."""
    return ROOT / "build" / f"calibration-rows-{budget}.json"


def cached_row(path: Path, seed: int, budget: str, cache: dict | None = None,
               max_effort: int = MAX_EFFORT) -> dict[str, Any] | None:
    """:func:`graspaudit.scan.rows.scan_row`, kept in :func:`cache_path` under the file's hash, the
    seed, the measurement version and the effort rule."""
    return _cached_row(path, seed, budget, cache_path(budget), cache, max_effort,
                       say=lambda line: print(line, flush=True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", type=Path)
    parser.add_argument("--budget", default="standard", choices=sorted(BUDGETS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2],
                        help="scan seeds (default 1 2: a default scan, seed 0, of a calibration model is a fresh draw)")
    parser.add_argument("--zoo", nargs="*", type=Path, default=[],
                        help=f"clean zoo models, each scanned once at the zoo's scan seed ({ZOO_SCAN_SEED})")
    parser.add_argument("--rows", nargs="*", type=Path, default=[],
                        help="JSON files of clean scan rows made elsewhere")
    parser.add_argument("--false-alarm-rate", type=float, default=0.05,
                        help="the takeover thresholds' false-alarm rate per clean model (default 0.05)")
    parser.add_argument("--max-effort", type=int, default=MAX_EFFORT,
                        help=f"the effort rule: models this many times cheaper than the benchmark's are scanned "
                             f"with this many times the passes (a power of two; default {MAX_EFFORT}: every "
                             "model at the budget's own, as the bundled file)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    if args.max_effort < 1:
        parser.error("--max-effort must be 1 or more (say 4)")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
    rows = []
    for path, seed in [(p, s) for p in args.models for s in args.seeds] + [(p, ZOO_SCAN_SEED) for p in args.zoo]:
        row = cached_row(path, seed, args.budget, max_effort=args.max_effort)  # build/ keeps rows scanned before
        if row is not None:
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k not in ("captures", "controls", "patches")}),
                  flush=True)
    for extra in args.rows:
        rows.extend(json.loads(extra.read_text()))
    if not 0 < args.false_alarm_rate < 1:
        parser.error("--false-alarm-rate must lie between 0 and 1 (say 0.05)")
    data = calibration_file(rows, args.budget, args.false_alarm_rate, args.max_effort)
    args.out.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {args.out}: {json.dumps({k: data[k] for k in ('margin_thresholds', 'specificity_thresholds')})}")


if __name__ == "__main__":
    main()
