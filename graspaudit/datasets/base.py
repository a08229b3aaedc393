"""A grasp dataset on disk: a lazy, indexable sequence of Observations, and what it holds.

A reader lists the dataset's files when it is opened (names only, nothing is read) and
reads one sample's images and annotations each time one is asked for: iterating a
dataset of any size keeps one sample in memory at a time.
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterator

import numpy as np

from graspaudit import imaging
from graspaudit.errors import BadInputError
from graspaudit.observation import Observation

#: the hint a bad sample's error carries; the CLI may name its own flag instead
SKIP_HINT = "fix or remove the file, or read the dataset non-strict (strict=False) to skip and count bad samples"
#: how many bad samples ``info()`` lists by name (all are counted)
MAX_LISTED_BAD = 50


@dataclass(frozen=True)
class Sample:
    """One sample's files, as found on disk; ``id`` is the sample stem's path below the root."""

    id: str
    annotations: Path
    rgb: Path
    depth: Path | None
    extra: dict[str, Path] = field(default_factory=dict)


@dataclass(frozen=True)
class BadSample:
    """A sample that could not be read, and why (one line naming the file)."""

    id: str
    error: str


@dataclass
class Discovery:
    """What a reader's file listing found: usable samples, broken ones, images without annotations."""

    samples: list[Sample] = field(default_factory=list)
    bad: list[BadSample] = field(default_factory=list)
    unannotated_images: int = 0


class GraspDataset(ABC):
    """A grasp dataset: ``len``, ``iter`` (lazy), ``ds[i]`` or ``ds["id"]``, ``ids`` and ``info()``.

    ``strict`` (the default): any bad sample (missing, unreadable or malformed file) raises
    :class:`BadInputError` naming the file (and line). ``strict=False``: samples whose files
    are missing are left out when the dataset is opened, samples that fail to read are
    skipped while iterating; both are counted in ``info()`` and listed in ``bad_samples``.
    Asking for one sample by index or id raises on a bad one either way.
    """

    format: ClassVar[str] = ""
    title: ClassVar[str] = ""
    #: keyword options the reader takes besides ``strict`` (``open_dataset`` passes them through)
    options: ClassVar[tuple[str, ...]] = ()

    def __init__(self, root: str | Path, *, strict: bool = True):
        self.root = Path(root)
        self.strict = bool(strict)
        if not self.root.is_dir():
            raise BadInputError(f"dataset folder {self.root} does not exist or is not a folder", hint="check the path")
        found = self._discover()
        if found.bad and self.strict:
            raise BadInputError(found.bad[0].error, hint=SKIP_HINT)
        self._samples = sorted(found.samples, key=lambda s: s.id)
        self._index = {s.id: i for i, s in enumerate(self._samples)}
        self._bad: dict[str, str] = {b.id: b.error for b in found.bad}
        self._unannotated = found.unannotated_images

    # ---------------------------------------------------------------- what a reader provides

    @abstractmethod
    def _discover(self) -> Discovery:
        """List the samples from file names alone (no file is opened)."""

    @abstractmethod
    def _load(self, sample: Sample) -> Observation:
        """Read one sample; raise BadInputError naming the file (and line) on any problem."""

    # ---------------------------------------------------------------- the sequence

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self._samples]

    @property
    def samples(self) -> list[Sample]:
        return list(self._samples)

    @property
    def bad_samples(self) -> list[BadSample]:
        """Samples found bad so far: when opened (missing files) and while reading (non-strict)."""
        return [BadSample(k, v) for k, v in self._bad.items()]

    def __len__(self) -> int:
        return len(self._samples)

    def __getitem__(self, key: int | str) -> Observation:
        if isinstance(key, str):
            if key not in self._index:
                raise BadInputError(f"{self.title} dataset {self.root} has no sample {key!r}",
                                    hint="see the dataset's ids (graspaudit dataset info)")
            return self._read(self._samples[self._index[key]])
        if isinstance(key, (int, np.integer)):
            return self._read(self._samples[int(key)])  # IndexError past the end, like a list
        raise TypeError(f"dataset indices are ints or sample ids, not {type(key).__name__}")

    def __iter__(self) -> Iterator[Observation]:
        for sample in self._samples:
            obs = self._read_or_skip(sample)
            if obs is not None:
                yield obs

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {str(self.root)!r}: {len(self)} samples>"

    def _read(self, sample: Sample) -> Observation:
        try:
            return self._load(sample)
        except BadInputError as exc:
            raise BadInputError(exc.message, hint=exc.hint or SKIP_HINT) from None

    def _read_or_skip(self, sample: Sample) -> Observation | None:
        try:
            obs = self._read(sample)
        except BadInputError as exc:
            if self.strict:
                raise
            self._bad[sample.id] = exc.message
            return None
        self._bad.pop(sample.id, None)
        return obs

    def _meta(self, sample: Sample, **more: Any) -> dict[str, Any]:
        meta = {"source": "dataset", "format": self.format, "dataset": str(self.root), "id": sample.id,
                "rgb": str(sample.rgb), "depth": str(sample.depth) if sample.depth else None,
                "annotations": str(sample.annotations)}
        meta.update(more)
        return meta

    # ---------------------------------------------------------------- summary

    def info(self, max_samples: int | None = None) -> dict[str, Any]:
        """Counts, image sizes, rectangles per image and depth range, from reading the samples
        one at a time (the first ``max_samples`` of them, or all). JSON-serialisable.

        Strict datasets raise on the first bad sample; non-strict ones count them.
        """
        todo = self._samples if max_samples is None else self._samples[:max(0, int(max_samples))]
        sizes: dict[str, int] = {}
        per_image: list[int] = []
        skipped = negatives = 0
        dmin, dmax = math.inf, -math.inf
        holes = pixels = 0
        for sample in todo:
            obs = self._read_or_skip(sample)
            if obs is None:
                continue
            h, w = obs.rgb.shape[:2]
            sizes[f"{w}x{h}"] = sizes.get(f"{w}x{h}", 0) + 1
            per_image.append(len(obs.ground_truth.get("grasp_rectangles", [])))
            negatives += len(obs.ground_truth.get("negative_grasp_rectangles", []))
            skipped += int(obs.meta.get("skipped_rectangles", 0))
            depth = obs.depth_m
            valid = np.isfinite(depth) & (depth > 0)
            pixels += depth.size
            holes += int(depth.size - np.count_nonzero(valid))
            if valid.any():
                dmin = min(dmin, float(depth[valid].min()))
                dmax = max(dmax, float(depth[valid].max()))
        bad = self.bad_samples
        uniform = None
        if len(sizes) == 1:
            w, h = (int(v) for v in next(iter(sizes)).split("x"))
            uniform = {"height": h, "width": w}
        return {
            "format": self.format,
            "title": self.title,
            "path": str(self.root),
            "options": self._options(),
            "samples": len(self),
            "scanned": len(todo),
            "readable": len(per_image),
            "bad_samples": len(bad),
            "bad": [{"id": b.id, "error": b.error} for b in bad[:MAX_LISTED_BAD]],
            "unannotated_images": self._unannotated,
            "image_size": uniform,
            "image_sizes": sizes,
            "rectangles": {
                "total": int(sum(per_image)),
                "min": int(min(per_image)) if per_image else None,
                "max": int(max(per_image)) if per_image else None,
                "mean": float(np.mean(per_image)) if per_image else None,
                "images_without": int(sum(1 for n in per_image if n == 0)),
            },
            "skipped_rectangles": skipped,
            "negative_rectangles": negatives,
            "depth_m": ({"min": dmin, "max": dmax, "hole_fraction": holes / pixels}
                        if dmax >= dmin else None),
        }

    def _options(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.options}


# ---------------------------------------------------------------- helpers the readers share


def walk(root: Path) -> Iterator[tuple[Path, list[str], list[str]]]:
    """``os.walk`` in sorted order, following links to folders but never round a loop;
    a reader may prune ``dirnames`` in place."""
    seen: set[str] = set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:
            dirnames[:] = []
            continue
        seen.add(real)
        dirnames.sort()
        filenames.sort()
        yield Path(dirpath), dirnames, filenames


def sample_id(root: Path, folder: Path, stem: str) -> str:
    """``folder/stem`` below ``root``, with forward slashes; ``stem`` alone at the root."""
    rel = folder.relative_to(root).as_posix()
    return stem if rel in ("", ".") else f"{rel}/{stem}"


def read_text_lines(path: Path) -> list[str]:
    """A text annotation file's lines, without trailing blank lines."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise BadInputError(f"{path} is not a text file") from None
    except OSError as exc:
        raise BadInputError(f"{path} cannot be read ({exc.strerror or exc})") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def shown(line: str, limit: int = 40) -> str:
    """A line of a file, quoted for a one-line message."""
    return repr(line if len(line) <= limit else line[:limit] + "...")


def read_point_rectangles(path: Path) -> tuple[list[np.ndarray], int]:
    """Rectangles written as corner points, 4 lines each, ``x y`` (column, row) per line,
    as Cornell's ``pcd*cpos.txt`` and OCID-grasp's ``Annotations/*.txt`` hold them.

    Returns the 4×2 (row, col) float64 rectangles in file order, corners in file order, and
    how many rectangles were skipped for a non-finite value (Cornell has ``NaN`` lines;
    skumra/robotic-grasping skips those rectangles too). A line that is not two numbers, or
    a last rectangle with fewer than 4 lines, raises :class:`BadInputError`.
    """
    lines = read_text_lines(path)
    rects: list[np.ndarray] = []
    skipped = 0
    for start in range(0, len(lines), 4):
        group = lines[start:start + 4]
        if len(group) < 4:
            raise BadInputError(f"{path} ends with an incomplete rectangle: lines {start + 1}-{len(lines)} "
                                f"are {len(group)} of the 4 corner lines a rectangle takes")
        points = []
        for offset, line in enumerate(group):
            parts = line.split()
            try:
                if len(parts) != 2:
                    raise ValueError
                x, y = float(parts[0]), float(parts[1])
            except ValueError:
                raise BadInputError(f"{path} line {start + offset + 1}: {shown(line)} is not two numbers "
                                    "'x y' (column, row)") from None
            points.append((y, x))
        rect = np.array(points, dtype=np.float64)
        if not np.isfinite(rect).all():
            skipped += 1
            continue
        rects.append(rect)
    return rects, skipped


def read_rgb(path: Path) -> np.ndarray:
    return imaging.read_rgb(path)


def read_depth(path: Path) -> np.ndarray:
    return imaging.read_depth(path)


def read_rgbd(sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    """A sample's RGB and depth, checked to be the same size."""
    rgb, depth = read_rgb(sample.rgb), read_depth(sample.depth)
    check_same_size(rgb, depth, sample.rgb, sample.depth)
    return rgb, depth


def check_same_size(rgb: np.ndarray, depth: np.ndarray, rgb_path: Path, depth_path: Path | str) -> None:
    if depth.shape != rgb.shape[:2]:
        raise BadInputError(f"depth {depth_path} is {depth.shape[1]}x{depth.shape[0]} but RGB {rgb_path} is "
                            f"{rgb.shape[1]}x{rgb.shape[0]}", hint="each sample's RGB and depth must be the same size")
