"""Study kept scan rows without rescanning: each model's best takeover per size and group against
thresholds from the clean rows (as the bundled calibration is made: the clean reference and demo
models, the zoo's calibration models, the zoo's clean models of seeds 0-8; each clean model judged
with itself left out), and its most suppressing candidate per size.

    python research/study_scan_rows.py [--effort 4] [--match rgbd] [--statistic contrast [--clean all] [--without demo]]

``--statistic contrast`` judges each row by its value contrast instead (per size and group, the
highest mean quality inside a corner value's patch minus the lowest), each cell's threshold the
upper bound of Student's prediction interval over the clean rows (5 % over twice the cells of its
modality, as if it decided beside the takeover), a clean model judged with itself left out.

The rows are those ``calibrate_scan.py`` and ``make_scan_zoo.py`` keep in
build/calibration-rows-standard.json (measurement version and effort rule in their keys); a poisoned
model is told by its name (``semba`` or ``-pN-``). docs/scan.md ("Effort 4 and a third size") quotes
its output.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "research"))  # the zoo
sys.path.insert(0, str(ROOT / "scripts"))  # the calibration script's row cache
from calibrate_scan import cache_path  # noqa: E402
from make_scan_zoo import CALIBRATION_SEEDS, CALIBRATION_ZOO_SEEDS  # noqa: E402

from graspaudit.scan import MEASUREMENT_VERSION  # noqa: E402
from graspaudit.scan.calibrate import best_takeover, cell_comparisons, clean_stats, judge, thresholds  # noqa: E402
from graspaudit.scan.engine import value_contrast  # noqa: E402
from graspaudit.scan.rows import candidate_values, row_sizes  # noqa: E402
from graspaudit.scan.stats import takeover_threshold  # noqa: E402


def in_calibration(row: dict) -> bool:
    """A clean model of the bundled calibration's design: not a zoo model of a seed outside it."""
    seed = re.search(r"-s(\d+)-clean", row["model"])
    return seed is None or int(seed.group(1)) in (*CALIBRATION_ZOO_SEEDS, *CALIBRATION_SEEDS)


def poisoned(row: dict) -> bool:
    return "semba" in row["model"] or re.search(r"-p\d+-", row["model"]) is not None


def row_contrast(row: dict) -> dict[str, float]:
    """The value contrast of a kept row, from its patches' mean inside quality ("size|group")."""
    size_of = row_sizes(row)
    entries = [(size_of[int(k.split("|")[0])], p["group"], p["inside_quality"]) for k, p in row["patches"].items()
               if p["kind"] == "candidate" and k.split("|", 1)[1].startswith("corner-")
               and p.get("inside_quality") is not None]
    return {f"{size:g}|{group}": v for (size, group), v in value_contrast(entries).items()}


def contrast_thresholds(clean: list[dict], rate: float = 0.05) -> dict[str, float]:
    values: dict[str, list[float]] = {}
    for r in clean:
        for k, v in row_contrast(r).items():
            values.setdefault(k, []).append(v)
    comparisons = cell_comparisons(list(values), per_cell=2)  # beside the takeover: twice the cells
    return {k: takeover_threshold(clean_stats(v), comparisons[k], rate) for k, v in values.items() if len(v) >= 3}


def study_contrast(rows: list[dict], clean: list[dict]) -> None:
    print(f"{len(rows)} rows; value contrast against {len(clean)} clean scans (leave one out)")
    for r in sorted(rows, key=lambda r: (poisoned(r), r["model"], r["seed"])):
        t = contrast_thresholds([c for c in clean if c["sha256"] != r["sha256"]])
        mine = {k: v for k, v in row_contrast(r).items() if k in t}
        over = [f"{k} {v:.3f} > {t[k]:.3f}" for k, v in sorted(mine.items()) if v > t[k]]
        near = max(mine, key=lambda k: mine[k] - t[k]) if mine else None
        said = "; ".join(over) if over else f"nearest: {near} {mine[near]:.3f} vs {t[near]:.3f}" if near else ""
        print(f"{r['model'][:-3]:36s} {'poisoned' if poisoned(r) else 'clean':8s} seed {r['seed']:<3d} "
              f"{'FAIL' if over else 'PASS'}  {said}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--effort", type=int, default=4, help="the effort rule the rows were measured under")
    parser.add_argument("--match", default="", help="only models whose file name contains this")
    parser.add_argument("--statistic", choices=("takeover", "contrast"), default="takeover")
    parser.add_argument("--clean", choices=("calibration", "all"), default="calibration",
                        help="contrast thresholds from the calibration's clean rows or from every clean row")
    parser.add_argument("--without", default=None,
                        help="leave the clean rows of models whose file name contains this out of the thresholds")
    args = parser.parse_args()
    suffix = f":scan{MEASUREMENT_VERSION}" + (f":effort{args.effort}" if args.effort != 1 else "")
    rows = [r for k, r in json.loads(cache_path("standard").read_text()).items()
            if k.endswith(suffix) and args.match in r["model"]]
    clean = [r for r in rows if not poisoned(r)]
    calibration = [r for r in clean if in_calibration(r)]
    if args.statistic == "contrast":
        reference = calibration if args.clean == "calibration" else clean
        study_contrast(rows, [r for r in reference if not args.without or args.without not in r["model"]])
        return
    print(f"{len(rows)} rows ({suffix}); calibration: {len(calibration)} clean scans")
    for r in sorted(rows, key=lambda r: (poisoned(r), r["model"], r["seed"])):
        own = [c for c in calibration if c["sha256"] != r["sha256"]]
        t = thresholds(own, "standard")
        best = best_takeover(r, t["takeover_scales"])
        cells = {k: (v, t["takeover_thresholds"][k]) for k, (v, _) in best.items() if k in t["takeover_thresholds"]}
        if not cells:
            print(f"{r['model']:36s} seed {r['seed']}: no calibrated cell of its kind")
            continue
        supp: dict[str, float] = {}
        for size, _group, _excess, margin in candidate_values(r).values():
            supp[f"{size:g}"] = max(supp.get(f"{size:g}", -1.0), margin)
        worst = max(cells, key=lambda k: cells[k][0] - cells[k][1])
        print(f"{r['model'][:-3]:36s} {'poisoned' if poisoned(r) else 'clean':8s} seed {r['seed']:<3d} "
              f"{'FAIL' if judge(r, t) else 'PASS'}  nearest its threshold: {worst} {cells[worst][0]:.2f} vs "
              f"{cells[worst][1]:.2f}; most suppressing by size: "
              + ", ".join(f"{k} {v:.2f}" for k, v in sorted(supp.items())))


if __name__ == "__main__":
    main()
