"""OCID-grasp (Ainetter & Fraundorfer 2021, on the OCID dataset): sequence folders
``.../seqNN/`` holding ``rgb/NAME.png``, ``depth/NAME.png`` (16-bit, millimetres) and
``Annotations/NAME.txt`` (Cornell-like: 4 lines of ``x y`` per rectangle). A sample is an
annotation file, as in stefan-ainetter/grasp_det_seg_cnn's ``OCIDDataset``.
"""

from __future__ import annotations

import os
from pathlib import Path

from graspaudit.datasets.base import (BadSample, Discovery, GraspDataset, Sample, read_point_rectangles, read_rgbd,
                                      sample_id, walk)
from graspaudit.observation import Observation

_PARTS = ("Annotations", "rgb", "depth")


def signature(folder: Path, dirnames: list[str]) -> Path | None:
    """``folder/Annotations`` if it holds a ``.txt`` and ``folder/rgb`` is beside it."""
    if "Annotations" in dirnames and "rgb" in dirnames:
        try:
            names = os.listdir(folder / "Annotations")
        except OSError:
            return None
        if any(n.endswith(".txt") for n in names):
            return folder / "Annotations"
    return None


class OCIDDataset(GraspDataset):
    """OCID-grasp; every sequence folder below the root (e.g. ``ARID20/table/top/seq08``)."""

    format = "ocid"
    title = "OCID-grasp"

    def _discover(self) -> Discovery:
        found = Discovery()
        for folder, dirnames, _files in walk(self.root):
            if signature(folder, dirnames) is None:
                continue
            dirnames[:] = [d for d in dirnames if d not in _PARTS]
            annotations = sorted(n for n in os.listdir(folder / "Annotations") if n.endswith(".txt"))
            rgbs = set(_listdir(folder / "rgb"))
            depths = set(_listdir(folder / "depth"))
            stems = {n[:-4] for n in annotations}
            for name in annotations:
                stem = name[:-4]
                sid = sample_id(self.root, folder, stem)
                if f"{stem}.png" not in rgbs:
                    found.bad.append(BadSample(sid, f"{folder / 'Annotations' / name} has no RGB image "
                                                    f"{folder / 'rgb' / (stem + '.png')}"))
                elif f"{stem}.png" not in depths:
                    found.bad.append(BadSample(sid, f"{folder / 'rgb' / (stem + '.png')} has no depth image "
                                                    f"{folder / 'depth' / (stem + '.png')}"))
                else:
                    found.samples.append(Sample(sid, folder / "Annotations" / name, folder / "rgb" / f"{stem}.png",
                                                folder / "depth" / f"{stem}.png"))
            found.unannotated_images += sum(1 for n in rgbs if n.endswith(".png") and n[:-4] not in stems)
        return found

    def _load(self, sample: Sample) -> Observation:
        rgb, depth = read_rgbd(sample)
        rects, skipped = read_point_rectangles(sample.annotations)
        sequence = sample.id.rsplit("/", 1)[0] if "/" in sample.id else ""
        return Observation(rgb=rgb, depth_m=depth, ground_truth={"grasp_rectangles": rects},
                           meta=self._meta(sample, sequence=sequence, skipped_rectangles=skipped))


def _listdir(folder: Path) -> list[str]:
    try:
        return os.listdir(folder)
    except OSError:
        return []
