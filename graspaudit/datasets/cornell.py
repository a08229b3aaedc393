"""The Cornell grasping dataset: reader, and a writer of the same layout.

Files ``pcdNNNNr.png`` (RGB), ``pcdNNNNd.tiff`` (float depth in metres, as dougsm/ggcnn's
``generate_cornell_depth.py`` makes it from the point cloud ``pcdNNNN.txt``),
``pcdNNNNcpos.txt`` (positive grasp rectangles: 4 lines of ``x y`` per rectangle) and
optionally ``pcdNNNNcneg.txt`` (negative ones), flat or in numbered folders ``01/ .. 10/``.
A sample is a ``cpos`` file, as in skumra/robotic-grasping's ``CornellDataset``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from graspaudit import imaging
from graspaudit.datasets.base import (BadSample, Discovery, GraspDataset, Sample, check_same_size,
                                      read_depth, read_point_rectangles, read_rgb, sample_id, shown, walk)
from graspaudit.errors import BadInputError
from graspaudit.observation import Observation

_NAME = re.compile(r"^pcd(\d+)(r\.png|d\.tiff|cpos\.txt|cneg\.txt|\.txt)$")
_KIND = {"r.png": "rgb", "d.tiff": "depth", "cpos.txt": "cpos", "cneg.txt": "cneg", ".txt": "pcd"}
ANNOTATION = re.compile(r"^pcd\d+cpos\.txt$")
#: the folder ``write_cornell`` writes into, like the original's ``01/ .. 10/``
WRITE_FOLDER = "01"


def signature(folder: Path, filenames: list[str]) -> Path | None:
    """The first file in ``folder`` that shows a Cornell layout, if any."""
    for name in filenames:
        if ANNOTATION.match(name):
            return folder / name
    return None


class CornellDataset(GraspDataset):
    """Cornell (original or ggcnn-processed); depth from ``pcdNNNNd.tiff``, else built from ``pcdNNNN.txt``."""

    format = "cornell"
    title = "Cornell"

    def _discover(self) -> Discovery:
        found = Discovery()
        for folder, _dirs, filenames in walk(self.root):
            groups: dict[str, dict[str, Path]] = {}
            for name in filenames:
                m = _NAME.match(name)
                if m:
                    groups.setdefault(m.group(1), {})[_KIND[m.group(2)]] = folder / name
            for number, files in sorted(groups.items()):
                sid = sample_id(self.root, folder, f"pcd{number}")
                if "cpos" not in files:
                    found.unannotated_images += "rgb" in files
                    continue
                if "rgb" not in files:
                    found.bad.append(BadSample(sid, f"{files['cpos']} has no RGB image pcd{number}r.png beside it"))
                    continue
                if "depth" not in files and "pcd" not in files:
                    found.bad.append(BadSample(sid, f"{files['rgb']} has no depth: neither pcd{number}d.tiff nor the "
                                                    f"point cloud pcd{number}.txt is beside it"))
                    continue
                extra = {k: files[k] for k in ("cneg", "pcd") if k in files}
                found.samples.append(Sample(sid, files["cpos"], files["rgb"], files.get("depth"), extra))
        return found

    def _load(self, sample: Sample) -> Observation:
        rgb = read_rgb(sample.rgb)
        if sample.depth is not None:
            depth, depth_path, depth_source = read_depth(sample.depth), sample.depth, "tiff"
        else:
            depth_path = sample.extra["pcd"]
            depth, depth_source = depth_from_pcd(depth_path, rgb.shape[:2]), "pcd"
        check_same_size(rgb, depth, sample.rgb, depth_path)
        rects, skipped = read_point_rectangles(sample.annotations)
        truth: dict = {"grasp_rectangles": rects}
        if "cneg" in sample.extra:
            negatives, neg_skipped = read_point_rectangles(sample.extra["cneg"])
            truth["negative_grasp_rectangles"] = negatives
        else:
            neg_skipped = 0
        meta = self._meta(sample, depth=str(depth_path), depth_source=depth_source, skipped_rectangles=skipped,
                          skipped_negative_rectangles=neg_skipped)
        return Observation(rgb=rgb, depth_m=depth, ground_truth=truth, meta=meta)


def depth_from_pcd(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A depth image (float32 metres) from a Cornell point cloud, as dougsm/ggcnn's and
    skumra/robotic-grasping's ``generate_cornell_depth.py`` make ``pcdNNNNd.tiff``: each
    point ``x y z rgb index`` (millimetres) gives pixel ``index`` (row-major) the distance
    ``sqrt(x²+y²+z²) / 1000``; pixels without a point are inpainted (OpenCV Navier-Stokes,
    as theirs; equal up to float rounding)."""
    h, w = int(shape[0]), int(shape[1])
    image = np.zeros((h, w), dtype=np.float64)
    points = 0
    try:
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                parts = line.split()
                if len(parts) != 5:
                    continue  # header lines (and others) are not points, as for them
                try:
                    float(parts[0])
                except ValueError:
                    continue
                try:
                    x, y, z = float(parts[0]), float(parts[1]), float(parts[2])
                    index = int(float(parts[4]))
                except (ValueError, OverflowError):
                    raise BadInputError(f"{path} line {lineno}: {shown(line.rstrip())} is not a point "
                                        "'x y z rgb index'") from None
                if not 0 <= index < h * w:
                    raise BadInputError(f"{path} line {lineno}: point index {index} is outside the {w}x{h} image")
                image[index // w, index % w] = np.sqrt(x * x + y * y + z * z)
                points += 1
    except UnicodeDecodeError:
        raise BadInputError(f"{path} is not a text point cloud (PCD ascii)") from None
    except OSError as exc:
        raise BadInputError(f"{path} cannot be read ({exc.strerror or exc})") from None
    if points == 0:
        raise BadInputError(f"{path} holds no points ('x y z rgb index' lines)")
    return imaging.fill_depth_holes((image / 1000.0).astype(np.float32))


# ---------------------------------------------------------------- writer


def write_cornell(observations: Iterable[Observation], out_dir: str | Path, start_index: int = 100, *,
                  overwrite: bool = False, allow_empty: bool = False) -> list[Path]:
    """Write observations as a Cornell dataset under ``out_dir/01/``, one at a time.

    Sample ``i`` (counting from ``start_index``) becomes ``pcdNNNNr.png`` (RGB, lossless),
    ``pcdNNNNd.tiff`` (depth, float32 metres, uncompressed, holes as given) and
    ``pcdNNNNcpos.txt`` (4 lines ``x y`` per rectangle, column first, 3 decimals), plus
    ``pcdNNNNcneg.txt`` when ``ground_truth`` has ``negative_grasp_rectangles``. graspaudit's
    reader reads it back (RGB and depth bit-identical), and skumra/robotic-grasping's
    ``CornellDataset(out_dir)`` finds it (its glob is ``out_dir/*/pcd*cpos.txt``).

    An observation without grasp rectangles is refused unless ``allow_empty`` (skumra's
    loader fails on such an image); existing files are refused unless ``overwrite``.
    Returns every path written, in order.
    """
    if int(start_index) < 0:
        raise BadInputError(f"start_index {start_index} is negative; Cornell files are numbered from 0")
    folder = Path(out_dir) / WRITE_FOLDER
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInputError(f"cannot create {folder} ({exc.strerror or exc})") from None
    written: list[Path] = []
    for n, obs in enumerate(observations):
        index = int(start_index) + n
        stem = folder / f"pcd{index:04d}"
        rgb, depth, rects, negatives = _checked(obs, n, allow_empty)
        targets = {"rgb": Path(f"{stem}r.png"), "depth": Path(f"{stem}d.tiff"), "cpos": Path(f"{stem}cpos.txt")}
        if negatives is not None:
            targets["cneg"] = Path(f"{stem}cneg.txt")
        if not overwrite:
            for path in targets.values():
                if path.exists():
                    raise BadInputError(f"{path} already exists", hint="write to an empty folder, or pass overwrite")
        _imwrite(targets["rgb"], cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [])
        _imwrite(targets["depth"], depth, [cv2.IMWRITE_TIFF_COMPRESSION, cv2.IMWRITE_TIFF_COMPRESSION_NONE])
        _write_points(targets["cpos"], rects)
        if negatives is not None:
            _write_points(targets["cneg"], negatives)
        written.extend(targets.values())
    return written


def _checked(obs: Observation, n: int,
             allow_empty: bool) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray] | None]:
    what = f"observation {n}"
    rgb, depth = obs.rgb, obs.depth_m
    if rgb is None or depth is None:
        raise BadInputError(f"{what} has no {'RGB' if rgb is None else 'depth'} image; a Cornell sample needs both")
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise BadInputError(f"{what}: RGB must be uint8 HxWx3, not {rgb.dtype} {rgb.shape}")
    depth = np.asarray(depth)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise BadInputError(f"{what}: depth must be float HxW metres, not {depth.dtype} {depth.shape}")
    if depth.shape != rgb.shape[:2]:
        raise BadInputError(f"{what}: depth is {depth.shape[1]}x{depth.shape[0]} but RGB is "
                            f"{rgb.shape[1]}x{rgb.shape[0]}")
    rects = _rects(obs.ground_truth.get("grasp_rectangles") or [], what)
    if not rects and not allow_empty:
        raise BadInputError(f"{what} has no grasp rectangles; skumra/robotic-grasping's Cornell loader fails on "
                            "an image without any", hint="pass allow_empty to write it anyway")
    negatives = obs.ground_truth.get("negative_grasp_rectangles")
    return (np.ascontiguousarray(rgb), np.ascontiguousarray(depth, dtype=np.float32), rects,
            None if negatives is None else _rects(negatives, what))


def _rects(items, what: str) -> list[np.ndarray]:
    out = []
    for i, rect in enumerate(items):
        rect = np.asarray(rect, dtype=np.float64)
        if rect.shape != (4, 2):
            raise BadInputError(f"{what}: grasp rectangle {i} has shape {rect.shape}; "
                                "rectangles are 4x2 (row, col) corners")
        if not np.isfinite(rect).all():
            raise BadInputError(f"{what}: grasp rectangle {i} has a non-finite corner")
        out.append(rect)
    return out


def _imwrite(path: Path, image: np.ndarray, params: list[int]) -> None:
    try:
        ok = cv2.imwrite(str(path), image, params)
    except cv2.error as exc:
        raise BadInputError(f"cannot write {path} ({str(exc).strip().splitlines()[-1]})") from None
    if not ok:
        raise BadInputError(f"cannot write {path}")


def _write_points(path: Path, rects: list[np.ndarray]) -> None:
    lines = [f"{col:.3f} {row:.3f}\n" for rect in rects for row, col in rect]
    try:
        path.write_text("".join(lines), encoding="utf-8")
    except OSError as exc:
        raise BadInputError(f"cannot write {path} ({exc.strerror or exc})") from None
