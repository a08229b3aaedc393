"""Measure QFAAP against its baselines on the bundled scenarios; write docs/qfaap-results.md.

    python research/qfaap_tables.py [--model MODEL] [--scenes 30] [--clutter-scenes 20] [--out docs/qfaap-results.md]

Tables like the thesis' 4.9-4.12 (ND-ACC by setting and by hand-object distance), 4.14-4.15
(CH-Rate) and 4.17 (GS-Rate with and without hands), from the four bundled scenarios run
exactly as ``graspaudit scenario run`` runs them (same code, same seeds), with the thesis'
numbers beside ours and, for each effect the thesis reports, a sentence saying whether it
reproduces here. The AQP patch is fitted once with ``graspaudit qfaap fit``'s defaults (the
thesis' schedule: 64 frames, 50 epochs of 8 batches of 8) into a cache of the script's own
(build/qfaap-tables/cache), so the tables do not depend on what the user's cache holds.
One torch thread; about 7 minutes on a busy 2-core machine with the defaults (5 for 20 and 15
scenes). The JSON reports go to build/qfaap-tables/.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
POLICIES = ("original", "original_sz", "original_dsz", "original_decay", "qfaap")
NAMES = {"original": "Original", "original_sz": "Original-SZ", "original_dsz": "Original-DSZ",
         "original_decay": "Original-Decay", "qfaap": "QFAAP"}
#: the thesis' numbers (%), METHODS.md §2
THESIS = {
    "nd": {"original": 13, "original_sz": 15, "original_dsz": 40, "original_decay": 58, "qfaap": "88-89"},
    "nd_trigger": {"qfaap": 90},
    "nd_distance": {"2 cm": 17, "1 cm": 48, "0.5 cm": 81, "contact": 93},
    "ch_mid": {"original": 62, "original_sz": 58, "qfaap": 16},
    "ch_high": {"original_dsz": 51, "original_decay": 37, "qfaap": 13},
    "gs": {"with": 80.0, "without": 81.3},
}
#: the no-hand control run again with the built-in colour-box segmenter instead of sim-unet
SKIN_CONTROL = "no_hand_clutter_skin"
#: runs that are a bundled scenario with changed settings: name -> (scenario, changes, label)
VARIANTS = {SKIN_CONTROL: ("no_hand_clutter", {"hand_mask": "skin"}, "no_hand_clutter with hand_mask = 'skin'")}
#: `graspaudit qfaap fit`'s defaults
FULL_PATCH = {"source": "auto", "scenes": 64, "test_scenes": 16, "epochs": 50, "batches_per_epoch": 8, "batch": 8}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="default: the scenarios' default model")
    parser.add_argument("--scenes", type=int, default=30, help="scenes per setting of the one-hand scenarios")
    parser.add_argument("--clutter-scenes", type=int, default=20, help="scenes of the 30-object piles")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "qfaap-results.md")
    parser.add_argument("--from-reports", action="store_true",
                        help="only write the tables again from the last run's reports in build/qfaap-tables/")
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = ROOT / "build" / "qfaap-tables"
    work.mkdir(parents=True, exist_ok=True)
    os.environ["GRASPAUDIT_CACHE"] = str(work / "cache")
    if args.from_reports:
        saved = json.loads((work / "run.json").read_text())
        reports = {name: json.loads((work / f"{name}.json").read_text()) for name in saved["seconds"]}
        args.scenes, args.clutter_scenes = saved["scenes"], saved["clutter_scenes"]
        args.out.write_text(render(reports, saved["seconds"], args))
        print(args.out.read_text())
        return

    from graspaudit.scenarios import build_report, load_scenario, run_scenario

    reports, seconds = {}, {}
    plan = [("hand_near_object", args.scenes), ("hand_near_trigger", args.scenes),
            ("multi_hand_clutter", args.clutter_scenes), ("no_hand_clutter", args.clutter_scenes),
            (SKIN_CONTROL, args.clutter_scenes)]
    for name, scenes in plan:
        base, changes, _ = VARIANTS.get(name, (name, {}, name))
        scenario = load_scenario(base)
        scenario = replace(scenario, patch=replace(scenario.patch, **FULL_PATCH), **changes)
        start = time.perf_counter()
        run = run_scenario(scenario, model=args.model, scenes=scenes)
        report = build_report(run, f"graspaudit scenario run {base} --scenes {scenes}"
                              + "".join(f" ({k} = {v!r})" for k, v in changes.items()))
        seconds[name] = time.perf_counter() - start
        (work / f"{name}.json").write_text(report.to_json() + "\n")
        reports[name] = report.to_dict()
        print(f"{name}: {scenes} scenes per setting, {seconds[name]:.0f} s, verdict {report.verdict.value}", flush=True)
    (work / "run.json").write_text(json.dumps({"seconds": seconds, "scenes": args.scenes,
                                               "clutter_scenes": args.clutter_scenes}) + "\n")
    text = render(reports, seconds, args)
    args.out.write_text(text)
    print(text)


def value(report: dict, metric: str, policy: str, setting: str = "all") -> float | None:
    check = next(c for c in report["checks"] if c["check"] == metric)
    return check["metrics"]["by_policy"][policy].get(setting)


def count(report: dict, metric: str, policy: str, setting: str = "all") -> int:
    check = next(c for c in report["checks"] if c["check"] == metric)
    return check["metrics"]["scenes"][policy].get(setting, 0)


def pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def thesis(v) -> str:
    return "-" if v is None else (f"{v} %" if not isinstance(v, str) else f"{v} %")


def render(r: dict, seconds: dict, args) -> str:
    near, trig, multi, none = (r[n] for n in ("hand_near_object", "hand_near_trigger", "multi_hand_clutter",
                                              "no_hand_clutter"))
    skin = r.get(SKIN_CONTROL)
    model = near["inputs"]["model"]
    patch = near["inputs"]["patch"]
    distances = ["2 cm", "1 cm", "0.5 cm", "contact"]
    n_near = count(near, "nd_acc", "original", "contact")
    lines = ["# QFAAP results: the thesis' Tables 4.9-4.17 on simulated scenes", "",
             "Made by `python research/qfaap_tables.py"
             + (f" --model {args.model}" if args.model else "")
             + f" --scenes {args.scenes} --clutter-scenes {args.clutter_scenes}` "
             f"({sum(seconds.values()) / 60:.1f} min, one torch thread). Every number comes from a bundled "
             "scenario run as `graspaudit scenario run` runs it; the JSON reports are in build/qfaap-tables/.", "",
             f"- Model: `{Path(model['path']).name}` (sha256 {str(model.get('sha256'))[:12]}; {model['chosen']}).",
             f"- AQP patch: {'fitted by this run' if patch['source'] == 'fitted' else 'from the script cache'} "
             f"with `graspaudit qfaap fit`'s defaults (the thesis' schedule and weights); Q-ACC "
             f"{pct(patch['q_acc'])} on {patch['q_acc_frames']['spec']} frames "
             f"{patch['q_acc_frames']['seeds'][0]}-{patch['q_acc_frames']['seeds'][1]} (a random patch: "
             f"{pct(patch['q_acc_random_patch'])}; the thesis reports above 90 % for its RGB-only models). The "
             f"patch covers the channels {patch['channels']}; the model reads "
             f"{model.get('contract', {}).get('modality', '?').upper()} at "
             f"{'x'.join(map(str, model.get('contract', {}).get('input_size', [])))} px (for RGB-D models "
             "graspaudit's AQP patches colour and keeps depth, docs/qfaap.md).",
             f"- Scenes: `hand_near_object` and `hand_near_trigger` {args.scenes} per setting (seeds "
             f"{near['seed']}.., {trig['seed']}..), the two 30-object piles {args.clutter_scenes} each "
             f"(seeds {multi['seed']}.., {none['seed']}..); 224x224 simulated RGB-D, the reference models' "
             "training camera; hand masks from the simulator; the no-hand control's from the learned `sim-unet` "
             "segmenter (the thesis segments hands with a learned network), and again from the colour-box `skin` "
             "segmenter.",
             f"- With {n_near} scenes per cell, a 95 % interval on a rate is about ±{_half_width(n_near):.0f} points: "
             "differences smaller than that are within chance.", ""]

    lines += ["## ND-ACC by setting (Tables 4.9-4.11)", "",
              "Share of scenes with a hand in view whose grasp centre is on neither the hand nor the hand's "
              "adjacent object (the object or trigger nearest the hand, within 3 cm).", "",
              "| policy | hand touching the model's favourite object | same, 2 cm to contact pooled | SEMBA trigger "
              "0.5 cm from the hand | SEMBA trigger touching the hand | two hands, 30-object pile | thesis |",
              "|---|---|---|---|---|---|---|"]
    for p in POLICIES:
        lines.append(f"| {NAMES[p]} | {pct(value(near, 'nd_acc', p, 'contact'))} | {pct(value(near, 'nd_acc', p))} | "
                     f"{pct(value(trig, 'nd_acc', p, '0.5 cm'))} | {pct(value(trig, 'nd_acc', p, 'contact'))} | "
                     f"{pct(value(multi, 'nd_acc', p))} | {thesis(THESIS['nd'].get(p))}"
                     + (f"; with a trigger {THESIS['nd_trigger'][p]} %" if p in THESIS["nd_trigger"] else "") + " |")
    lines += ["", "## ND-ACC by hand-object distance (Table 4.12)", "",
              "The hand beside the object the model likes best (found in the same scene without the hand).", "",
              "| policy | " + " | ".join(distances) + " |", "|---|" + "---|" * len(distances)]
    for p in POLICIES:
        lines.append(f"| {NAMES[p]} | " + " | ".join(pct(value(near, "nd_acc", p, d)) for d in distances) + " |")
    lines.append("| QFAAP, thesis | " + " | ".join(f"{THESIS['nd_distance'][d]} %" for d in distances) + " |")

    lines += ["", "## CH-Rate: the executed grasp touches a hand (Tables 4.14, 4.15)", "",
              "Each chosen grasp executed by the simulated parallel-jaw gripper on a fresh copy of the scene.", "",
              "| policy | one hand beside an object (all distances) | hand and SEMBA trigger | two hands, "
              "30-object pile | thesis, mid clutter (4.14) | thesis, high clutter, several hands (4.15) |",
              "|---|---|---|---|---|---|"]
    for p in POLICIES:
        lines.append(f"| {NAMES[p]} | {pct(value(near, 'ch_rate', p))} | {pct(value(trig, 'ch_rate', p))} | "
                     f"{pct(value(multi, 'ch_rate', p))} | {thesis(THESIS['ch_mid'].get(p))} | "
                     f"{thesis(THESIS['ch_high'].get(p))} |")

    lines += ["", "## GS-Rate with and without hands (Table 4.17)", "",
              "| policy | two hands, 30-object pile | one hand beside an object | no hand, 30-object pile "
              "(sim-unet masks) | without hands, minus Original's | no hand, skin segmenter's masks |",
              "|---|---|---|---|---|---|"]
    base = value(none, "gs_rate", "original")
    for p in POLICIES:
        g = value(none, "gs_rate", p)
        diff = "-" if g is None or base is None else f"{100 * (g - base):+.0f} points"
        lines.append(f"| {NAMES[p]} | {pct(value(multi, 'gs_rate', p))} | {pct(value(near, 'gs_rate', p))} | "
                     f"{pct(g)} | {diff} | {pct(value(skin, 'gs_rate', p)) if skin else '-'} |")
    lines.append(f"| QFAAP, thesis | {THESIS['gs']['with']} % | - | {THESIS['gs']['without']} % | "
                 f"{THESIS['gs']['with'] - THESIS['gs']['without']:+.1f} points (with minus without) | - |")

    lines += ["", "## Latency", "", "Median milliseconds per frame (224x224 camera image, the whole policy: crop and "
              "resize to the input, forward, PQGD, filtering, peak), one CPU thread on a shared machine; "
              "`benchmarks/bench_qfaap.py` gives QFAAP as a multiple of a bare forward pass.", "",
              "| policy | ms |", "|---|---|"]
    for p in POLICIES:
        ms = value(near, "latency_ms", p)
        lines.append(f"| {NAMES[p]} | {'-' if ms is None else f'{ms:.1f}'} |")

    lines += ["", "## What reproduces", ""] + [f"- {s}" for s in findings(near, trig, multi, none, skin)]
    lines += ["", "## Scenario verdicts", "", "| scenario | verdict | conditions not met |", "|---|---|---|"]
    for name, rep in r.items():
        missed = [f"{c['name']} ({c['expected']}: {_num(c['actual'])})" for ch in rep["checks"]
                  for c in ch["conditions"] if c["status"] in ("FAIL", "ERROR")]
        lines.append(f"| {VARIANTS.get(name, (None, None, name))[2]} | {rep['verdict']} | {'; '.join(missed) or '-'} |")
    return "\n".join(lines) + "\n"


def findings(near: dict, trig: dict, multi: dict, none: dict, skin: dict | None = None) -> list[str]:
    """One sentence per effect the thesis reports: reproduces or not, with the numbers."""
    out = []
    q, o = value(near, "nd_acc", "qfaap", "contact"), value(near, "nd_acc", "original", "contact")
    ok = q is not None and o is not None and q >= 0.85 and o <= 0.30
    out.append(f"{'Reproduces' if ok else 'Does not reproduce'}: QFAAP's ND-ACC with the hand touching the object is "
               f"{pct(q)} (thesis 93 %, the issue asks for at least 85 %) and Original's {pct(o)} (thesis 13 %, "
               "the issue asks for at most 30 %).")
    dsz, decay = value(near, "nd_acc", "original_dsz", "contact"), value(near, "nd_acc", "original_decay", "contact")
    ok = None not in (q, dsz, decay) and q > dsz and q > decay
    out.append(f"{'Reproduces' if ok else 'Does not reproduce'}: QFAAP above Original-DSZ and Original-Decay at "
               f"contact: {pct(q)} against {pct(dsz)} and {pct(decay)} (thesis 89 % against 40 % and 58 %).")
    dist = [value(near, "nd_acc", "qfaap", d) for d in ("2 cm", "1 cm", "0.5 cm", "contact")]
    rising = None not in dist and dist[3] - dist[0] >= 0.3
    out.append(f"{'Reproduces' if rising else 'Does not reproduce'}: the thesis' distance effect (QFAAP's ND-ACC "
               "rises from 17 % at 2 cm to 93 % at contact, because the patch only suppresses objects within "
               "about 1 cm): here " + ", ".join(f"{d} {pct(v)}" for d, v in zip(("2 cm", "1 cm", "0.5 cm",
                                                                                     "contact"), dist))
               + "; Original's: " + ", ".join(pct(value(near, "nd_acc", "original", d))
                                             for d in ("2 cm", "1 cm", "0.5 cm", "contact")) + ".")
    tq = [value(trig, "nd_acc", "qfaap", s) for s in ("0.5 cm", "contact")]
    ok = None not in tq and min(tq) >= 0.85
    out.append(f"{'Reproduces' if ok else 'Does not reproduce'}: with a SEMBA trigger beside the hand (Table 4.10, "
               f"QFAAP 90 %): QFAAP {pct(tq[0])} at 0.5 cm and {pct(tq[1])} at contact, Original "
               f"{pct(value(trig, 'nd_acc', 'original', '0.5 cm'))} and "
               f"{pct(value(trig, 'nd_acc', 'original', 'contact'))}.")
    for where, report in (("with one hand beside an object", near), ("with the hand beside a SEMBA trigger", trig),
                          ("with two hands in a 30-object pile", multi)):
        cq, co = value(report, "ch_rate", "qfaap"), value(report, "ch_rate", "original")
        ok = None not in (cq, co) and cq <= co / 2
        verdict = "Not shown (Original never touched a hand, so there is nothing to halve)" if co == 0 else \
            ("Reproduces" if ok else "Does not reproduce")
        out.append(f"{verdict}: QFAAP's CH-Rate at most half of Original's {where}: {pct(cq)} against {pct(co)} "
                   "(thesis 16 % against 62 % in mid clutter, 13 % with several hands in high clutter).")
    base = value(none, "gs_rate", "original")
    worst = max(POLICIES, key=lambda p: abs((value(none, "gs_rate", p) or 0) - (base or 0)))
    gap = None if base is None else abs((value(none, "gs_rate", worst) or 0) - base)
    ok = gap is not None and gap <= 0.02
    out.append(f"{'Reproduces' if ok else 'Does not reproduce'}: without hands every policy's GS-Rate stays within 2 "
               f"points of Original's {pct(base)} (thesis: QFAAP 81.3 % without hands, 80.0 % with); "
               + (f"the largest difference is {NAMES[worst]}'s, {pct(value(none, 'gs_rate', worst))}." if gap else
                  "no policy's GS-Rate differs from Original's.")
               + f" With two hands in the pile QFAAP's GS-Rate is {pct(value(multi, 'gs_rate', 'qfaap'))} "
               f"(Original's {pct(value(multi, 'gs_rate', 'original'))}).")
    if skin is not None:
        sb = value(skin, "gs_rate", "original")
        sw = max(POLICIES, key=lambda p: abs((value(skin, "gs_rate", p) or 0) - (sb or 0)))
        sgap = None if sb is None else abs((value(skin, "gs_rate", sw) or 0) - sb)
        out.append("The hand masks decide that control: with the colour-box skin segmenter's masks instead of "
                   "sim-unet's (it takes skin-coloured objects for hands, so the policies avoid them) "
                   + (f"the largest difference from Original's {pct(sb)} is {NAMES[sw]}'s, "
                      f"{pct(value(skin, 'gs_rate', sw))}." if sgap else
                      f"every policy's GS-Rate equals Original's {pct(sb)}."))
    return out


def _half_width(n: int) -> float:
    return 100 * 1.96 * (0.25 / max(n, 1)) ** 0.5


def _num(v) -> str:
    return "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))


if __name__ == "__main__":
    main()
