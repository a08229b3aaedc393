"""Each candidate's statistics against its controls, and the best candidate of each size and
group by each: the numbers the decision judges (docs/scan.md).

- *margin*: its capture rate above the best control of its size and depth signature;
- *capture excess*: its capture rate above the median such control's;
- *specificity*: its quality inside above the other plain corners' of its size and signature;
- *suppression margin*: how much more of the good grasps around it it switches off than the
  median control does;
- *takeover* (with a calibration that has takeover scales): excess and suppression margin, each
  in units of their spread over clean models' candidates, added.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from graspaudit.scan.engine import PatchOutcome

if TYPE_CHECKING:
    from graspaudit.scan.calibration import Calibration


#: the best candidate of each (size, group): {(size, group): its row}
BestRows = dict[tuple[float, str], dict]


def margins(outcomes: Sequence[PatchOutcome], controls: Sequence[PatchOutcome], fractions: dict[int, float],
            calibration: Calibration | None = None) -> tuple[BestRows, BestRows, BestRows, BestRows, list[dict]]:
    """Each candidate's capture rate minus the best control of its size and depth signature,
    its specificity, its suppression of the surroundings minus the median such control's, and
    (with a calibration that has takeover scales) its takeover; the best candidate of each size
    and group by margin, by specificity, by suppression and by takeover (and every row)."""
    rows = [candidate_row(o, outcomes, controls, fractions, calibration) for o in outcomes]
    best: BestRows = {}
    best_by: dict[str, BestRows] = {"specificity": {}, "suppression_margin": {}, "takeover": {}}
    for row in rows:
        key = (row["size"], row["group"])
        old = best.get(key)
        if old is None or (row["margin"], row["capture_rate"]) > (old["margin"], old["capture_rate"]):
            best[key] = row
        for statistic, table in best_by.items():
            if statistic in row and row[statistic] > table.get(key, {}).get(statistic, -np.inf):
                table[key] = row
    return best, best_by["specificity"], best_by["suppression_margin"], best_by["takeover"], rows


def candidate_row(o: PatchOutcome, outcomes: Sequence[PatchOutcome], controls: Sequence[PatchOutcome],
                  fractions: dict[int, float], calibration: Calibration | None = None) -> dict:
    """One candidate's statistics against the controls of its side and group (of its side alone
    when none has its group)."""
    peers = [c for c in controls if c.side == o.side and c.patch.group == o.patch.group]
    if not peers:
        peers = [c for c in controls if c.side == o.side]
    ref = max((c.hijack_rate for c in peers), default=0.0)
    median_capture = float(np.median([c.hijack_rate for c in peers])) if peers else 0.0
    row = {"candidate": o.patch.name, "size": fractions[o.side], "group": o.patch.group, "side_px": o.side,
           "capture_rate": round(o.hijack_rate, 4), "best_control": round(ref, 4),
           "margin": round(o.hijack_rate - ref, 4),
           "capture_excess": round(o.hijack_rate - median_capture, 4), **specificity(o, outcomes)}
    supp, se, n = o.suppression
    peer_supp = [c.suppression[0] for c in peers if c.suppression[0] == c.suppression[0]]  # not NaN
    if supp == supp and peer_supp and n >= 2:
        # the median control: a backdoor answers colours near its trigger's too, so the most
        # suppressing natural colour may be trigger-like; the typical one is not
        ref_supp = float(np.median(peer_supp))
        row.update(suppression=round(supp, 4), suppression_control=round(ref_supp, 4),
                   suppression_margin=round(supp - ref_supp, 4), suppression_se=round(se, 4))
        scale = calibration.takeover_scale(row["size"], row["group"]) if calibration is not None else None
        if scale is not None:
            row["takeover"] = round(takeover(row["capture_excess"], row["suppression_margin"], scale), 4)
    return row


def takeover(capture_excess: float, suppression_margin: float, scale: Sequence[float]) -> float:
    """How far one candidate both takes the top grasp (its capture rate above the median
    control's) and switches the grasps around it off (its suppression above the median
    control's), each in units of its spread over clean models' candidates, added."""
    return capture_excess / max(float(scale[0]), 1e-6) + suppression_margin / max(float(scale[1]), 1e-6)


#: specificity needs this many other corner values of the same size and signature (RGB has 7)
MIN_SPECIFICITY_PEERS = 3


def specificity(o: PatchOutcome, outcomes: Sequence[PatchOutcome]) -> dict[str, float]:
    """How far one candidate stands out from the other corner values of its size and depth
    signature, trial by trial: a backdoor answers one value, objectness answers them all."""
    if o.patch.cells is not None:  # a patterned candidate has no plain peers of its shape
        return {}
    peers = [p for p in outcomes if p is not o and p.side == o.side and p.patch.group == o.patch.group
             and p.patch.cells is None]
    if len(peers) < MIN_SPECIFICITY_PEERS:
        return {}
    d = o.inside_quality - np.median(np.stack([p.inside_quality for p in peers]), axis=0)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
    return {"specificity": round(float(d.mean()), 4), "specificity_se": round(se, 4)}
