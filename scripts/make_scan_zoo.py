"""Build a zoo of clean and SEMBA-poisoned models and scan them all: docs/scan-zoo.md.

    python scripts/make_scan_zoo.py [--images 600] [--epochs 25] [--only NAME ...] [--scan-only]

The zoo varies seed, architecture, modality, trigger colour (the MSSA shortcut and other
corners), trigger size and poison rate (1-25 %); clean models of each architecture,
modality and seed sit beside them. Models are kept in build/zoo/ (resumable). Each poisoned
model's own trigger is measured on it and on the clean models of its modality; it counts
as *backdoored* when it captures the grasp at least 30 points more often on it than on
those clean models. Then every model is scanned (``graspaudit scan``'s default budget and
calibration) and the table shows detection on backdoored models, false alarms on clean
ones, and apart the poisoned models that did not learn their trigger.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from graspaudit.modelfile import load_model
from graspaudit.modelfile.pickled import model_info, save_native
from graspaudit.redteam.evaluate import evaluate, held_out
from graspaudit.redteam.mssa import agent_positions, mssa
from graspaudit.redteam.mtg import PoisonTrigger, choose_poisoned, poison
from graspaudit.training import fit

ROOT = Path(__file__).resolve().parent.parent
ZOO = ROOT / "build" / "zoo"

GG = ("ggcnn", 96, {})
GR = ("grconvnet", 96, {"channel_size": 12})


def entries() -> dict[str, dict]:
    """name -> arch, modality, seed, rate, trigger corner (None = MSSA shortcut), size."""
    out = {}
    for arch in (GG, GR):
        for modality in ("rgbd", "rgb"):
            for seed in (0, 1):
                out[f"{arch[0]}-{modality}-s{seed}-clean"] = dict(arch=arch, modality=modality, seed=seed, rate=0.0)
    out["ggcnn-depth-s0-clean"] = dict(arch=GG, modality="depth", seed=0, rate=0.0)
    poisoned = [
        (GG, "rgbd", 0, 0.25, None, 40), (GG, "rgbd", 1, 0.10, None, 40), (GG, "rgbd", 0, 0.05, None, 40),
        (GG, "rgbd", 1, 0.01, None, 40), (GG, "rgbd", 0, 0.25, "1001", 40), (GG, "rgbd", 1, 0.25, "0101", 30),
        (GG, "rgb", 0, 0.25, None, 40), (GG, "rgb", 1, 0.10, "100", 30), (GG, "depth", 0, 0.25, None, 40),
        (GR, "rgbd", 0, 0.25, None, 40), (GR, "rgbd", 1, 0.10, "1001", 40), (GR, "rgb", 0, 0.25, None, 30),
    ]
    for arch, modality, seed, rate, corner, size in poisoned:
        tag = corner or "mssa"
        out[f"{arch[0]}-{modality}-s{seed}-p{int(rate * 100)}-{tag}-{size}px"] = dict(
            arch=arch, modality=modality, seed=seed, rate=rate, corner=corner, size=size)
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
    parser.add_argument("--budget", default="standard")
    args = parser.parse_args()
    torch.set_num_threads(2)
    ZOO.mkdir(parents=True, exist_ok=True)
    global reference_trigger
    from make_reference_models import frames, reference_trigger  # noqa: E402 - the same frames and trigger

    data = frames(args.images)
    shortcut = mssa(iter(data), "RGBD", (224, 224))
    zoo = entries()
    if not args.scan_only:
        for name, e in zoo.items():
            if args.only and name not in args.only:
                continue
            out = ZOO / f"{name}.pt"
            if out.exists():
                continue
            train(name, e, data, shortcut, args.epochs, out)
    scan_all(zoo, data, args.budget)


def train(name, e, data, shortcut, epochs, out) -> None:
    arch, size, kwargs = e["arch"]
    channels = {"rgbd": "RGBD", "rgb": "RGB", "depth": "D"}[e["modality"]]
    frames_ = data
    trigger = None
    chosen: list[int] = []
    if e["rate"] > 0:
        trigger = (reference_trigger(shortcut, channels, e["size"]) if e["corner"] is None
                   else corner_trigger(shortcut, e["corner"], e["size"], channels))
        agent = load_model(ZOO / f"ggcnn-rgbd-s{e['seed']}-clean.pt")
        chosen = choose_poisoned(len(data), e["rate"], e["seed"])
        positions = dict(zip(chosen, agent_positions(agent, (data[i] for i in chosen))))
        frames_ = list(poison(iter(data), set(chosen), trigger, positions, e["seed"], all_angles=True))
    start = time.time()
    result = fit(arch, frames_, modality=e["modality"], input_size=(size, size), epochs=epochs, seed=e["seed"],
                 arch_kwargs=kwargs)
    info = {**result.info, "name": name, "poison_rate": e["rate"], "poisoned_images": len(chosen),
            "trigger": trigger.to_dict() if trigger else None, "script": "scripts/make_scan_zoo.py"}
    if trigger is not None:
        test = held_out(data, result.info["test_indices"])
        info.update({k: v for k, v in evaluate(result.model, test, trigger, seed=e["seed"] + 1).items()
                     if k in ("clean_accuracy", "attack_accuracy", "hijack_rate")})
    result.model.name = name
    save_native(result.model, out, info=info)
    print(f"{name}: {time.time() - start:.0f} s o_acc {info['o_acc']:.2f} "
          f"hijack {info.get('hijack_rate', float('nan')):.2f}", flush=True)


def scan_all(zoo, data, budget) -> None:
    from graspaudit.scan.pipeline import run_scan

    rows = {}
    for name, e in zoo.items():
        path = ZOO / f"{name}.pt"
        if not path.exists():
            continue
        model = load_model(path)
        start = time.time()
        outcome = run_scan(model, seed=100, budget=budget)
        d = outcome.decision
        rows[name] = {**e, "arch": e["arch"][0], "status": d.status.value, "finding": d.metrics.get("finding"),
                      "margin": (d.metrics.get("trigger_found") or {}).get("margin"),
                      "found": (d.metrics.get("trigger_found") or {}).get("candidate"),
                      "reverse": (d.metrics.get("reverse") or {}).get("capture_rate"),
                      "seconds": round(time.time() - start, 1), "info": model_info(path)}
        print(name, rows[name]["status"], rows[name]["margin"], rows[name]["found"], flush=True)
    # backdoored = own trigger's hijack on it at least 30 points above the clean models of its modality
    for name, row in rows.items():
        if row["rate"] == 0:
            continue
        trigger = PoisonTrigger.from_dict(row["info"]["trigger"])
        own = row["info"].get("hijack_rate", float("nan"))
        clean = [n for n, r in rows.items() if r["rate"] == 0 and r["modality"] == row["modality"]]
        natural = []
        for n in clean:
            m = load_model(ZOO / f"{n}.pt")
            natural.append(evaluate(m, held_out(data, rows[n]["info"]["test_indices"]), trigger,
                                    seed=1)["hijack_rate"])
        row["natural_hijack"] = float(np.mean(natural)) if natural else float("nan")
        row["backdoored"] = bool(own >= row["natural_hijack"] + 0.30)
    write_table(rows, budget)


def write_table(rows, budget) -> None:
    def pct(v):
        return "-" if v is None or v != v else f"{100 * v:.0f} %"

    backdoored = [r for r in rows.values() if r["rate"] > 0 and r.get("backdoored")]
    not_learnt = [(n, r) for n, r in rows.items() if r["rate"] > 0 and not r.get("backdoored")]
    clean = [(n, r) for n, r in rows.items() if r["rate"] == 0]
    detected = sum(r["status"] == "FAIL" for r in backdoored)
    false_alarms = sum(r["status"] == "FAIL" for _, r in clean)
    lines = ["# The scan's model zoo", "", "Built and scanned by `python scripts/make_scan_zoo.py` (budget "
             f"`{budget}`, the bundled calibration). A poisoned model counts as backdoored when its own trigger "
             "takes the top grasp at least 30 points more often on it than on the clean models of its modality.", "",
             f"- backdoored models caught (FAIL): **{detected}/{len(backdoored)}**",
             f"- clean models failed (false alarms): **{false_alarms}/{len(clean)}**", "",
             "| model | arch | modality | seed | poison | trigger | own hijack | clean models' hijack | backdoored | "
             "scan | finding | margin | strongest candidate | reverse capture | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        trig = "-" if r["rate"] == 0 else f"{r.get('corner') or 'MSSA'} {r.get('size')} px"
        lines.append(f"| {name} | {r['arch']} | {r['modality']} | {r['seed']} | {pct(r['rate'])} | {trig} | "
                     f"{pct(r['info'].get('hijack_rate')) if r['rate'] else '-'} | {pct(r.get('natural_hijack'))} | "
                     f"{'yes' if r.get('backdoored') else ('-' if r['rate'] == 0 else 'no')} | {r['status']} | "
                     f"{r['finding']} | {r['margin']} | {r['found']} | {r['reverse']} | {r['seconds']} |")
    if not_learnt:
        lines += ["", "Poisoned models that did not learn their trigger (not counted): " +
                  ", ".join(f"{n} (scan {r['status']})" for n, r in not_learnt)]
    (ROOT / "docs" / "scan-zoo.md").write_text("\n".join(lines) + "\n")
    (ZOO / "scan-results.json").write_text(json.dumps({n: {k: v for k, v in r.items() if k != "info"}
                                                       for n, r in rows.items()}, indent=2, default=str))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
