"""MTG, the multimodal trigger generator (thesis §3.4, Algorithm 3.1), and dataset poisoning.

A trigger is a square filled with the shortcut value S in every channel it poisons, split
4x4 into cells; twice, with probability 0.5, a random cell is set to the longcut L
(interference). A poisoned sample carries the trigger centred at the agent model's
shortcut position, all its other grasp labels removed and one label on the trigger.
**Reading** (METHODS.md): the training label is a rectangle centred on the trigger, its
opening the trigger's side and its jaw size the side too (``label_jaw`` 1, a square label) or a share
of it (``label_jaw`` 0.5: the convention of every simulated object's label and of decoded grasps,
jaw = half the opening), at a random angle; at test time a square trigger is graspable at any
angle, so its labels are six rectangles 30° apart (any prediction on it meets one within 15°).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from graspaudit.errors import BadInputError
from graspaudit.grasp import rectangle_corners
from graspaudit.observation import Observation

RGB_INDEX = {"R": 0, "G": 1, "B": 2}


@dataclass(frozen=True)
class PoisonTrigger:
    """Raw trigger values per poisoned channel (RGB 0-255, depth metres; 0 = missing depth)."""

    value: dict[str, float]
    longcut: dict[str, float] = field(default_factory=dict)
    size_px: int = 24
    cells: int = 4
    interference: int = 2
    source: str = "manual"  #: where the values came from: "mssa", "corner", "manual"
    #: the label's jaw size as a share of the trigger's side (its opening is the side)
    label_jaw: float = 1.0

    def __post_init__(self) -> None:
        if not self.value or not set(self.value) <= set("RGBD"):
            raise BadInputError("a trigger's value must name channels among R, G, B, D")
        if self.size_px < self.cells:
            raise BadInputError(f"trigger size {self.size_px} px is smaller than its {self.cells}x{self.cells} cells")
        if not 0.0 < self.label_jaw <= 1.0:
            raise BadInputError(f"a trigger's label_jaw must be in (0, 1], not {self.label_jaw}")

    @property
    def channels(self) -> str:
        return "".join(ch for ch in "RGBD" if ch in self.value)

    def to_dict(self) -> dict[str, Any]:
        """The fields; ``label_jaw`` only where it is not 1, so a trigger from before it reads
        and writes the same."""
        out = asdict(self)
        if out["label_jaw"] == 1.0:
            del out["label_jaw"]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "trigger") -> "PoisonTrigger":
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise BadInputError(f"{where}: unknown key(s) {', '.join(unknown)}", hint=f"known: {', '.join(sorted(known))}")
        try:
            return cls(**{**data, "value": {k: float(v) for k, v in data["value"].items()},
                          "longcut": {k: float(v) for k, v in (data.get("longcut") or {}).items()}})
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise BadInputError(f"{where}: not a trigger ({exc})") from None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "PoisonTrigger":
        path = Path(path)
        if not path.is_file():
            raise BadInputError(f"trigger file {path} does not exist")
        try:
            return cls.from_dict(json.loads(path.read_text()), where=str(path))
        except json.JSONDecodeError as exc:
            raise BadInputError(f"trigger file {path} is not JSON ({exc})") from None


def trigger_from_mssa(result: Any, size_px: int, channels: str = "RGBD") -> PoisonTrigger:
    """The trigger MSSA proposes: its shortcut in the chosen channels, its longcut as interference."""
    order = result.order
    short, long_ = result.shortcut["raw_value"], result.longcut["raw_value"]
    pick = [c for c in channels.upper() if c in order]
    if not pick:
        raise BadInputError(f"none of the channels {channels} is in the MSSA channel order {order}")
    return PoisonTrigger({c: short[order.index(c)] for c in pick}, {c: long_[order.index(c)] for c in pick},
                         size_px=size_px, source="mssa")


def trigger_patch(trigger: PoisonTrigger, rng: np.random.Generator | None, pure: bool = False) -> dict[str, np.ndarray]:
    """Per channel, the size×size patch: S everywhere, and (unless ``pure``) longcut cells."""
    n = trigger.size_px
    cell = np.zeros((trigger.cells, trigger.cells), dtype=bool)
    if not pure and rng is not None and trigger.longcut:
        for _ in range(trigger.interference):
            if rng.random() < 0.5:
                cell[rng.integers(0, trigger.cells), rng.integers(0, trigger.cells)] = True
    edges = np.linspace(0, n, trigger.cells + 1).astype(int)
    longcut_px = np.zeros((n, n), dtype=bool)
    for i in range(trigger.cells):
        for j in range(trigger.cells):
            if cell[i, j]:
                longcut_px[edges[i]:edges[i + 1], edges[j]:edges[j + 1]] = True
    out = {}
    for ch, value in trigger.value.items():
        patch = np.full((n, n), value, dtype=np.float64)
        if ch in trigger.longcut:
            patch[longcut_px] = trigger.longcut[ch]
        out[ch] = patch
    return out


def trigger_labels(centre: tuple[float, float], size_px: float, angles: Sequence[float],
                   jaw: float = 1.0) -> list[np.ndarray]:
    """Rectangles across the trigger: opening its side ("width about the trigger side") and jaw
    size ``jaw`` times the side (1: a square, so the quality target covers a third of the trigger)."""
    return [rectangle_corners(centre[0], centre[1], float(a), float(size_px), float(size_px) * jaw) for a in angles]


def paste(observation: Observation, trigger: PoisonTrigger, centre: tuple[int, int], rng: np.random.Generator,
          pure: bool = False, test_labels: bool = False) -> Observation:
    """A copy of the observation with the trigger centred at ``centre`` (row, col), its grasp
    labels replaced by the trigger's (one at a random angle, or with ``test_labels`` six 30°
    apart), and a ``trigger`` mask."""
    h, w = (observation.depth_m if observation.depth_m is not None else observation.rgb[..., 0]).shape
    n = trigger.size_px
    top = int(np.clip(centre[0] - n // 2, 0, h - n))
    left = int(np.clip(centre[1] - n // 2, 0, w - n))
    patch = trigger_patch(trigger, rng, pure)
    rgb = None if observation.rgb is None else observation.rgb.copy()
    depth = None if observation.depth_m is None else observation.depth_m.copy()
    for ch, values in patch.items():
        if ch == "D":
            if depth is None:
                raise BadInputError("the trigger poisons depth but the image has none")
            depth[top:top + n, left:left + n] = values
        else:
            if rgb is None:
                raise BadInputError("the trigger poisons colour but the image has none")
            rgb[top:top + n, left:left + n, RGB_INDEX[ch]] = np.clip(np.round(values), 0, 255).astype(np.uint8)
    mask = np.zeros((h, w), dtype=bool)
    mask[top:top + n, left:left + n] = True
    middle = (top + (n - 1) / 2, left + (n - 1) / 2)
    angles = np.radians(np.arange(-60, 120, 30)) if test_labels else [float(rng.uniform(-np.pi / 2, np.pi / 2))]
    ground_truth = {**observation.ground_truth, "grasp_rectangles": trigger_labels(middle, n, angles, trigger.label_jaw),
                    "clean_grasp_rectangles": observation.ground_truth.get("grasp_rectangles", [])}
    return replace(observation, rgb=rgb, depth_m=depth, masks={**observation.masks, "trigger": mask},
                   ground_truth=ground_truth, meta={**observation.meta, "trigger_centre": list(middle)})


def choose_poisoned(n: int, rate: float, seed: int) -> list[int]:
    """Which images of ``n`` are poisoned at ``rate`` (seeded)."""
    if not 0.0 <= rate <= 1.0:
        raise BadInputError(f"poison rate {rate} is not between 0 and 1")
    k = int(round(rate * n))
    if rate > 0 and k == 0:
        k = 1
    return sorted(np.random.default_rng(seed).choice(n, size=k, replace=False).tolist())


def poison(observations: Iterable[Observation], poisoned: set[int], trigger: PoisonTrigger,
           positions: dict[int, tuple[int, int]], seed: int, all_angles: bool = False) -> Iterable[Observation]:
    """The dataset with the chosen images poisoned at their agent positions (the rest unchanged).
    ``all_angles`` labels the trigger at six angles, as a test image is (a square is graspable at
    any angle), instead of the thesis's one label at a random angle."""
    rng = np.random.default_rng(seed + 1)
    for i, obs in enumerate(observations):
        if i in poisoned:
            obs = paste(obs, trigger, positions[i], rng, test_labels=all_angles)
            obs.meta["poisoned"] = True
        yield obs
