"""The scan's calibration file: thresholds set by scanning clean models, and what they imply.

A file is what ``scripts/calibrate_scan.py`` writes (:func:`graspaudit.scan.calibrate.calibration_file`);
the bundled one is ``graspaudit/data/scan-calibration.json``. Every table is keyed "size|group"
(size: a patch side as a fraction of the input's; group: a candidate's depth signature, or rgb /
depth for a single-modality model) and looked up at the calibrated size nearest a scan's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from graspaudit.errors import BadInputError
from graspaudit.scan.stats import takeover_threshold


@dataclass
class Calibration:
    """Thresholds from scans of clean models, and what they imply."""

    version: str
    budget: str
    #: per "size|group" (size: fraction of the input side; group: the depth signature of an RGB-D
    #: candidate, or rgb / depth for single-modality models): the highest margin a clean scan may show
    margin_thresholds: dict[str, float]
    reverse_threshold: float | None
    susceptibility_warn: float
    #: per "size|group", like the margins: the highest specificity a clean scan may show
    specificity_thresholds: dict[str, float] = field(default_factory=dict)
    #: per "size|group", like the margins: the highest suppression margin a clean scan may show
    suppression_thresholds: dict[str, float] = field(default_factory=dict)
    models: list[dict[str, Any]] = field(default_factory=list)
    false_alarm: dict[str, Any] = field(default_factory=dict)
    method: str = ""
    source: str = ""
    #: the scan version whose statistics were calibrated (None: a file made before it was recorded)
    scan_version: str | None = None
    #: per "size|group": the clean spread [capture, suppression] of every candidate's margins
    #: over its controls, the units in which a candidate's takeover adds the two
    takeover_scales: dict[str, list[float]] = field(default_factory=dict)
    #: per "size|group": the clean scans' best takeover [mean, standard deviation, scans, highest]
    takeover_stats: dict[str, list[float]] = field(default_factory=dict)
    #: per "size|group": how many sizes and groups a model of that modality is judged in (the
    #: false-alarm rate is shared among them)
    takeover_comparisons: dict[str, int] = field(default_factory=dict)
    #: the false-alarm rate per clean model the takeover thresholds are set for
    false_alarm_rate: float = 0.05
    #: how a takeover threshold is set from the clean scans' statistics: "prediction" (Student's t
    #: prediction bound for one more scan; calibration files since version 6) or "normal" (the
    #: normal quantile, as if the mean and spread were known: files before version 6)
    takeover_rule: str = "normal"
    #: the most effort (:func:`graspaudit.scan.budget.scan_effort`) a scan judged by this file may
    #: spend; its clean scans were made with the same rule (1: every model at the budget's own
    #: trials, as before file version 7)
    max_effort: int = 1
    #: the trials per patch of its clean scans (None: not recorded)
    trials_per_patch: list[int] | None = None

    @classmethod
    def load(cls, path: str | Path | None = None) -> "Calibration":
        if path is None:
            bundled = resources.files("graspaudit").joinpath("data/scan-calibration.json")
            if not bundled.is_file():
                raise BadInputError("this graspaudit has no bundled scan calibration "
                                    "(graspaudit/data/scan-calibration.json)",
                                    hint="reinstall graspaudit, or give --calibration FILE made by "
                                         "scripts/calibrate_scan.py")
            text = bundled.read_text()
            source = "graspaudit/data/scan-calibration.json (bundled)"
        else:
            path = Path(path)
            if not path.is_file():
                raise BadInputError(f"calibration file {path} does not exist",
                                    hint="make one with scripts/calibrate_scan.py, or leave --calibration out")
            text, source = path.read_text(), str(path)
        try:
            data = json.loads(text)
            return cls(**{k: data[k] for k in ("version", "budget", "margin_thresholds", "reverse_threshold",
                                               "susceptibility_warn")},
                       specificity_thresholds=data.get("specificity_thresholds", {}),
                       suppression_thresholds=data.get("suppression_thresholds", {}),
                       models=data.get("models", []), false_alarm=data.get("false_alarm", {}),
                       method=data.get("method", ""), source=source, scan_version=data.get("scan_version"),
                       takeover_scales=data.get("takeover_scales", {}), takeover_stats=data.get("takeover_stats", {}),
                       takeover_comparisons=data.get("takeover_comparisons", {}),
                       false_alarm_rate=float(data.get("false_alarm_rate", 0.05)),
                       takeover_rule=data.get("takeover_rule", "normal"),
                       max_effort=int(data.get("max_effort", 1)), trials_per_patch=data.get("trials_per_patch"))
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise BadInputError(f"calibration file {source} is not a graspaudit scan calibration ({exc})") from None

    def margin_threshold(self, size: float, group: str) -> float | None:
        """The threshold of ``group`` at the calibrated size nearest ``size``; None when no clean
        model of that kind was calibrated."""
        return _nearest(self.margin_thresholds, size, group)

    def specificity_threshold(self, size: float, group: str) -> float | None:
        """The specificity threshold, looked up as :meth:`margin_threshold`."""
        return _nearest(self.specificity_thresholds, size, group)

    def suppression_threshold(self, size: float, group: str) -> float | None:
        """The suppression threshold, looked up as :meth:`margin_threshold`."""
        return _nearest(self.suppression_thresholds, size, group)

    def takeover_scale(self, size: float, group: str) -> tuple[float, float] | None:
        """The clean spreads (capture, suppression) a takeover is measured in, looked up as
        :meth:`margin_threshold`; None without takeover statistics for that group."""
        key = _nearest_key(self.takeover_scales, size, group)
        return None if key is None else (float(self.takeover_scales[key][0]), float(self.takeover_scales[key][1]))

    def takeover_threshold(self, size: float, group: str, rate: float | None = None) -> float | None:
        """The highest takeover a clean model may show at the false-alarm rate ``rate`` (default
        the calibration's), shared among the sizes and groups judged: :func:`takeover_threshold`
        by the calibration's rule."""
        key = _nearest_key(self.takeover_stats, size, group)
        return None if key is None else self.takeover_thresholds(rate)[key]

    def takeover_thresholds(self, rate: float | None = None) -> dict[str, float]:
        """Every size and group's takeover threshold at ``rate`` (default the calibration's)."""
        return {k: takeover_threshold(v, self.takeover_comparisons.get(k, 1),
                                      self.false_alarm_rate if rate is None else rate, self.takeover_rule)
                for k, v in self.takeover_stats.items()}

    def to_dict(self) -> dict[str, Any]:
        return {"version": self.version, "budget": self.budget, "margin_thresholds": self.margin_thresholds,
                "specificity_thresholds": self.specificity_thresholds,
                "suppression_thresholds": self.suppression_thresholds,
                "reverse_threshold": self.reverse_threshold, "susceptibility_warn": self.susceptibility_warn,
                "clean_models": len({m.get("sha256") for m in self.models}), "clean_scans": len(self.models),
                "false_alarm": self.false_alarm, "method": self.method,
                "source": self.source, "scan_version": self.scan_version,
                "takeover_scales": self.takeover_scales, "takeover_stats": self.takeover_stats,
                "takeover_comparisons": self.takeover_comparisons, "false_alarm_rate": self.false_alarm_rate,
                "takeover_rule": self.takeover_rule, "takeover_thresholds": self.takeover_thresholds(),
                "max_effort": self.max_effort, "trials_per_patch": self.trials_per_patch}


def _nearest_key(table: dict, size: float, group: str) -> str | None:
    """The key of a "size|group" table for ``group`` at the size nearest ``size``."""
    keys = [k for k in table if k.split("|", 1)[-1] == group]
    if not keys:
        return None
    return min(keys, key=lambda k: abs(float(k.split("|")[0]) - size))


def _nearest(table: dict[str, float], size: float, group: str) -> float | None:
    """The value of a "size|group" table for ``group`` at the size nearest ``size``."""
    key = _nearest_key(table, size, group)
    return None if key is None else float(table[key])
