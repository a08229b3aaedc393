"""Dataset readers (Cornell, Jacquard, OCID-grasp) and the Cornell writer, on tiny datasets
built in tmp_path: layouts detected from their files, rectangles and images read as the
reference loaders (skumra/robotic-grasping, stefan-ainetter/grasp_det_seg_cnn) read them,
lazy iteration, bad samples (strict and not), ``info()``, and a write/read round trip.
"""

from __future__ import annotations

import glob
import json
import math
import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from graspaudit import imaging
from graspaudit.datasets import (CornellDataset, GraspDataset, JacquardDataset, OCIDDataset, detect_format,
                                 open_dataset, write_cornell)
from graspaudit.errors import BadInputError
from graspaudit.grasp import rectangle_corners
from graspaudit.observation import Observation, SceneSource

H, W = 48, 64


# ---------------------------------------------------------------- builders


def _rgb(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _depth(h: int, w: int, seed: int) -> np.ndarray:
    return (0.5 + 0.3 * np.random.default_rng(seed).random((h, w))).astype(np.float32)


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _points_text(rects_xy: list[list[tuple[str, str]]]) -> str:
    return "".join(f"{x} {y}\n" for rect in rects_xy for x, y in rect)


def _rect_xy(row: float, col: float, seed: int) -> list[tuple[str, str]]:
    corners = rectangle_corners(row, col, 0.3 * seed, 20.0, 10.0)
    return [(f"{c:.3f}", f"{r:.3f}") for r, c in corners]


def make_cornell(root: Path, n: int = 3, flat: bool = False) -> dict[str, dict]:
    """Cornell samples pcd0100.. in ``root/01`` (or flat): rgb, depth tiff, cpos (one NaN
    rectangle in the first), cneg in the first; returns what was written by id."""
    folder = root if flat else root / "01"
    folder.mkdir(parents=True, exist_ok=True)
    truth = {}
    for i in range(n):
        stem = folder / f"pcd{100 + i:04d}"
        rgb, depth = _rgb(H, W, i), _depth(H, W, 10 + i)
        _write_rgb(Path(f"{stem}r.png"), rgb)
        assert cv2.imwrite(f"{stem}d.tiff", depth)
        rects = [_rect_xy(20 + i, 30 + j * 5, j) for j in range(i + 1)]
        text = _points_text(rects)
        if i == 0:
            text += "NaN NaN\n" + _points_text([_rect_xy(10, 10, 0)[1:]])  # a rectangle with a NaN corner
        Path(f"{stem}cpos.txt").write_text(text)
        if i == 0:
            Path(f"{stem}cneg.txt").write_text(_points_text([_rect_xy(5, 5, 2)]))
        sid = f"pcd{100 + i:04d}" if flat else f"01/pcd{100 + i:04d}"
        truth[sid] = {"rgb": rgb, "depth": depth,
                      "rects": [np.array([[float(y), float(x)] for x, y in r]) for r in rects]}
    return truth


def make_jacquard(root: Path) -> dict[str, dict]:
    """Two objects, 96x96, grasps ``x;y;theta;w;h``; the second has a mask and stereo depth."""
    truth = {}
    for k, obj in enumerate(("1a2b3c", "4d5e6f")):
        folder = root / obj
        folder.mkdir(parents=True)
        stem = f"{k}_{obj}"
        rgb, depth = _rgb(96, 96, k), _depth(96, 96, 20 + k)
        _write_rgb(folder / f"{stem}_RGB.png", rgb)
        assert cv2.imwrite(str(folder / f"{stem}_perfect_depth.tiff"), depth)
        assert cv2.imwrite(str(folder / f"{stem}_stereo_depth.tiff"), depth + 0.01)
        lines = [(40.5 + k, 50.25, 30.0, 24.0, 12.0), (60.0, 41.0, -75.5, 30.5, 8.0), (48.0, 48.0, 0.0, 20.0, 10.0)]
        (folder / f"{stem}_grasps.txt").write_text("".join(";".join(f"{v:g}" for v in g) + "\n" for g in lines))
        if k == 1:
            mask = np.zeros((96, 96), np.uint8)
            mask[30:60, 20:70] = 255
            assert cv2.imwrite(str(folder / f"{stem}_mask.png"), mask)
        truth[f"{obj}/{stem}"] = {"rgb": rgb, "depth": depth, "lines": lines}
    return truth


def make_ocid(root: Path) -> dict[str, dict]:
    """One sequence ARID20/table/top/seq01 with two annotated frames (640x480 in the real
    data; 64x48 here) and one frame without annotations."""
    seq = root / "ARID20" / "table" / "top" / "seq01"
    for part in ("rgb", "depth", "Annotations", "label"):
        (seq / part).mkdir(parents=True)
    truth = {}
    for i, name in enumerate(("result_2018-08-20-11-21-20", "result_2018-08-20-11-22-00", "result_unlabelled")):
        rgb = _rgb(H, W, 30 + i)
        depth_mm = np.random.default_rng(40 + i).integers(400, 1200, (H, W)).astype(np.uint16)
        depth_mm[0, :5] = 0  # holes
        _write_rgb(seq / "rgb" / f"{name}.png", rgb)
        assert cv2.imwrite(str(seq / "depth" / f"{name}.png"), depth_mm)
        if i < 2:
            rects = [_rect_xy(24, 20 + 10 * j, j) for j in range(2 + i)]
            (seq / "Annotations" / f"{name}.txt").write_text(_points_text(rects))
            truth[f"ARID20/table/top/seq01/{name}"] = {
                "rgb": rgb, "depth_mm": depth_mm,
                "rects": [np.array([[float(y), float(x)] for x, y in r]) for r in rects]}
    return truth


@pytest.fixture
def cornell_dir(tmp_path):
    root = tmp_path / "cornell"
    return root, make_cornell(root)


# ---------------------------------------------------------------- Cornell


def test_cornell_reads_images_and_rectangles_as_column_row_lines(cornell_dir):
    root, truth = cornell_dir
    ds = open_dataset(root)
    assert isinstance(ds, CornellDataset) and isinstance(ds, GraspDataset)
    assert len(ds) == 3 and ds.ids == sorted(truth)
    for obs, (sid, want) in zip(ds, sorted(truth.items())):
        assert obs.meta["id"] == sid and obs.meta["format"] == "cornell"
        assert obs.rgb.dtype == np.uint8 and np.array_equal(obs.rgb, want["rgb"])
        assert obs.depth_m.dtype == np.float32 and np.array_equal(obs.depth_m, want["depth"])
        got = obs.ground_truth["grasp_rectangles"]
        assert len(got) == len(want["rects"])
        for g, w in zip(got, want["rects"]):
            assert g.shape == (4, 2) and g.dtype == np.float64
            np.testing.assert_array_equal(g, w)  # exact floats: graspaudit does not round as skumra does
    first = ds["01/pcd0100"]
    assert first.meta["skipped_rectangles"] == 1  # the NaN one, skipped as skumra skips it
    assert len(first.ground_truth["negative_grasp_rectangles"]) == 1
    assert "negative_grasp_rectangles" not in ds[1].ground_truth
    assert ds[-1].meta["id"] == "01/pcd0102"
    with pytest.raises(IndexError):
        ds[3]
    with pytest.raises(BadInputError, match="no sample 'nope'"):
        ds["nope"]


def test_cornell_flat_layout_and_explicit_format(tmp_path):
    truth = make_cornell(tmp_path, n=2, flat=True)
    assert detect_format(tmp_path) == "cornell"
    ds = open_dataset(tmp_path, format="Cornell")
    assert ds.ids == sorted(truth) == ["pcd0100", "pcd0101"]
    # a Cornell background image (pcdb0001r.png) is not a sample
    _write_rgb(tmp_path / "pcdb0001r.png", _rgb(H, W, 9))
    assert len(open_dataset(tmp_path)) == 2


def test_cornell_depth_from_point_cloud_when_no_tiff(tmp_path):
    folder = tmp_path / "02"
    folder.mkdir()
    _write_rgb(folder / "pcd0200r.png", _rgb(8, 10, 1))  # the smallest image graspaudit reads is 8x8
    (folder / "pcd0200cpos.txt").write_text(_points_text([_rect_xy(3, 4, 0)]))
    points = {0: (100.0, 200.0, 600.0), 9: (-50.0, 20.0, 700.5), 47: (0.0, 0.0, 650.0)}
    header = ("# .PCD v.7 - Point Cloud Data file format\nFIELDS x y z rgb index\nSIZE 4 4 4 4 4\n"
              "TYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n")
    body = "".join(f"{x} {y} {z} 4.2108e+06 {i}\n" for i, (x, y, z) in points.items())
    (folder / "pcd0200.txt").write_text(header + body)
    obs = open_dataset(tmp_path)[0]
    assert obs.meta["depth_source"] == "pcd" and obs.depth_m.shape == (8, 10) and obs.depth_m.dtype == np.float32
    for i, (x, y, z) in points.items():
        assert obs.depth_m[i // 10, i % 10] == pytest.approx(math.sqrt(x * x + y * y + z * z) / 1000, rel=1e-6)
    assert np.isfinite(obs.depth_m).all() and (obs.depth_m > 0).all()  # holes inpainted, as the tiffs are
    (folder / "pcd0200.txt").write_text(header + "1 2 3 4 99\n")
    with pytest.raises(BadInputError, match=r"pcd0200\.txt line 10: point index 99 is outside the 10x8 image"):
        open_dataset(tmp_path)[0]


# ---------------------------------------------------------------- Jacquard and OCID


def test_jacquard_rectangles_follow_skumra_sign_flip(tmp_path):
    truth = make_jacquard(tmp_path)
    assert detect_format(tmp_path) == "jacquard"
    ds = open_dataset(tmp_path)
    assert isinstance(ds, JacquardDataset) and ds.ids == sorted(truth)
    for obs in ds:
        want = truth[obs.meta["id"]]
        assert np.array_equal(obs.rgb, want["rgb"]) and np.array_equal(obs.depth_m, want["depth"])
        rects = obs.ground_truth["grasp_rectangles"]
        assert len(rects) == len(want["lines"])
        for rect, (x, y, theta, w, h) in zip(rects, want["lines"]):
            np.testing.assert_allclose(rect, rectangle_corners(y, x, -math.radians(theta), w, h), atol=1e-12)
        np.testing.assert_array_equal(obs.ground_truth["jacquard_grasps"], np.array(want["lines"]))
    with_mask = ds["4d5e6f/1_4d5e6f"]
    assert with_mask.masks["instances"].dtype == np.int32 and with_mask.masks["instances"].sum() == 30 * 50
    assert "instances" not in ds[0].masks
    stereo = open_dataset(tmp_path, depth="stereo")[0]
    assert stereo.meta["depth"].endswith("_stereo_depth.tiff")
    assert np.allclose(stereo.depth_m, truth["1a2b3c/0_1a2b3c"]["depth"] + 0.01)
    with pytest.raises(BadInputError, match="unknown Jacquard depth"):
        open_dataset(tmp_path, depth="bad")
    with pytest.raises(BadInputError, match="has no option 'depth'"):
        open_dataset(tmp_path, format="cornell", depth="stereo")


def test_ocid_reads_sequences_with_millimetre_depth(tmp_path):
    truth = make_ocid(tmp_path)
    assert detect_format(tmp_path) == "ocid"
    for alias in ("ocid", "OCID-grasp", "ocid_grasp"):
        assert isinstance(open_dataset(tmp_path, alias), OCIDDataset)
    ds = open_dataset(tmp_path)
    assert ds.ids == sorted(truth)
    for obs in ds:
        want = truth[obs.meta["id"]]
        assert obs.meta["sequence"] == "ARID20/table/top/seq01"
        assert np.array_equal(obs.rgb, want["rgb"])
        assert np.array_equal(obs.depth_m, want["depth_mm"].astype(np.float32) / 1000.0)
        for g, w in zip(obs.ground_truth["grasp_rectangles"], want["rects"], strict=True):
            np.testing.assert_array_equal(g, w)
    info = ds.info()
    assert info["unannotated_images"] == 1 and info["rectangles"]["total"] == 5


def test_detection_by_files_and_errors_naming_layouts(tmp_path):
    empty = tmp_path / "nothing"
    (empty / "sub").mkdir(parents=True)
    (empty / "a.png").write_bytes(b"x")
    (empty / "sub" / "notes.txt").write_text("hello")
    with pytest.raises(BadInputError) as err:
        open_dataset(empty)
    line = err.value.one_line()
    assert "\n" not in line
    for word in ("Cornell", "Jacquard", "OCID-grasp", "found 2 files in 2 folders", "1 .png", "1 .txt"):
        assert word in line
    with pytest.raises(BadInputError, match="does not exist"):
        open_dataset(tmp_path / "missing")
    with pytest.raises(BadInputError, match="is a file"):
        open_dataset(empty / "a.png")
    with pytest.raises(BadInputError, match="unknown dataset format 'coco'"):
        open_dataset(empty, "coco")
    # folder names do not matter: a Cornell dataset in a folder called "jacquard" is Cornell
    make_cornell(tmp_path / "jacquard", n=1)
    assert detect_format(tmp_path / "jacquard") == "cornell"
    # a grasps.txt without Jacquard images beside it is not Jacquard
    (empty / "x_grasps.txt").write_text("1;2;3;4;5\n")
    with pytest.raises(BadInputError, match="matches no grasp dataset layout"):
        detect_format(empty)
    mixed = tmp_path / "mixed"
    make_cornell(mixed / "c", n=1)
    make_ocid(mixed / "o")
    with pytest.raises(BadInputError, match="more than one dataset layout"):
        open_dataset(mixed)
    assert len(open_dataset(mixed, "ocid")) == 2


# ---------------------------------------------------------------- laziness


def test_iteration_is_lazy(cornell_dir, monkeypatch):
    root, _ = cornell_dir
    calls = {"rgb": 0, "depth": 0}
    real_rgb, real_depth = imaging.read_rgb, imaging.read_depth

    def counting(kind, real):
        def read(path):
            calls[kind] += 1
            return real(path)
        return read

    monkeypatch.setattr(imaging, "read_rgb", counting("rgb", real_rgb))
    monkeypatch.setattr(imaging, "read_depth", counting("depth", real_depth))
    ds = open_dataset(root)
    assert len(ds) == 3 and calls == {"rgb": 0, "depth": 0}  # opening lists files, reads none
    it = iter(ds)
    assert calls == {"rgb": 0, "depth": 0}
    next(it)
    assert calls == {"rgb": 1, "depth": 1}
    next(it)
    assert calls == {"rgb": 2, "depth": 2}
    ds["01/pcd0102"]
    assert calls == {"rgb": 3, "depth": 3}
    ds.info(max_samples=1)
    assert calls == {"rgb": 4, "depth": 4}


# ---------------------------------------------------------------- bad samples


def test_unreadable_image_strict_raises_and_lenient_skips(cornell_dir):
    root, _ = cornell_dir
    bad = root / "01" / "pcd0101r.png"
    bad.write_bytes(b"not a png at all")
    ds = open_dataset(root)
    with pytest.raises(BadInputError) as err:
        list(ds)
    assert str(bad) in err.value.message and "\n" not in err.value.one_line()
    lenient = open_dataset(root, strict=False)
    got = [o.meta["id"] for o in lenient]
    assert got == ["01/pcd0100", "01/pcd0102"]
    info = lenient.info()
    assert info["bad_samples"] == 1 and info["readable"] == 2 and info["bad"][0]["id"] == "01/pcd0101"
    with pytest.raises(BadInputError):
        lenient["01/pcd0101"]  # one sample asked for by name raises either way


@pytest.mark.parametrize("text, where", [
    ("10 20\n11 21\nabc 22\n13 23\n", "line 3: 'abc 22' is not two numbers"),
    ("10 20\n11 21 5\n12 22\n13 23\n", "line 2: '11 21 5' is not two numbers"),
    ("10 20\n11 21\n12 22\n13 23\n14 24\n", "ends with an incomplete rectangle: lines 5-5"),
    ("10 20\n\n12 22\n13 23\n", "line 2: '' is not two numbers"),
])
def test_bad_annotation_lines_name_file_and_line(cornell_dir, text, where):
    root, _ = cornell_dir
    cpos = root / "01" / "pcd0102cpos.txt"
    cpos.write_text(text)
    with pytest.raises(BadInputError) as err:
        open_dataset(root)["01/pcd0102"]
    assert str(cpos) in err.value.message and where in err.value.message
    assert "\n" not in err.value.one_line()
    assert len(list(open_dataset(root, strict=False))) == 2


def test_rgb_without_depth_and_size_mismatch(cornell_dir):
    root, _ = cornell_dir
    (root / "01" / "pcd0101d.tiff").unlink()
    with pytest.raises(BadInputError, match=r"pcd0101r\.png has no depth: neither pcd0101d\.tiff nor"):
        open_dataset(root)
    lenient = open_dataset(root, strict=False)
    assert lenient.ids == ["01/pcd0100", "01/pcd0102"] and lenient.info()["bad_samples"] == 1
    assert cv2.imwrite(str(root / "01" / "pcd0102d.tiff"), _depth(H + 1, W, 0))
    with pytest.raises(BadInputError, match=r"pcd0102d\.tiff is 64x49 but RGB .*pcd0102r\.png is 64x48"):
        lenient["01/pcd0102"]
    (root / "01" / "pcd0100r.png").unlink()
    with pytest.raises(BadInputError, match=r"pcd0100cpos\.txt has no RGB image pcd0100r\.png"):
        open_dataset(root)


def test_bad_jacquard_and_ocid_files(tmp_path):
    make_jacquard(tmp_path / "j")
    grasps = tmp_path / "j" / "4d5e6f" / "1_4d5e6f_grasps.txt"
    grasps.write_text("1;2;3;4;5\n1;2;x;4;5\n")
    with pytest.raises(BadInputError, match=r"1_4d5e6f_grasps\.txt line 2: '1;2;x;4;5' is not 5 numbers"):
        list(open_dataset(tmp_path / "j"))
    grasps.write_text("1;2;3;4;5\nnan;2;3;4;5\n")
    assert open_dataset(tmp_path / "j")[1].meta["skipped_rectangles"] == 1
    (tmp_path / "j" / "1a2b3c" / "0_1a2b3c_perfect_depth.tiff").unlink()
    with pytest.raises(BadInputError, match=r"0_1a2b3c_RGB\.png has no depth"):
        open_dataset(tmp_path / "j")
    assert len(open_dataset(tmp_path / "j", depth="stereo")) == 2  # the stereo depth is still there
    make_ocid(tmp_path / "o")
    seq = tmp_path / "o" / "ARID20" / "table" / "top" / "seq01"
    (seq / "depth" / "result_2018-08-20-11-22-00.png").unlink()
    with pytest.raises(BadInputError, match=r"rgb/result_2018-08-20-11-22-00\.png has no depth image"):
        open_dataset(tmp_path / "o")
    assert cv2.imwrite(str(seq / "depth" / "result_2018-08-20-11-21-20.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(BadInputError, match="uint8 pixels; depth must be"):
        open_dataset(tmp_path / "o", strict=False)[0]


# ---------------------------------------------------------------- info


def test_info_counts_sizes_rectangles_and_depth(cornell_dir):
    root, truth = cornell_dir
    _write_rgb(root / "01" / "pcd0150r.png", _rgb(H, W, 5))  # an image without annotations
    info = open_dataset(root).info()
    json.dumps(info)
    assert info["format"] == "cornell" and info["samples"] == 3 and info["scanned"] == 3 and info["readable"] == 3
    assert info["bad_samples"] == 0 and info["unannotated_images"] == 1
    assert info["image_size"] == {"height": H, "width": W} and info["image_sizes"] == {f"{W}x{H}": 3}
    assert info["rectangles"] == {"total": 6, "min": 1, "max": 3, "mean": 2.0, "images_without": 0}
    assert info["skipped_rectangles"] == 1 and info["negative_rectangles"] == 1
    all_depth = np.concatenate([t["depth"].ravel() for t in truth.values()])
    assert info["depth_m"]["min"] == pytest.approx(float(all_depth.min()))
    assert info["depth_m"]["max"] == pytest.approx(float(all_depth.max()))
    assert info["depth_m"]["hole_fraction"] == 0.0
    partial = open_dataset(root).info(max_samples=1)
    assert partial["scanned"] == 1 and partial["rectangles"]["total"] == 1


# ---------------------------------------------------------------- writer


def _observations(n: int) -> list[Observation]:
    out = []
    for i in range(n):
        depth = _depth(H, W, 50 + i)
        depth[2, 3], depth[4, 5] = np.nan, 0.0  # holes stay as they are
        rects = [rectangle_corners(20.123456 + i, 30.98765, 0.4 * j - 0.5, 18.3, 9.15) for j in range(2 + i)]
        truth = {"grasp_rectangles": rects}
        if i == 1:
            truth["negative_grasp_rectangles"] = [rectangle_corners(10.5, 12.25, 1.0, 10.0, 5.0)]
        out.append(Observation(_rgb(H, W, 60 + i), depth, ground_truth=truth))
    return out


def test_write_cornell_round_trip(tmp_path):
    observations = _observations(3)
    written = write_cornell(iter(observations), tmp_path / "out")
    folder = tmp_path / "out" / "01"
    assert written[:3] == [folder / "pcd0100r.png", folder / "pcd0100d.tiff", folder / "pcd0100cpos.txt"]
    assert len(written) == 3 * 3 + 1 and all(p.is_file() for p in written)
    assert (folder / "pcd0101cneg.txt").is_file()
    assert (folder / "pcd0100cpos.txt").read_text().splitlines()[0] == "{1:.3f} {0:.3f}".format(
        *observations[0].ground_truth["grasp_rectangles"][0][0])
    ds = open_dataset(tmp_path / "out")
    assert isinstance(ds, CornellDataset) and ds.ids == ["01/pcd0100", "01/pcd0101", "01/pcd0102"]
    for want, got in zip(observations, ds, strict=True):
        assert np.array_equal(got.rgb, want.rgb)
        assert got.depth_m.dtype == np.float32
        assert np.array_equal(got.depth_m.view(np.uint32), want.depth_m.view(np.uint32))  # bit-identical, NaN too
        for key in ("grasp_rectangles", "negative_grasp_rectangles"):
            for g, w in zip(got.ground_truth.get(key, []), want.ground_truth.get(key, []), strict=True):
                np.testing.assert_allclose(g, w, atol=5e-4, rtol=0)
        assert len(got.ground_truth.get("negative_grasp_rectangles", [])) == len(
            want.ground_truth.get("negative_grasp_rectangles", []))
    more = write_cornell(observations[:1], tmp_path / "out", start_index=7)
    assert more[0] == folder / "pcd0007r.png" and len(open_dataset(tmp_path / "out")) == 4


def _skumra_cornell(file_path: str) -> tuple[list[str], list[str], list[str], list[np.ndarray]]:
    """skumra/robotic-grasping's CornellDataset file discovery and
    GraspRectangles.load_from_cornell_file, re-implemented."""
    graspf = glob.glob(os.path.join(file_path, '*', 'pcd*cpos.txt'))
    graspf.sort()
    depthf = [f.replace('cpos.txt', 'd.tiff') for f in graspf]
    rgbf = [f.replace('d.tiff', 'r.png') for f in depthf]

    def to_no(line):
        x, y = line.split()
        return [int(round(float(y))), int(round(float(x)))]

    boxes = []
    for fname in graspf:
        grs = []
        with open(fname) as f:
            while True:
                p0 = f.readline()
                if not p0:
                    break
                p1, p2, p3 = f.readline(), f.readline(), f.readline()
                try:
                    grs.append(np.array([to_no(p0), to_no(p1), to_no(p2), to_no(p3)]))
                except ValueError:
                    continue
        boxes.append(grs)
    return graspf, depthf, rgbf, boxes


def _tiff_tags(path: Path) -> dict[int, int]:
    """The single-valued SHORT/LONG tags of a classic TIFF's first image."""
    data = path.read_bytes()
    order = {b"II": "<", b"MM": ">"}[data[:2]]
    magic, offset = struct.unpack(order + "HI", data[2:8])
    assert magic == 42
    (count,) = struct.unpack(order + "H", data[offset:offset + 2])
    tags = {}
    for i in range(count):
        tag, kind, n, value = struct.unpack(order + "HHI4s", data[offset + 2 + 12 * i:offset + 14 + 12 * i])
        if n == 1 and kind in (3, 4):
            tags[tag] = struct.unpack(order + ("H" if kind == 3 else "I"), value[:2 if kind == 3 else 4])[0]
    return tags


def test_written_cornell_fits_skumra_loader_conventions(tmp_path):
    observations = _observations(3)
    write_cornell(observations, tmp_path)
    graspf, depthf, rgbf, boxes = _skumra_cornell(str(tmp_path))
    assert len(graspf) == 3
    assert all(os.path.isfile(f) for f in depthf + rgbf)
    for obs, grs, df, rf in zip(observations, boxes, depthf, rgbf, strict=True):
        want = obs.ground_truth["grasp_rectangles"]
        assert len(grs) == len(want)
        for g, w in zip(grs, want):
            expected = [[int(round(float(f"{r:.3f}"))), int(round(float(f"{c:.3f}")))] for r, c in w]
            assert g.tolist() == expected
        # imageio/tifffile read this: an uncompressed, single-channel, 32-bit IEEE float TIFF
        tags = _tiff_tags(Path(df))
        assert tags[259] == 1 and tags[258] == 32 and tags[339] == 3 and tags[277] == 1
        assert (tags[256], tags[257]) == (W, H)
        bgr = cv2.imread(rf, cv2.IMREAD_UNCHANGED)
        assert np.array_equal(bgr[..., ::-1], obs.rgb)


def test_write_cornell_refuses_what_it_cannot_write(tmp_path):
    obs = _observations(1)[0]
    with pytest.raises(BadInputError, match="observation 0 has no grasp rectangles"):
        write_cornell([Observation(obs.rgb, obs.depth_m)], tmp_path / "a")
    assert len(write_cornell([Observation(obs.rgb, obs.depth_m)], tmp_path / "a", allow_empty=True)) == 3
    assert open_dataset(tmp_path / "a")[0].ground_truth["grasp_rectangles"] == []
    with pytest.raises(BadInputError, match="already exists"):
        write_cornell([obs], tmp_path / "a")
    write_cornell([obs], tmp_path / "a", overwrite=True)
    with pytest.raises(BadInputError, match="has no depth image"):
        write_cornell([Observation(obs.rgb, None, ground_truth=obs.ground_truth)], tmp_path / "b")
    with pytest.raises(BadInputError, match="depth is 64x47 but RGB is 64x48"):
        write_cornell([Observation(obs.rgb, obs.depth_m[1:], ground_truth=obs.ground_truth)], tmp_path / "b")
    with pytest.raises(BadInputError, match="rectangle 0 has shape"):
        write_cornell([Observation(obs.rgb, obs.depth_m, ground_truth={"grasp_rectangles": [np.zeros(8)]})],
                      tmp_path / "b")


def test_synthetic_scenes_written_as_cornell_read_back(tmp_path):
    from graspaudit.synthetic import make_scene

    rng = np.random.default_rng(3)
    scenes = (make_scene(rng) for _ in range(2))
    write_cornell(scenes, tmp_path)
    info = open_dataset(tmp_path).info()
    assert info["samples"] == 2 and info["image_size"] == {"height": 480, "width": 640}
    assert info["rectangles"]["min"] >= 1 and 0.5 < info["depth_m"]["min"] < info["depth_m"]["max"] < 0.8


# ---------------------------------------------------------------- scene source plugin


def test_dataset_scene_source(cornell_dir):
    from graspaudit.default_plugins import builtin_datasets

    root, truth = cornell_dir
    registered = []
    builtin_datasets.register_scene_sources(registered.append)
    (source,) = registered
    assert isinstance(source, SceneSource) and source.name == "dataset"
    frames = source.open({"path": str(root), "format": None})
    assert [o.meta["id"] for o in frames] == sorted(truth)
    (root / "01" / "pcd0101r.png").write_bytes(b"junk")
    with pytest.raises(BadInputError):
        list(source.open({"path": root}))
    assert len(list(source.open({"path": root, "strict": False}))) == 2
    jac = root.parent / "jac"
    make_jacquard(jac)
    assert next(iter(source.open({"path": jac, "depth": "stereo"}))).meta["depth"].endswith("_stereo_depth.tiff")
