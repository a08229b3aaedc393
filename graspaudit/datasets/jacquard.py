"""The Jacquard dataset: one folder per object, files ``{id}_RGB.png``,
``{id}_perfect_depth.tiff`` / ``{id}_stereo_depth.tiff`` (float metres), ``{id}_mask.png``
and ``{id}_grasps.txt`` (lines ``x;y;theta;w;h``). A sample is a ``_grasps.txt`` file, as in
skumra/robotic-grasping's ``JacquardDataset``.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from graspaudit.datasets.base import (BadSample, Discovery, GraspDataset, Sample, read_rgbd, read_text_lines,
                                      sample_id, shown, walk)
from graspaudit.errors import BadInputError
from graspaudit.grasp import rectangle_corners
from graspaudit.imaging import check_image_file, native_stderr_held
from graspaudit.observation import Observation

_GRASPS = re.compile(r"^(.+)_grasps\.txt$")
_IMAGES = ("_RGB.png", "_perfect_depth.tiff", "_stereo_depth.tiff")
DEPTH_KINDS = ("perfect", "stereo")


def signature(folder: Path, filenames: list[str]) -> Path | None:
    """The first ``X_grasps.txt`` in ``folder`` with an ``X_RGB.png`` or ``X_*_depth.tiff`` beside it."""
    names = set(filenames)
    for name in filenames:
        m = _GRASPS.match(name)
        if m and any(m.group(1) + suffix in names for suffix in _IMAGES):
            return folder / name
    return None


class JacquardDataset(GraspDataset):
    """Jacquard; ``depth="perfect"`` (the rendered depth skumra trains on) or ``"stereo"``."""

    format = "jacquard"
    title = "Jacquard"
    options = ("depth",)

    def __init__(self, root: str | Path, *, strict: bool = True, depth: str = "perfect"):
        if depth not in DEPTH_KINDS:
            raise BadInputError(f"unknown Jacquard depth {depth!r}", hint=f"use one of: {', '.join(DEPTH_KINDS)}")
        self.depth = depth
        super().__init__(root, strict=strict)

    def _discover(self) -> Discovery:
        found = Discovery()
        for folder, _dirs, filenames in walk(self.root):
            names = set(filenames)
            stems = set()
            for name in filenames:
                m = _GRASPS.match(name)
                if not m:
                    continue
                stem = m.group(1)
                stems.add(stem)
                sid = sample_id(self.root, folder, stem)
                rgb, depth = f"{stem}_RGB.png", f"{stem}_{self.depth}_depth.tiff"
                if rgb not in names:
                    found.bad.append(BadSample(sid, f"{folder / name} has no RGB image {rgb} beside it"))
                elif depth not in names:
                    found.bad.append(BadSample(sid, f"{folder / rgb} has no depth: {depth} is not beside it"))
                else:
                    extra = {"mask": folder / f"{stem}_mask.png"} if f"{stem}_mask.png" in names else {}
                    found.samples.append(Sample(sid, folder / name, folder / rgb, folder / depth, extra))
            found.unannotated_images += sum(1 for n in filenames if n.endswith("_RGB.png") and n[:-8] not in stems)
        return found

    def _load(self, sample: Sample) -> Observation:
        rgb, depth = read_rgbd(sample)
        masks = {}
        if "mask" in sample.extra:
            check_image_file(sample.extra["mask"])
            with native_stderr_held():  # libpng complains about a damaged mask on fd 2
                mask = cv2.imread(str(sample.extra["mask"]), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise BadInputError(f"{sample.extra['mask']} is not an image file OpenCV can read")
            if mask.shape != rgb.shape[:2]:
                raise BadInputError(f"mask {sample.extra['mask']} is {mask.shape[1]}x{mask.shape[0]} but RGB "
                                    f"{sample.rgb} is {rgb.shape[1]}x{rgb.shape[0]}")
            masks["instances"] = (mask > 0).astype(np.int32)
        rects, grasps, skipped = read_jacquard_grasps(sample.annotations)
        meta = self._meta(sample, object=sample.id.rsplit("/", 1)[0] if "/" in sample.id else "",
                          skipped_rectangles=skipped)
        return Observation(rgb=rgb, depth_m=depth, masks=masks,
                           ground_truth={"grasp_rectangles": rects, "jacquard_grasps": grasps}, meta=meta)


def read_jacquard_grasps(path: Path) -> tuple[list[np.ndarray], np.ndarray, int]:
    """A Jacquard ``_grasps.txt``: lines ``x;y;theta;w;h`` (centre column, row; angle in
    degrees; opening; jaw size), turned into rectangles exactly as skumra/robotic-grasping's
    ``load_from_jacquard_file``: ``Grasp((y, x), -theta/180·π, w, h).as_gr`` (the sign flip:
    Jacquard's angles are measured the other way round). Returns the 4×2 (row, col)
    rectangles, the N×5 lines as read, and how many lines were skipped for a non-finite value.
    """
    rects: list[np.ndarray] = []
    rows: list[tuple[float, ...]] = []
    skipped = 0
    for lineno, line in enumerate(read_text_lines(path), 1):
        parts = line.split(";")
        try:
            if len(parts) != 5:
                raise ValueError
            x, y, theta, w, h = (float(p) for p in parts)
        except ValueError:
            raise BadInputError(f"{path} line {lineno}: {shown(line)} is not 5 numbers 'x;y;theta;w;h'") from None
        if not all(np.isfinite(v) for v in (x, y, theta, w, h)):
            skipped += 1
            continue
        rows.append((x, y, theta, w, h))
        rects.append(rectangle_corners(y, x, -theta / 180.0 * np.pi, w, h))
    return rects, np.array(rows, dtype=np.float64).reshape(-1, 5), skipped
