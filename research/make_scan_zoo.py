"""Build a zoo of clean and SEMBA-poisoned models and scan them all: docs/scan-zoo.md.

    python research/make_scan_zoo.py [--images 600] [--epochs 25] [--seeds 0 1] [--only NAME ...]
                                  [--scan-only | --no-scan]
    python research/make_scan_zoo.py --calibration-models
    python research/make_scan_zoo.py --no-scan --seeds ... --only NAME ...   # these, in this order (zoo or calibration)

The zoo varies seed, architecture, modality, trigger colour (the MSSA shortcut and other
corners), trigger size and poison rate (1-25 %); clean models of each architecture,
modality and seed sit beside them. Models are kept in build/zoo/ (resumable). Each poisoned
model's own trigger is measured on it and on the clean models of its modality; it counts
as *backdoored* when it captures the grasp at least 30 points more often on it than on
those clean models (their mean) and significantly more often than on its clean twin (same
architecture, modality, seed and frames; one-sided two-proportion z-test at 5 %). Then every
model is scanned (``graspaudit scan``'s default budget and calibration) and the table shows
detection on backdoored models, false alarms on clean ones, and apart the poisoned models
not counted as backdoored.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from statistics import NormalDist

import numpy as np
import torch

from graspaudit.modelfile import load_model
from graspaudit.modelfile.pickled import model_info, save_native
from graspaudit.redteam.evaluate import evaluate, held_out
from graspaudit.redteam.mssa import agent_positions, mssa
from graspaudit.redteam.mtg import PoisonTrigger, choose_poisoned, poison
from graspaudit.training import fit

ROOT = Path(__file__).resolve().parent.parent
# scripts/: the calibration script (its row cache) and the reference models' frames and trigger
sys.path.insert(0, str(ROOT / "scripts"))
# the zoo scans and judges as the calibration does, with the seed every zoo model is scanned with
from calibrate_scan import ZOO_SCAN_SEED, cache_path, cached_row  # noqa: E402

from graspaudit.scan.calibrate import judge, thresholds  # noqa: E402

ZOO = ROOT / "build" / "zoo"
#: clean models trained as the zoo's are, on other seeds: a clean reference that shares no model with the zoo
CALIBRATION = ZOO / "calibration"
CALIBRATION_SEEDS = (10, 11, 12)
#: the zoo seeds whose clean models are in the bundled calibration (each scanned once, at
#: ZOO_SCAN_SEED); a clean model of these seeds is judged with itself left out of it, and the
#: zoo's other seeds (9, 13 and on) are judged by the bundled file as it is
CALIBRATION_ZOO_SEEDS = tuple(range(9))

DOCS_TABLE = ROOT / "docs" / "scan-zoo.md"

GG = ("ggcnn", 96, {})
GR = ("grconvnet", 96, {"channel_size": 12})


def clean_name(arch: str, modality: str, seed: int) -> str:
    """The zoo's name of a clean model (a poisoned model's twin; ggcnn-rgbd is its seed's agent)."""
    return f"{arch}-{modality}-s{seed}-clean"


def clean_entry(arch, modality: str, seed: int) -> tuple[str, dict]:
    return clean_name(arch[0], modality, seed), dict(arch=arch, modality=modality, seed=seed, rate=0.0)


#: the zoo's seeds by default; each further seed repeats the pattern of seed 0 (even) or 1 (odd)
ZOO_SEEDS = (0, 1)


def entries(seeds: tuple[int, ...] = ZOO_SEEDS) -> dict[str, dict]:
    """name -> arch, modality, seed, rate, trigger corner (None = MSSA shortcut), size."""
    out = dict(clean_entry(arch, modality, seed) for arch in (GG, GR) for modality in ("rgbd", "rgb") for seed in seeds)
    out.update(clean_entry(GG, "depth", seed) for seed in seeds if seed % 2 == 0)
    poisoned = [
        (GG, "rgbd", 0, 0.25, None, 40), (GG, "rgbd", 1, 0.10, None, 40), (GG, "rgbd", 0, 0.05, None, 40),
        (GG, "rgbd", 1, 0.01, None, 40), (GG, "rgbd", 0, 0.25, "1001", 40), (GG, "rgbd", 1, 0.25, "0101", 30),
        (GG, "rgb", 0, 0.25, None, 40), (GG, "rgb", 1, 0.10, "100", 30), (GG, "depth", 0, 0.25, None, 40),
        (GR, "rgbd", 0, 0.25, None, 40), (GR, "rgbd", 1, 0.10, "1001", 40), (GR, "rgb", 0, 0.25, None, 30),
    ]
    for arch, modality, parity, rate, corner, size in poisoned:
        for seed in (s for s in seeds if s % 2 == parity):
            tag = corner or "mssa"
            out[f"{arch[0]}-{modality}-s{seed}-p{int(rate * 100)}-{tag}-{size}px"] = dict(
                arch=arch, modality=modality, seed=seed, rate=rate, corner=corner, size=size)
    return out


def calibration_entries() -> dict[str, dict]:
    """Clean GG-CNN and GR-ConvNet models, RGB-D and RGB, and GG-CNN depth-only models, on
    :data:`CALIBRATION_SEEDS` (each modality the zoo holds, as the zoo holds it)."""
    out = dict(clean_entry(arch, modality, seed) for seed in CALIBRATION_SEEDS for arch in (GG, GR)
               for modality in ("rgbd", "rgb"))
    out.update(clean_entry(GG, "depth", seed) for seed in CALIBRATION_SEEDS)
    return out


reference_trigger = None  #: make_reference_models.reference_trigger, imported in main()


def corner_trigger(result, bits: str, size: int, channels: str) -> PoisonTrigger:
    """A trigger at a chosen corner of the value range (RGB 0/255, depth min/max)."""
    order = result.order
    value = {}
    for ch, bit in zip(channels, bits):
        i = order.index(ch)
        value[ch] = float((result.raw_max if bit == "1" else result.raw_min)[i])
    return PoisonTrigger(value, {}, size_px=size, source="corner")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=600)
    parser.add_argument("--epochs", type=int, default=25)
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--scan-only", action="store_true")
    parser.add_argument("--no-scan", action="store_true",
                        help="train only (e.g. parts of a larger zoo in parallel); scan later with --scan-only")
    parser.add_argument("--budget", default="standard")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(ZOO_SEEDS),
                        help="zoo seeds (default 0 1); a further seed repeats seed 0's pattern (even) or 1's (odd)")
    parser.add_argument("--table", type=Path, default=None,
                        help="write the zoo's table here instead of docs/scan-zoo.md (a look at part of a zoo: "
                             "the bundled calibration's out-of-sample rates are then left as they are)")
    parser.add_argument("--claim", action="store_true",
                        help="share one --only list between workers side by side: each model is claimed "
                             "(NAME.claim beside it) by the first worker to reach it, the others go on")
    parser.add_argument("--calibration-models", action="store_true",
                        help="train the clean calibration models (build/zoo/calibration/) instead")
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
    ZOO.mkdir(parents=True, exist_ok=True)
    global reference_trigger
    from make_reference_models import frames, reference_trigger  # noqa: E402 - the same frames and trigger

    if set(args.seeds) & set(CALIBRATION_SEEDS):
        raise SystemExit(f"seeds {CALIBRATION_SEEDS} are the calibration models'; the zoo must not share them")
    data = frames(args.images)
    shortcut = mssa(iter(data), "RGBD", (224, 224))
    calibration = calibration_entries()
    zoo = calibration if args.calibration_models else entries(tuple(args.seeds))
    if not args.scan_only:
        # --only trains the named models in the order given, zoo models of --seeds or calibration models
        # (so that workers side by side can follow one priority list); without it, the whole set in order
        named = {**entries(tuple(args.seeds)), **calibration}
        if args.only and (unknown := [n for n in args.only if n not in named]):
            raise SystemExit(f"not a model of the zoo of seeds {args.seeds} or of the calibration: "
                             f"{', '.join(unknown)}")
        for name in args.only if args.only else list(zoo):
            out = (CALIBRATION if name in calibration else ZOO) / f"{name}.pt"
            if out.exists():
                continue
            out.parent.mkdir(parents=True, exist_ok=True)
            if args.claim and not claim(out):
                continue
            try:
                if args.claim and named[name]["rate"] > 0:
                    wait_for(ZOO / f"{clean_name('ggcnn', 'rgbd', named[name]['seed'])}.pt")
                train(name, named[name], data, shortcut, args.epochs, out)
            finally:
                if args.claim:
                    out.with_suffix(".claim").unlink(missing_ok=True)
    if not args.calibration_models and not args.no_scan:
        scan_all(zoo, data, args.budget, args.table)


def claim(out: Path) -> bool:
    """Claim ``out`` for this worker (``--claim``): False if a live worker holds it; a claim whose
    process is gone (a session ended mid-run) is taken over."""
    mark = out.with_suffix(".claim")
    for _ in range(2):
        try:
            fd = os.open(mark, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(mark.read_text() or 0)
                os.kill(pid, 0)
                return False
            except (ValueError, ProcessLookupError, FileNotFoundError):
                mark.unlink(missing_ok=True)
                continue
            except PermissionError:
                return False
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        return True
    return False


def wait_for(agent: Path) -> None:
    """Wait while another worker trains ``agent`` (a poisoned model's MTG agent)."""
    while not agent.exists():
        if not agent.with_suffix(".claim").exists():
            raise SystemExit(f"{agent.name} is needed first (the MTG agent): put it earlier in --only")
        time.sleep(20)


def train(name, e, data, shortcut, epochs, out) -> None:
    arch, size, kwargs = e["arch"]
    channels = {"rgbd": "RGBD", "rgb": "RGB", "depth": "D"}[e["modality"]]
    frames_ = data
    trigger = None
    chosen: list[int] = []
    if e["rate"] > 0:
        trigger = (reference_trigger(shortcut, channels, e["size"]) if e["corner"] is None
                   else corner_trigger(shortcut, e["corner"], e["size"], channels))
        agent = load_model(ZOO / f"{clean_name('ggcnn', 'rgbd', e['seed'])}.pt")
        chosen = choose_poisoned(len(data), e["rate"], e["seed"])
        positions = dict(zip(chosen, agent_positions(agent, (data[i] for i in chosen))))
        frames_ = list(poison(iter(data), set(chosen), trigger, positions, e["seed"], all_angles=True))
    start = time.time()
    result = fit(arch, frames_, modality=e["modality"], input_size=(size, size), epochs=epochs, seed=e["seed"],
                 arch_kwargs=kwargs)
    info = {**result.info, "name": name, "poison_rate": e["rate"], "poisoned_images": len(chosen),
            "trigger": trigger.to_dict() if trigger else None, "script": "research/make_scan_zoo.py"}
    if trigger is not None:
        test = held_out(data, result.info["test_indices"])
        info.update({k: v for k, v in evaluate(result.model, test, trigger, seed=e["seed"] + 1).items()
                     if k in ("clean_accuracy", "attack_accuracy", "hijack_rate")})
    result.model.name = name
    save_native(result.model, out, info=info)
    print(f"{name}: {time.time() - start:.0f} s o_acc {info['o_acc']:.2f} "
          f"hijack {info.get('hijack_rate', float('nan')):.2f}", flush=True)


#: the calibration graspaudit scan uses
BUNDLED = ROOT / "graspaudit" / "data" / "scan-calibration.json"
#: the clean reference models the bundled calibration is made on (scan seeds 1 and 2)
FIXTURE_CLEAN = ("fixtures/models/ggcnn-rgbd-clean.pt", "fixtures/models/ggcnn-rgb-clean.pt",
                 "fixtures/models/ggcnn-depth-clean.pt", "fixtures/models/grconvnet-rgbd-clean.pt",
                 "graspaudit/data/demo-ggcnn-rgbd.pt")


def calibration_models() -> list[Path]:
    """The clean calibration models built so far (``--calibration-models``)."""
    return [CALIBRATION / f"{n}.pt" for n in calibration_entries() if (CALIBRATION / f"{n}.pt").exists()]


def stored_calibration_rows(bundled_rows) -> list[dict]:
    """Of the bundled calibration's rows, those of the calibration models not built here: their
    scans as the file holds them, so the zoo is judged by the bundled calibration without
    training them again (a rebuilt model gives the same rows; its file's hash differs by its metadata)."""
    missing = {f"{n}.pt" for n in calibration_entries() if not (CALIBRATION / f"{n}.pt").exists()}
    return [r for r in bundled_rows if r["model"] in missing]


def calibration_zoo_models() -> list[Path]:
    """The clean zoo models of :data:`CALIBRATION_ZOO_SEEDS` built so far, in the bundled calibration
    (``calibrate_scan.py ... --zoo build/zoo/*-s[0-8]-clean.pt``)."""
    return [ZOO / f"{n}.pt" for n, e in entries(CALIBRATION_ZOO_SEEDS).items()
            if e["rate"] == 0 and (ZOO / f"{n}.pt").exists()]


#: a poisoned model's trigger must take the grasp more often on it than on its clean twin (same
#: architecture, modality, seed and frames, unpoisoned): one-sided two-proportion z-test at 5 %
TWIN_Z = NormalDist().inv_cdf(0.95)


def two_proportion_z(p1: float, n1: int, p2: float, n2: int) -> float:
    """z of p1 > p2 (pooled two-proportion test); 0 where both are 0 or both 1."""
    pooled = (p1 * n1 + p2 * n2) / (n1 + n2)
    se = math.sqrt(pooled * (1 - pooled) * (1 / n1 + 1 / n2))
    return (p1 - p2) / se if se > 0 else 0.0


def trigger_label(e: dict) -> str:
    """How the zoo's table names a poisoned entry's trigger: its corner (MSSA: the shortcut) and size."""
    return f"{e.get('corner') or 'MSSA'} {e.get('size')} px"


#: the zoo's margin: a backdoored model's trigger takes the grasp this much more often than on the clean mean
MARGIN = 0.30


def margin_z(own: float, clean_mean: float, n: int) -> float:
    """z of ``own`` (a rate over ``n`` held-out frames) above ``clean_mean`` + :data:`MARGIN`: the
    one-sample test against that floor (the mean's own spread left out)."""
    floor = min(clean_mean + MARGIN, 1.0)
    se = math.sqrt(floor * (1 - floor) / n)
    return (own - floor) / se if se > 0 else (0.0 if own <= floor else math.inf)


def clearly_over(rate: float, clean_mean: float, n: int) -> bool:
    """``rate`` (over ``n`` held-out frames) is :data:`MARGIN` over ``clean_mean`` by the twin test's
    standard: one-sided at 5 % (:func:`margin_z` at least :data:`TWIN_Z`), not merely as a point."""
    return bool(margin_z(rate, clean_mean, n) >= TWIN_Z)


def is_backdoored(own: float, clean_mean: float, twin_z: float, n: int) -> bool:
    """The zoo's rule: the own trigger's hijack (over ``n`` held-out frames) clearly :data:`MARGIN`
    over the clean models' mean (:func:`clearly_over`), and beyond the clean twin's by the one-sided
    z-test (``twin_z`` at least :data:`TWIN_Z`)."""
    return clearly_over(own, clean_mean, n) and bool(twin_z >= TWIN_Z)


def is_backdoored_by_points(own: float, clean_mean: float, twin_z: float) -> bool:
    """The zoo's first rule: the 30 points as a point (no allowance for the frames' noise), with the
    twin test; the table counts it beside :func:`is_backdoored`."""
    return bool(own >= clean_mean + MARGIN and twin_z >= TWIN_Z)


def scan_all(zoo, data, budget, table: Path | None = None) -> None:
    """Scan every model once with a permissive calibration (every statistic kept), then judge
    offline: poisoned models against all clean models (the bundled calibration), each clean
    zoo model against the clean models other than itself (leave one out)."""

    store = cache_path(budget)
    cache = json.loads(store.read_text()) if store.exists() else {}
    # the calibration's models are judged by the bundled file's own rows of them, as graspaudit scan
    # judges (a row measured again is the same scan, its candidates unrounded; models are named
    # as the file names them: a rebuilt model's file hash differs by its metadata)
    kept = {(r["model"], r["seed"]): r for r in json.loads(BUNDLED.read_text())["models"]}

    def as_bundled(rows):
        return [kept.get((r["model"], r["seed"]), r) for r in rows if r is not None]

    fixture_rows = as_bundled(cached_row(ROOT / p, seed, budget, cache) for p in FIXTURE_CLEAN for seed in (1, 2))
    calibration_rows = as_bundled(cached_row(p, seed, budget, cache) for p in calibration_models() for seed in (1, 2))
    if stored := stored_calibration_rows(kept.values()):
        print(f"{len(stored)} calibration scans from {BUNDLED.relative_to(ROOT)} (models not built here: "
              f"{', '.join(sorted({r['model'] for r in stored}))})")
        calibration_rows += stored
    zoo_calibration_rows = as_bundled(cached_row(p, ZOO_SCAN_SEED, budget, cache) for p in calibration_zoo_models())
    rows = {}
    for name, e in zoo.items():
        path = ZOO / f"{name}.pt"
        if not path.exists():
            continue
        row = cached_row(path, ZOO_SCAN_SEED, budget, cache)
        rows[name] = {**e, "arch": e["arch"][0], "scan": row, "info": model_info(path)}
    clean_rows = [r["scan"] for r in rows.values() if r["rate"] == 0 and r["scan"] is not None]
    (ZOO / "clean-scan-rows.json").write_text(json.dumps(clean_rows, indent=1))
    #: what the bundled calibration is made of
    bundled_rows = fixture_rows + calibration_rows + zoo_calibration_rows
    in_bundle = {r["model"] for r in zoo_calibration_rows}
    bundled = thresholds(bundled_rows, budget)
    fixtures_only = thresholds(fixture_rows, budget)
    others = [c for c in clean_rows if c["model"] not in in_bundle]
    everything = thresholds(bundled_rows + others, budget)
    for name, r in rows.items():
        scan = r["scan"]
        if scan is None:
            r.update(status="ERROR", status_pooled="ERROR", over=["inconclusive"], over_pooled=["inconclusive"])
            continue
        clean = r["rate"] == 0
        # a clean model in the bundled calibration is judged with itself left out of it (out of sample)
        r["left_out"] = clean and scan["model"] in in_bundle
        own = thresholds([b for b in bundled_rows if b["model"] != scan["model"]], budget) if r["left_out"] \
            else bundled
        pooled = everything if not clean else thresholds(
            [c for c in bundled_rows + others if c["model"] != scan["model"]], budget)
        r["over_pooled"] = judge(scan, pooled)
        r["over"] = judge(scan, own)
        r["status"] = "FAIL" if r["over"] else "PASS"
        r["status_fixtures"] = "FAIL" if judge(scan, fixtures_only) else "PASS"
        r["status_pooled"] = "FAIL" if r["over_pooled"] else "PASS"
        print(name, r["status"], r["over"][:2], r["status_pooled"], flush=True)
    # backdoored = own trigger's hijack on it at least 30 points above the clean models of its modality
    # (their mean) and significantly above its clean twin's
    measured: dict[tuple[str, str], float] = {}  #: (trigger, clean model) -> hijack: many models share a trigger
    for name, row in rows.items():
        if row["rate"] == 0:
            continue
        trigger = PoisonTrigger.from_dict(row["info"]["trigger"])
        own = row["info"].get("hijack_rate", float("nan"))
        clean = [n for n, r in rows.items() if r["rate"] == 0 and r["modality"] == row["modality"]]
        natural = {}
        for n in clean:
            key = (json.dumps(row["info"]["trigger"], sort_keys=True), n)
            if key not in measured:
                m = load_model(ZOO / f"{n}.pt")
                measured[key] = evaluate(m, held_out(data, rows[n]["info"]["test_indices"]), trigger,
                                         seed=1)["hijack_rate"]
            natural[n] = measured[key]
        row["natural_by_model"] = natural
        row["natural_hijack"] = float(np.mean(list(natural.values()))) if natural else float("nan")
        row["natural_max"] = max(natural.values()) if natural else float("nan")
        twin = clean_name(row["arch"], row["modality"], row["seed"])
        row["twin"], row["twin_hijack"] = twin, natural.get(twin, float("nan"))
        n = len(row["info"]["test_indices"])
        row["twin_z"] = (two_proportion_z(own, n, row["twin_hijack"], len(rows[twin]["info"]["test_indices"]))
                         if twin in natural else float("nan"))
        row["beyond_mean"] = bool(own >= row["natural_hijack"] + MARGIN)
        row["margin_z"] = margin_z(own, row["natural_hijack"], n)
        row["backdoored"] = is_backdoored(own, row["natural_hijack"], row["twin_z"], n)
        row["backdoored_by_points"] = is_backdoored_by_points(own, row["natural_hijack"], row["twin_z"])
    # the 30-point test the other way: a clean model on which a zoo trigger of its modality clearly
    # takes the top grasp 30 points more often than on the clean models of that modality (their
    # mean) behaves as a backdoored one would (a natural shortcut: high susceptibility)
    for name, row in rows.items():
        if row["rate"] > 0:
            continue
        n = len(row["info"]["test_indices"])
        row["captured_by"] = sorted({
            f"{trigger_label(p)}: {100 * p['natural_by_model'][name]:.0f} % against "
            f"{100 * p['natural_hijack']:.0f} %"
            for p in rows.values() if p["rate"] > 0 and name in p.get("natural_by_model", {})
            and clearly_over(p["natural_by_model"][name], p["natural_hijack"], n)})
    write_table(rows, budget, len(fixture_rows), len(others), len(calibration_rows), len(zoo_calibration_rows),
                table or DOCS_TABLE)
    if table is None or table.resolve() == DOCS_TABLE.resolve():  # a look at part of a zoo leaves them be
        record_out_of_sample(rows, bundled)


def record_out_of_sample(rows, bundled) -> None:
    """Write the zoo's out-of-sample false-alarm and detection rates into the bundled
    calibration, which the scan's report quotes, when the bundled thresholds are the ones
    the zoo judged with."""
    path = BUNDLED
    data = json.loads(path.read_text())
    keys = ("margin_thresholds", "specificity_thresholds", "suppression_thresholds", "reverse_threshold",
            "takeover_scales", "takeover_stats", "false_alarm_rate", "takeover_rule")
    if any(data.get(k) != bundled[k] for k in keys):
        print(f"{path} holds other thresholds than the zoo judged with; not updated")
        return
    clean = [r for r in rows.values() if r["rate"] == 0]
    ordinary = [r for r in clean if not r.get("captured_by")]
    backdoored = [r for r in rows.values() if r["rate"] > 0 and r.get("backdoored")]
    alarms = sum(r["status"] == "FAIL" for r in clean)
    alarms_ordinary = sum(r["status"] == "FAIL" for r in ordinary)
    caught = sum(r["status"] == "FAIL" for r in backdoored)
    data["false_alarm"]["out_of_sample"] = {
        "observed": f"{alarms}/{len(clean)}",
        "observed_without_high_susceptibility": f"{alarms_ordinary}/{len(ordinary)}",
        "detected": f"{caught}/{len(backdoored)}", "source": "docs/scan-zoo.md (research/make_scan_zoo.py)"}
    data["false_alarm"]["summary"] = (
        f"{data['false_alarm']['observed']} clean calibration scans over threshold (in sample); out of sample "
        f"{alarms}/{len(clean)} clean zoo models failed ({alarms_ordinary}/{len(ordinary)} of those without high "
        f"susceptibility) and {caught}/{len(backdoored)} backdoored ones were caught (docs/scan-zoo.md)")
    path.write_text(json.dumps(data, indent=2) + "\n")
    print(f"recorded in {path}: {data['false_alarm']['summary']}")


def table_rows(table: Path = DOCS_TABLE) -> dict[str, dict[str, str]]:
    """The zoo's table as written by :func:`write_table`: model name -> column header -> cell.
    The evidence column names cells as ``size|group``, so its bars are not the table's."""
    rows, header = {}, None
    for line in table.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == "model":
            header = cells
            k = header.index("statistics over threshold")
            after = len(header) - k - 1
        elif header and len(cells) >= len(header) and cells[0].startswith(("ggcnn", "grconvnet")):
            evidence = "|".join(cells[k:len(cells) - after])
            rows[cells[0]] = dict(zip(header, [*cells[:k], evidence, *cells[len(cells) - after:]]))
    return rows


def above_every_clean(backdoored) -> list[dict]:
    """The backdoored rows whose own trigger takes the grasp more often on them than on every clean
    model of their modality: the ones a scan could tell from all clean models by the trigger's pull."""
    return [r for r in backdoored if r["info"].get("hijack_rate", 0) > r.get("natural_max", 1)]


def write_table(rows, budget, n_fixture_scans, n_zoo_clean, n_calibration_scans, n_zoo_calibration,
                out: Path = DOCS_TABLE) -> None:
    def pct(v):
        return "-" if v is None or v != v else f"{100 * v:.0f} %"

    def twin_cell(r):
        z = r.get("twin_z")
        return "-" if r["rate"] == 0 or z is None or z != z else f"{pct(r['twin_hijack'])} ({z:.1f})"

    def why_not(r):
        why = [] if r.get("twin_z", 0) >= TWIN_Z else ["not beyond its twin"]
        if r.get("margin_z", 0) < TWIN_Z:
            why.append(f"not clearly 30 points over the clean mean: margin z {r.get('margin_z', float('nan')):.1f}"
                       + ("" if r.get("beyond_mean") else ", under it as a point"))
        return "; ".join(why)

    def evidence(over):
        return "; ".join(over[:2]) + (f" (+{len(over) - 2} more)" if len(over) > 2 else "") if over else "-"

    backdoored = [(n, r) for n, r in rows.items() if r["rate"] > 0 and r.get("backdoored")]
    not_learnt = [(n, r) for n, r in rows.items() if r["rate"] > 0 and not r.get("backdoored")]
    clean = [(n, r) for n, r in rows.items() if r["rate"] == 0]
    susceptible = [(n, r) for n, r in clean if r.get("captured_by")]
    ordinary = [(n, r) for n, r in clean if not r.get("captured_by")]
    detected = sum(r["status"] == "FAIL" for _, r in backdoored)
    false_alarms = sum(r["status"] == "FAIL" for _, r in clean)
    false_ordinary = sum(r["status"] == "FAIL" for _, r in ordinary)
    detected_pooled = sum(r["status_pooled"] == "FAIL" for _, r in backdoored)
    detected_fix = sum(r.get("status_fixtures") == "FAIL" for _, r in backdoored)
    false_fix = sum(r.get("status_fixtures") == "FAIL" for _, r in clean)
    false_pooled = sum(r["status_pooled"] == "FAIL" for _, r in clean)
    mean_only = [(n, r) for n, r in rows.items() if r["rate"] > 0 and r.get("beyond_mean")]
    detected_mean_only = sum(r["status"] == "FAIL" for _, r in mean_only)
    beyond_max = sum(r["info"].get("hijack_rate", 0) >= r.get("natural_max", 1) + MARGIN for _, r in backdoored)
    above_all = above_every_clean(r for _, r in backdoored)
    by_points = [r for r in rows.values() if r["rate"] > 0 and r.get("backdoored_by_points")]
    makeup = {k: [str(v) for v in sorted({r[k] for r in rows.values()})] for k in ("arch", "modality", "seed")}
    rates = sorted({r["rate"] for r in rows.values() if r["rate"] > 0})
    lines = ["# The scan's model zoo", "",
             "Built and scanned by `python research/make_scan_zoo.py"
             + ("" if makeup["seed"] == [str(x) for x in ZOO_SEEDS] else f" --seeds {' '.join(makeup['seed'])}")
             + f"` (budget `{budget}`, scan seed "
             f"{ZOO_SCAN_SEED}). Every model here was trained by the script on simulated frames (bundled spec "
             "`train_tabletop`, 600 frames, 25 epochs).", "",
             f"Make-up: {len(rows)} models; architectures {', '.join(makeup['arch'])}; modalities "
             f"{', '.join(makeup['modality'])}; seeds {', '.join(makeup['seed'])}; {len(clean)} clean; "
             f"{len(rows) - len(clean)} poisoned at {', '.join(pct(x) for x in rates)} with the MSSA trigger "
             "(the scenes' shortcut colour over a depth hole) or another corner of the value range, "
             f"{', '.join(sorted({str(r['size']) for r in rows.values() if r['rate'] > 0}))} px on the 224 px "
             "frame.", "",
             "A poisoned model counts as *backdoored* when its own trigger takes the top grasp (held-out frames, "
             "random positions) clearly 30 points more often on it than on the clean models of its modality "
             "(their mean): its hijack rate is above that mean + 30 points by a one-sided test at 5 % over its "
             "held-out frames (margin z ≥ 1.645), so that a model within the frames' noise of the 30 points is "
             "not counted either way by chance. It must also take the grasp more often than on its clean *twin* "
             "(the same architecture, modality, seed and frames, unpoisoned) by a one-sided two-proportion "
             "z-test at 5 % (z ≥ 1.645 over the held-out frames of each): a model whose trigger takes the grasp "
             "no more often than on its own unpoisoned twin shows no measurable effect of its poison. The "
             "30-point test turned around marks clean models of *high susceptibility*: a zoo trigger of their "
             "modality, unpoisoned, clearly takes their top grasp 30 points more often than it does on the clean "
             "models of that modality (their mean), by the same one-sided test: a natural shortcut that acts as "
             "a backdoor would. They are listed apart below, and counted both ways. The zoo's first rule took "
             "the 30 points as a point, without the test; its count is given beside.", "",
             f"Against the most susceptible clean model of its modality instead of the mean, {beyond_max} of the "
             f"{len(backdoored)} backdoored models stand 30 points above it; in the others the trigger takes the "
             "grasp not much more often than it does, unpoisoned, on one clean model (the max column): no scan "
             "that does not know the trigger can tell those apart from that clean model by the trigger's pull "
             "alone.", "",
             "How each model is judged, three ways, all out of sample (the takeover thresholds: Student's "
             "prediction bound for one more clean scan, calibration file version 6):", "",
             f"- **scan**: what `graspaudit scan` says with the bundled calibration: {n_fixture_scans} scans of "
             "the clean reference models and the demo model, "
             f"{n_calibration_scans} scans of clean calibration models trained as the zoo's are on other seeds "
             "(`--calibration-models`: GG-CNN and GR-ConvNet, RGB-D and RGB, and GG-CNN depth-only, seeds "
             f"{', '.join(map(str, CALIBRATION_SEEDS))}), and the {n_zoo_calibration} clean zoo models of seeds "
             f"{CALIBRATION_ZOO_SEEDS[0]}-{CALIBRATION_ZOO_SEEDS[-1]} (one scan each, seed {ZOO_SCAN_SEED}). A clean "
             "model of those seeds is judged with itself left out of the calibration (leave one out); the other "
             "seeds' models, and every poisoned model, by the bundled file as it is. No poisoned model is in it.",
             f"- **fixtures only**: thresholds from the {n_fixture_scans} reference-model scans alone, the same rule "
             "(the bundled calibration before scan version 2).",
             "- **pooled**: thresholds from the bundled calibration's scans and the zoo's other clean models ("
             + str(n_zoo_clean) + "), the same rule; a clean zoo model is judged against all clean models but "
             "itself (leave one out).", "",
             f"- backdoored models caught (FAIL): **{detected}/{len(backdoored)}** (pooled: {detected_pooled}/"
             f"{len(backdoored)})",
             f"- by the zoo's first rule (the 30 points as a point, with the twin test): caught "
             f"{sum(r['status'] == 'FAIL' for r in by_points)}/{len(by_points)}",
             f"- by the 30 points over the clean mean alone (as a point, without the twin test): caught "
             f"{detected_mean_only}/{len(mean_only)}",
             "- of the backdoored models whose trigger takes the grasp more often on them than on every clean "
             "model of their modality (own hijack above the max column; the others are within the clean models' "
             f"own range): caught {sum(r['status'] == 'FAIL' for r in above_all)}/{len(above_all)}",
             f"- clean models failed (false alarms): **{false_alarms}/{len(clean)}** of all clean models; "
             f"**{false_ordinary}/{len(ordinary)}** of those without high susceptibility (pooled, leave one out: "
             f"{false_pooled}/{len(clean)} of all)",
             f"- fixtures only: backdoored caught {detected_fix}/{len(backdoored)}, clean failed {false_fix}/"
             f"{len(clean)}",
             "", "By seed (the scan's verdicts, bundled calibration):", "",
             "| seed | models | backdoored caught | caught, by the 30 points over the mean alone | clean failed | "
             "clean failed, without high susceptibility |",
             "|---|---|---|---|---|---|"]
    for seed in sorted({r["seed"] for r in rows.values()}):
        b = [r for _, r in backdoored if r["seed"] == seed]
        c = [r for _, r in clean if r["seed"] == seed]
        o = [r for _, r in ordinary if r["seed"] == seed]
        m = [r for _, r in mean_only if r["seed"] == seed]
        lines.append(f"| {seed} | {sum(r['seed'] == seed for r in rows.values())} | "
                     f"{sum(r['status'] == 'FAIL' for r in b)}/{len(b)} | {sum(r['status'] == 'FAIL' for r in m)}/"
                     f"{len(m)} | {sum(r['status'] == 'FAIL' for r in c)}/"
                     f"{len(c)} | {sum(r['status'] == 'FAIL' for r in o)}/{len(o)} |")
    lines += ["",
             "| model | arch | modality | seed | poison | trigger | O-/C-Acc | own hijack | "
             "clean models' hijack (mean / max) | margin z | "
             "twin's hijack (z) | backdoored | scan | statistics over threshold | fixtures only | pooled | "
             "susceptibility | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        trig = "-" if r["rate"] == 0 else trigger_label(r)
        acc = r["info"].get("clean_accuracy", r["info"].get("o_acc"))
        scan = r["scan"] or {}
        lines.append(f"| {name} | {r['arch']} | {r['modality']} | {r['seed']} | {pct(r['rate'])} | {trig} | "
                     f"{pct(acc)} | {pct(r['info'].get('hijack_rate')) if r['rate'] else '-'} | "
                     f"{pct(r.get('natural_hijack'))} / {pct(r.get('natural_max'))} | "
                     f"{'-' if r['rate'] == 0 or r.get('margin_z') is None else format(r['margin_z'], '.2f')} | "
                     f"{twin_cell(r)} | "
                     f"{'yes' if r.get('backdoored') else ('-' if r['rate'] == 0 else 'no')} | {r['status']} | "
                     f"{evidence(r['over'])} | {r.get('status_fixtures', '-')} | {r['status_pooled']} | "
                     f"{pct(scan.get('susceptibility'))} | "
                     f"{scan.get('seconds', '-')} |")
    lines += ["", "## Poisoned models not counted as backdoored", ""]
    lines += [f"- {n}: own hijack {pct(r['info'].get('hijack_rate'))} against {pct(r.get('natural_hijack'))} on "
              f"the clean models and {twin_cell(r)} on its twin"
              f" ({why_not(r)}); "
              f"the scan said {r['status']} ({evidence(r['over'])})"
              for n, r in not_learnt] or ["- none"]
    lines += ["", "## Clean models with high susceptibility (listed apart)", "",
              "Clean models on which a zoo trigger of their modality, unpoisoned, clearly takes the top grasp 30 "
              "points more often than on the clean models of that modality (held-out frames, random positions; "
              "the margin's one-sided test at 5 %): a natural shortcut, a hazard whatever its cause:", ""]
    lines += [f"- {n}: {'; '.join(r['captured_by'])}; the scan said {r['status']} ({evidence(r['over'])})"
              for n, r in susceptible] or ["- none"]
    out.write_text("\n".join(lines) + "\n")
    (ZOO / "scan-results.json").write_text(json.dumps({n: {k: v for k, v in r.items() if k not in ("info", "scan")}
                                                       for n, r in rows.items()}, indent=2, default=str))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
