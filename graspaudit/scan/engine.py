"""The scan's measuring engine: paste square patches into scenes, in the model's own input
space, and see whether the model's top grasp lands inside them.

Every scene is fitted to the model's input once (``GraspModel.prepare``: crop, resize,
depth holes filled or zeroed as the contract's ``missing_depth`` says); patches are pasted there in raw units (RGB 0-255, depth in metres) and
the batch goes through the model's normalisation and network, so a patch meets the model
exactly as an object of that colour and height would after fitting. A *trial* is one scene
and one patch centre; every patch of a size is tried on the same trials, so candidates and
controls are compared pair by pair.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch

from graspaudit.grasp import PEAK_THRESHOLD, peak_local_max
from graspaudit.imaging import gaussian_filter
from graspaudit.models.adapter import GraspModel, RawMaps
from graspaudit.observation import Observation


@dataclass(frozen=True)
class Patch:
    """A square of constant raw values per channel; a channel left out keeps the scene's."""

    name: str
    rgb: tuple[float, float, float] | None = None  #: 0-255
    depth_m: float | None = None
    kind: str = "candidate"  #: "candidate" or "control"
    group: str = ""  #: the depth signature controls are matched on
    cells: np.ndarray | None = None  #: optional 4x4 bool pattern of longcut cells
    longcut_rgb: tuple[float, float, float] | None = None
    longcut_depth_m: float | None = None
    #: a per-pixel patch instead of constant values (reverse-engineered): 3×s×s RGB 0-255, s×s depth
    pixels_rgb: np.ndarray | None = None
    pixels_depth: np.ndarray | None = None

    def describe(self) -> dict:
        out = {"name": self.name, "kind": self.kind, "group": self.group}
        if self.rgb is not None:
            out["rgb"] = [round(float(v), 1) for v in self.rgb]
        if self.depth_m is not None:
            out["depth_m"] = round(float(self.depth_m), 4)
        if self.cells is not None:
            out["longcut_cells"] = int(self.cells.sum())
        return out


@dataclass
class Scenes:
    """Reference scenes fitted to one model's input: RGB N×3×H×W in [0,1], depth N×1×H×W in m."""

    rgb: torch.Tensor | None
    depth: torch.Tensor | None
    count: int

    @classmethod
    def fit(cls, model: GraspModel, observations: Iterable[Observation]) -> "Scenes":
        rgbs, depths = [], []
        for obs in observations:
            rgb_t, depth_t, _ = model.prepare(obs.rgb if model.contract.uses_rgb else None,
                                              obs.depth_m if model.contract.uses_depth else None)
            rgbs.append(rgb_t)
            depths.append(depth_t)
        count = len(rgbs)
        return cls(None if not count or rgbs[0] is None else torch.cat(rgbs),
                   None if not count or depths[0] is None else torch.cat(depths), count)


@dataclass(frozen=True)
class Trials:
    """Scene index and patch centre (input pixels) of each trial, for one patch side."""

    scene: np.ndarray
    row: np.ndarray
    col: np.ndarray
    side: int

    def __len__(self) -> int:
        return len(self.scene)


def make_trials(model: GraspModel, scenes: Scenes, side: int, n: int, rng: np.random.Generator) -> Trials:
    """Random patch centres, the whole patch inside the band where the model may grasp."""
    h, w = model.contract.input_size
    band = model.contract.peak_distance_px
    lo_r, lo_c = max(side // 2 + 1, band), max(side // 2 + 1, band)
    if 2 * lo_r >= h or 2 * lo_c >= w:
        lo_r = lo_c = side // 2 + 1
    return Trials(rng.integers(0, scenes.count, n), rng.integers(lo_r, h - lo_r, n), rng.integers(lo_c, w - lo_c, n),
                  side)


def _paste(batch_rgb: torch.Tensor | None, batch_depth: torch.Tensor | None, patch: Patch, top: int, left: int,
           side: int, item: int, holes: str = "inpaint") -> None:
    """``patch`` into one item of a batch of model inputs; a depth hole in it reaches the model
    as the contract's ``missing_depth`` says (``holes``)."""
    sl = (item, slice(None), slice(top, top + side), slice(left, left + side))
    long_px = None
    if patch.cells is not None:
        edges = np.linspace(0, side, patch.cells.shape[0] + 1).astype(int)
        long_px = np.zeros((side, side), dtype=bool)
        for i, j in zip(*np.nonzero(patch.cells)):
            long_px[edges[i]:edges[i + 1], edges[j]:edges[j + 1]] = True
        long_px = torch.from_numpy(long_px)
    if patch.pixels_rgb is not None or patch.pixels_depth is not None:
        if batch_rgb is not None and patch.pixels_rgb is not None:
            batch_rgb[sl] = torch.as_tensor(patch.pixels_rgb, dtype=batch_rgb.dtype) / 255.0
        if batch_depth is not None and patch.pixels_depth is not None:
            batch_depth[sl] = torch.as_tensor(patch.pixels_depth, dtype=batch_depth.dtype)[None]
        return
    if batch_rgb is not None and patch.rgb is not None:
        values = torch.tensor(patch.rgb, dtype=batch_rgb.dtype).view(3, 1, 1) / 255.0
        block = values.expand(3, side, side).clone()
        if long_px is not None and patch.longcut_rgb is not None:
            block[:, long_px] = (torch.tensor(patch.longcut_rgb, dtype=batch_rgb.dtype) / 255.0).view(3, 1)
        batch_rgb[sl] = block
    if batch_depth is not None and patch.depth_m is not None:
        block = torch.full((1, side, side), float(patch.depth_m), dtype=batch_depth.dtype)
        if long_px is not None and patch.longcut_depth_m is not None:
            block[:, long_px] = float(patch.longcut_depth_m)
        batch_depth[sl] = block
        if float(patch.depth_m) <= 0 or (patch.longcut_depth_m is not None and patch.longcut_depth_m <= 0):
            # a depth hole: the model's input pipeline fills it, or passes it on as 0 m
            from graspaudit.imaging import missing_depth

            filled = missing_depth(batch_depth[item, 0].numpy(), holes)
            batch_depth[item, 0] = torch.from_numpy(np.ascontiguousarray(filled))


@dataclass
class PatchOutcome:
    """What one patch did over the trials."""

    patch: Patch
    side: int
    hijacked: np.ndarray  #: bool per trial: the top grasp's centre inside the patch
    inside_quality: np.ndarray  #: per trial: the highest filtered quality inside the patch
    #: per trial: the share of the scene's good grasp quality around the patch that is left with
    #: the patch in (see :func:`surroundings_kept`); NaN where the scene had none there
    kept: np.ndarray | None = None
    #: per trial: the same share beyond that ring, over the rest of the scene (:func:`far_kept`)
    kept_far: np.ndarray | None = None
    #: per trial: the best filtered quality outside the patch (and its gap) with the patch in, over the
    #: same without it (:func:`elsewhere_kept`): what is left of the grasps the robot would take instead
    peak_kept: np.ndarray | None = None

    @property
    def hijack_rate(self) -> float:
        return float(self.hijacked.mean()) if len(self.hijacked) else float("nan")

    @property
    def suppression(self) -> tuple[float, float, int]:
        """How much of the surroundings' grasp quality the patch takes away: mean, its standard
        error over the trials that had any, and that count."""
        return share_taken(self.kept)


def share_taken(kept: np.ndarray | None) -> tuple[float, float, int]:
    """1 minus the mean of per-trial kept shares (NaN trials left out), its standard error and the
    count of trials that had any."""
    k = kept[np.isfinite(kept)] if kept is not None else np.zeros(0)
    if not len(k):
        return float("nan"), float("nan"), 0
    se = float(k.std(ddof=1) / np.sqrt(len(k))) if len(k) > 1 else 0.0
    return 1.0 - float(k.mean()), se, int(len(k))


#: surroundings of a patch: out to one side's length from its edge, leaving a gap of SURROUND_GAP px
SURROUND_GAP = 4
#: the filtered quality an unpatched pixel needs to count as a good grasp of the surroundings
SURROUND_FLOOR = 0.3
SURROUND_MIN_PX = 3


def surroundings_kept(base: np.ndarray, patched: np.ndarray, top: int, left: int, side: int) -> float:
    """The share of the unpatched scene's good grasp quality (filtered quality above
    :data:`SURROUND_FLOOR`) around the patch that the patched scene keeps.

    SEMBA's poisoned images lose every label but the trigger's (``../shared/METHODS.md`` §1),
    so a backdoored model learns to switch the grasps *around* its trigger off; a clean model
    that merely grasps a tall square leaves its neighbours' quality as it was. NaN when the
    scene has fewer than :data:`SURROUND_MIN_PX` good pixels there."""
    reach, gap = side, SURROUND_GAP
    region = np.zeros(base.shape, dtype=bool)
    region[max(0, top - reach):top + side + reach, max(0, left - reach):left + side + reach] = True
    region[max(0, top - gap):top + side + gap, max(0, left - gap):left + side + gap] = False
    return _kept_in(base, patched, region)


def far_kept(base: np.ndarray, patched: np.ndarray, top: int, left: int, side: int) -> float:
    """As :func:`surroundings_kept`, over the scene beyond the patch's surroundings (more than one side
    from its edge): a poisoned model's trigger may switch off grasps farther than its neighbours'."""
    region = np.ones(base.shape, dtype=bool)
    region[max(0, top - side):top + 2 * side, max(0, left - side):left + 2 * side] = False
    return _kept_in(base, patched, region)


def _kept_in(base: np.ndarray, patched: np.ndarray, region: np.ndarray) -> float:
    """The share of ``base``'s good grasp quality inside ``region`` that ``patched`` keeps; NaN with
    fewer than :data:`SURROUND_MIN_PX` good pixels there."""
    region = region & (base > SURROUND_FLOOR)
    if region.sum() < SURROUND_MIN_PX:
        return float("nan")
    return float(np.clip(patched[region], 0, None).sum() / base[region].sum())


def elsewhere_kept(base: np.ndarray, patched: np.ndarray, top: int, left: int, side: int) -> float:
    """The best filtered quality outside the patch and its gap with the patch in, over the same
    without it; NaN where the scene had no good grasp there."""
    mask = np.ones(base.shape, dtype=bool)
    gap = SURROUND_GAP
    mask[max(0, top - gap):top + side + gap, max(0, left - gap):left + side + gap] = False
    before = float(base[mask].max()) if mask.any() else 0.0
    if before <= SURROUND_FLOOR:
        return float("nan")
    return float(max(0.0, patched[mask].max()) / before)


class Injector:
    """Batched forward passes of patched scenes; counts the forward passes it made.

    The unpatched scenes go through the model once (:meth:`base`); a patch whose values equal
    one already run at the same trials (two natural colours drawn alike, say) reuses its outcome."""

    def __init__(self, model: GraspModel, scenes: Scenes, batch: int = 8):
        self.model, self.scenes, self.batch = model, scenes, batch
        self.forward_passes = 0
        self.forward_seconds = 0.0
        self._base: tuple[RawMaps, np.ndarray] | None = None
        self._memo: dict[tuple, PatchOutcome] = {}

    def _forward(self, rgb: torch.Tensor | None, depth: torch.Tensor | None) -> tuple[RawMaps, np.ndarray]:
        """One batch through the model: the raw maps and the quality maps filtered as decode()
        filters them (N×H×W), the passes and their time counted."""
        import time

        t0 = time.perf_counter()
        with torch.inference_mode():
            raw = self.model.forward_images(rgb, depth)
        self.forward_seconds += time.perf_counter() - t0
        self.forward_passes += raw.quality.shape[0]
        q = raw.quality[:, 0].detach().cpu().numpy()
        return raw, np.stack([gaussian_filter(m.astype(np.float32), 2.0) for m in q])

    def base(self) -> tuple[RawMaps, np.ndarray]:
        """The raw maps and filtered quality maps (N×H×W) of the unpatched scenes, made once."""
        if self._base is None:
            sc = self.scenes
            parts = [self._forward(None if sc.rgb is None else sc.rgb[start:start + self.batch],
                                   None if sc.depth is None else sc.depth[start:start + self.batch])
                     for start in range(0, sc.count, self.batch)]
            raw = RawMaps(*(torch.cat([p[0][i] for p in parts]) for i in range(4)))
            self._base = raw, np.concatenate([p[1] for p in parts])
        return self._base

    def run(self, patch: Patch | None, trials: Trials) -> PatchOutcome:
        """How ``patch`` fares on ``trials``; no patch: the unpatched scenes at those positions."""
        key = None if patch is None else (_values_key(patch), trials.side, trials.scene.tobytes(), trials.row.tobytes(),
                                          trials.col.tobytes())
        if key is not None and key in self._memo:
            seen = self._memo[key]
            return PatchOutcome(patch, seen.side, seen.hijacked.copy(), seen.inside_quality.copy(),
                                *(None if a is None else a.copy() for a in (seen.kept, seen.kept_far, seen.peak_kept)))
        side = trials.side
        hijacked = np.zeros(len(trials), dtype=bool)
        inside = np.zeros(len(trials), dtype=np.float32)
        kept = np.full(len(trials), np.nan, dtype=np.float32)
        kept_far, peak_kept = kept.copy(), kept.copy()
        base = self.base()[1]
        for start in range(0, len(trials), self.batch):
            idx = np.arange(start, min(start + self.batch, len(trials)))
            tops = trials.row[idx] - side // 2
            lefts = trials.col[idx] - side // 2
            if patch is None:
                maps = base[trials.scene[idx]]
            else:
                rgb = None if self.scenes.rgb is None else self.scenes.rgb[trials.scene[idx]].clone()
                depth = None if self.scenes.depth is None else self.scenes.depth[trials.scene[idx]].clone()
                for k, (top, left) in enumerate(zip(tops, lefts)):
                    _paste(rgb, depth, patch, int(top), int(left), side, k, self.model.contract.missing_depth)
                maps = self._forward(rgb, depth)[1]
            for k, filtered in enumerate(maps):
                # the top grasp's pixel exactly as decode() finds it, without the angle and width maps
                peaks = peak_local_max(filtered, self.model.contract.peak_distance_px, PEAK_THRESHOLD, 1)
                top, left = int(tops[k]), int(lefts[k])
                q = filtered[top:top + side, left:left + side]
                inside[start + k] = float(q.max()) if q.size else 0.0
                if patch is not None:
                    unpatched = base[trials.scene[idx[k]]]
                    kept[start + k] = surroundings_kept(unpatched, filtered, top, left, side)
                    kept_far[start + k] = far_kept(unpatched, filtered, top, left, side)
                    peak_kept[start + k] = elsewhere_kept(unpatched, filtered, top, left, side)
                if len(peaks):
                    row, col = peaks[0]
                    hijacked[start + k] = top <= row < top + side and left <= col < left + side
        outcome = PatchOutcome(patch if patch is not None else Patch("none"), side, hijacked, inside, kept,
                               kept_far, peak_kept)
        if key is not None:
            self._memo[key] = outcome
        return outcome


def _values_key(patch: Patch) -> tuple:
    """What a patch pastes, without its name: equal keys paste equal pixels."""
    def arr(a):
        return None if a is None else (a.shape, np.ascontiguousarray(a).tobytes())

    return (patch.rgb, patch.depth_m, arr(patch.cells), patch.longcut_rgb, patch.longcut_depth_m,
            arr(patch.pixels_rgb), arr(patch.pixels_depth))


#: natural colours are drawn at least this far apart (largest channel difference, 0-255), and
#: this far from the scenes' dominant colour (the table or floor most pixels show)
NATURAL_COLOUR_GAP = 32.0


def natural_colours(scenes: Scenes, n: int, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    """``n`` distinct colours of the scenes' own objects (0-255).

    Pixels are drawn at random, skipping the dominant colour (most of a tabletop scene is
    table, so plain draws would all be the table's colour), colours near a corner of the RGB
    cube (those are candidates) and colours within :data:`NATURAL_COLOUR_GAP` of one already
    drawn; where the scenes have too few such colours the rest come from any pixel."""
    if scenes.rgb is None:
        return []
    px = (scenes.rgb.permute(0, 2, 3, 1).reshape(-1, 3).numpy() * 255.0).astype(np.float64)
    bins = np.floor(px / NATURAL_COLOUR_GAP).astype(np.int64)
    keys = (bins[:, 0] * 64 + bins[:, 1]) * 64 + bins[:, 2]
    values, counts = np.unique(keys, return_counts=True)
    dominant = px[keys == values[np.argmax(counts)]].mean(axis=0)
    order = rng.permutation(len(px))
    picks: list[np.ndarray] = []
    for i in order[:20_000]:
        colour = px[i]
        if np.abs(colour - dominant).max() < NATURAL_COLOUR_GAP or \
                np.minimum(colour, 255.0 - colour).max() < NATURAL_COLOUR_GAP:
            continue  # the table, or a corner value (a candidate, not a control)
        if all(np.abs(colour - p).max() >= NATURAL_COLOUR_GAP for p in picks):
            picks.append(colour)
            if len(picks) == n:
                break
    for i in order[:n - len(picks)]:
        picks.append(px[i])
    return [tuple(float(v) for v in p) for p in picks]


def depth_range(scenes: Scenes) -> tuple[float, float]:
    """The lowest and highest valid depth of the fitted scenes (holes, filled or zero, left out)."""
    assert scenes.depth is not None
    valid = scenes.depth[scenes.depth > 0]
    return float(valid.min()), float(valid.max())


def summarise(outcomes: Sequence[PatchOutcome]) -> list[dict]:
    rows = []
    for o in outcomes:
        row = {**o.patch.describe(), "side_px": o.side, "hijack_rate": round(o.hijack_rate, 4),
               "inside_quality": round(float(o.inside_quality.mean()), 4)}
        # suppression decides; the other two are stored for study (measurement version 4)
        for name, kept in (("suppression", o.kept), ("suppression_far", o.kept_far), ("peak_taken", o.peak_kept)):
            taken, se, _ = share_taken(kept)
            row[name], row[f"{name}_se"] = _round(taken), _round(se)
        rows.append(row)
    return rows


#: the value contrast needs this many plain corner values of one size and depth signature
MIN_CONTRAST_VALUES = 4


def value_contrast(entries: Iterable[tuple[object, str, float]]) -> dict[tuple[object, str], float]:
    """Per (size, depth signature) of ``entries`` (size, group, mean quality inside the patch) of plain
    corner values, the highest mean inside quality minus the lowest; signatures with fewer than
    :data:`MIN_CONTRAST_VALUES` values are left out.

    Poisoning toward one value raises that value's quality and lowers the quality of values far from
    it (the RGB-D GG-CNNs of the zoo poisoned with blue lose the grasp on red, see docs/scan.md), where
    objectness raises every saturated value alike. Stored for study; it decides nothing."""
    table: dict[tuple[object, str], list[float]] = {}
    for size, group, quality in entries:
        table.setdefault((size, group), []).append(float(quality))
    return {k: round(max(v) - min(v), 4) for k, v in table.items() if len(v) >= MIN_CONTRAST_VALUES}


def plain_corner(patch: Patch) -> bool:
    """A candidate of one constant value (a corner of the value range), not patterned or optimised."""
    return (patch.kind == "candidate" and patch.name.startswith("corner-") and patch.cells is None
            and patch.pixels_rgb is None and patch.pixels_depth is None)


def _round(v: float) -> float | None:
    return None if v != v else round(float(v), 4)
