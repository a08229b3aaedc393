"""Untrusted images, recordings, contracts, seeds and cache files end in one line and exit 3.

The hostile corpus (tests/hostile_inputs.py) runs through the CLI in-process; the unit tests
below pin each check: header parsing per format, the pixel and size limits, bounded MCAP
decompression and record counting, camera intrinsics, typed contracts, seeds, and the AQP
patch cache's atomic, hashed writes.
"""

from __future__ import annotations

import re

import math
import sys
import threading
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parent))

import hostile_inputs as hi  # noqa: E402
from graspaudit.cli import build_app  # noqa: E402
from graspaudit.cli._common import MAX_SEED, check_seed  # noqa: E402
from graspaudit.contract import InputContract  # noqa: E402
from graspaudit.errors import BadInputError  # noqa: E402
from graspaudit.image_headers import MIN_SIDE_PX, check_dimensions, check_npy_header, read_header  # noqa: E402
from graspaudit.imaging import read_depth, read_rgb  # noqa: E402
from graspaudit.limits import LimitExceeded, limits_overridden  # noqa: E402
from graspaudit.observation import Intrinsics, check_intrinsics  # noqa: E402
from graspaudit.sources.mcap import mcap_info, read_mcap  # noqa: E402
from graspaudit.sources.mcap_records import decompress  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("hostile_inputs")
    marker = out / "MARKER"
    return hi.build(out / "cases", marker), marker


def test_every_hostile_input_is_refused_in_one_line(corpus):
    cases, marker = corpus
    assert len(cases) >= 45 and len({c.name for c in cases}) == len(cases)
    assert {c.exit_code for c in cases} == {3}
    assert sum(c.bomb for c in cases) == 12
    app, runner = build_app(), CliRunner()
    wrong = []
    for case in cases:
        result = runner.invoke(app, case.argv, env=case.env or None)
        lines = result.stderr.strip().splitlines()
        if (result.exit_code != case.exit_code or len(lines) != 1 or not lines[0].startswith("graspaudit: error: ")
                or case.says.lower() not in lines[0].lower()):
            wrong.append(f"{case.name}: exit {result.exit_code}, stderr {lines[-3:]}")
    assert not wrong, "\n".join(wrong)
    assert not marker.exists()


# ---------------------------------------------------------------- image headers


@pytest.mark.parametrize("ext", [".png", ".jpg", ".tiff", ".bmp"])
def test_headers_of_real_files_give_their_size(tmp_path, ext):
    path = tmp_path / f"image{ext}"
    image = np.random.default_rng(0).random((37, 53)).astype(np.float32) if ext == ".tiff" else \
        np.zeros((37, 53, 3), np.uint8)
    assert cv2.imwrite(str(path), image)
    data = path.read_bytes()
    header = read_header(data[:64] if ext == ".tiff" else data, str(path),
                         lambda offset, n: data[offset: offset + n])  # a TIFF's IFD follows its pixels
    assert (header.width, header.height) == (53, 37)


def test_npy_header_gives_its_shape_without_reading_data(tmp_path):
    path = tmp_path / "depth.npy"
    np.save(path, np.zeros((40, 60), np.float32))
    assert check_npy_header(path.read_bytes()[:256], str(path)) == (40, 60)
    assert check_npy_header(hi.npy_bomb(30, 20), "x") == (30, 20)
    with pytest.raises(LimitExceeded, match="image_pixels"):
        check_npy_header(hi.npy_bomb(10_000, 10_000), "x")


@pytest.mark.parametrize("data", [hi.png_bomb(9000, 9000), hi.tiff_bomb(9000, 9000), hi.jpeg_bomb(9000, 9000),
                                  hi.bmp_bomb(9000, 9000)], ids=["png", "tiff", "jpeg", "bmp"])
def test_bomb_headers_are_read_and_refused_before_decoding(data):
    assert (read_header(data, "x").width, read_header(data, "x").height) == (9000, 9000)
    with limits_overridden(image_pixels=81_000_000):
        check_dimensions(9000, 9000, "x")
    with limits_overridden(image_pixels=80_999_999), pytest.raises(LimitExceeded, match="image_pixels"):
        check_dimensions(9000, 9000, "x")


def test_minimum_side():
    check_dimensions(MIN_SIDE_PX, MIN_SIDE_PX, "x")
    for w, h in ((MIN_SIDE_PX - 1, 100), (100, MIN_SIDE_PX - 1), (1, 1), (0, 0)):
        with pytest.raises(BadInputError, match=f"at least {MIN_SIDE_PX}x{MIN_SIDE_PX}"):
            check_dimensions(w, h, "x")


def test_truncated_headers_are_bad_input():
    for data in (b"\x89PNG\r\n\x1a\n\x00\x00", b"II*\x00\xff\xff\x00\x00", b"\xff\xd8\xff\xe0\x00\x10JFIF", b"BM\x00"):
        with pytest.raises(BadInputError, match="truncated or damaged"):
            read_header(data, "x")


def test_decoder_running_out_of_memory_is_bad_input(tmp_path, monkeypatch):
    path = tmp_path / "rgb.png"
    cv2.imwrite(str(path), np.zeros((32, 32, 3), np.uint8))

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(cv2, "imread", no_memory)
    with pytest.raises(BadInputError, match="more memory"):
        read_rgb(path)
    monkeypatch.setattr(np, "load", no_memory)
    (tmp_path / "d.npy").write_bytes(hi.npy_bomb(32, 32) + bytes(32 * 32 * 4))
    with pytest.raises(BadInputError, match="more memory"):
        read_depth(tmp_path / "d.npy")


def test_good_images_still_read(tmp_path):
    cv2.imwrite(str(tmp_path / "rgb.png"), np.full((20, 30, 3), (10, 20, 30), np.uint8))
    cv2.imwrite(str(tmp_path / "depth.tiff"), np.full((20, 30), 0.75, np.float32))
    np.save(tmp_path / "depth.npy", np.full((20, 30), 0.5, np.float32))
    assert read_rgb(tmp_path / "rgb.png")[0, 0].tolist() == [30, 20, 10]
    assert read_depth(tmp_path / "depth.tiff").shape == (20, 30) and read_depth(tmp_path / "depth.tiff")[0, 0] == 0.75
    assert read_depth(tmp_path / "depth.npy")[3, 4] == 0.5



def _png_with_half_its_rows(width: int = 64, height: int = 48) -> bytes:
    """An RGB PNG with valid chunks and CRCs whose IDAT ends after half the rows (libpng prints
    'libpng error: Not enough image data' on fd 2)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    rows = b"".join(b"\x00" + bytes(range(3 * width)) for _ in range(height // 2))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def _tiff_with_a_strip_past_its_end(width: int = 64, height: int = 48) -> bytes:
    """A float32 TIFF whose first strip offset points 2 GB past the end of the file (libtiff and
    OpenCV print 'TIFFFillStrip: Read error on strip 0' and a warning on fd 2)."""
    import struct

    ok, encoded = cv2.imencode(".tiff", np.full((height, width), 0.5, np.float32))
    data = bytearray(encoded.tobytes())
    (ifd,) = struct.unpack_from("<I", data, 4)
    (count,) = struct.unpack_from("<H", data, ifd)
    for at in range(ifd + 2, ifd + 2 + 12 * count, 12):
        tag, kind, n, value = struct.unpack_from("<HHII", data, at)
        if tag == 273:  # StripOffsets: LONGs, stored elsewhere when there are several
            struct.pack_into("<I", data, at + 8 if n == 1 else value, 0x7FFF0000)
            return bytes(data)
    raise AssertionError("OpenCV wrote a TIFF without StripOffsets")


@pytest.mark.parametrize("damaged", ["rgb-png", "depth-png", "depth-tiff"])
def test_a_damaged_image_is_one_stderr_line_at_the_file_descriptor(tmp_path, damaged):
    """The C decoders' own complaints never reach the terminal beside graspaudit's error line:
    run in a subprocess, so what libpng and libtiff write to fd 2 is really captured."""
    import os
    import subprocess

    cv2.imwrite(str(tmp_path / "rgb.png"), np.full((48, 64, 3), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "depth.tiff"), np.full((48, 64), 0.5, np.float32))
    bad = tmp_path / ("bad.tiff" if damaged == "depth-tiff" else "bad.png")
    bad.write_bytes(_tiff_with_a_strip_past_its_end() if damaged == "depth-tiff" else _png_with_half_its_rows())
    rgb, depth = (bad, tmp_path / "depth.tiff") if damaged == "rgb-png" else (tmp_path / "rgb.png", bad)
    env = {**os.environ, "GRASPAUDIT_LOAD_PLUGINS": ""}
    # the file really makes the library talk: plain OpenCV prints on fd 2 and decodes nothing
    plain = subprocess.run([sys.executable, "-c", f"import cv2; print(cv2.imread({str(bad)!r}, -1) is None)"],
                           capture_output=True, text=True, env=env, timeout=60)
    assert plain.stdout.strip() == "True" and plain.stderr.strip(), plain
    said = "Not enough image data" if bad.suffix == ".png" else "Read error on strip 0"
    assert said in plain.stderr
    result = subprocess.run([sys.executable, "-m", "graspaudit", "predict", "--rgb", str(rgb), "--depth", str(depth)],
                            capture_output=True, text=True, env=env, timeout=120)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 3, result.stderr
    assert len(lines) == 1 and lines[0].startswith(f"graspaudit: error: {bad} is not an image file OpenCV can read"), lines
    assert said in lines[0]  # the library's reason, quoted once, inside graspaudit's line
    assert result.stdout == ""


def test_opencvs_own_pixel_cap_is_set_before_any_module_loads_cv2(tmp_path):
    """OpenCV reads OPENCV_IO_MAX_IMAGE_PIXELS once, when cv2 loads (graspaudit.grasp imports cv2
    before graspaudit.imaging does): the cap from GRASPAUDIT_LIMITS holds behind the header check,
    which --limit raised alone, and the message says how to raise both."""
    import os
    import subprocess

    cv2.imwrite(str(tmp_path / "rgb.png"), np.full((48, 64, 3), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "depth.tiff"), np.full((48, 64), 0.5, np.float32))
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}
    env.update(GRASPAUDIT_LOAD_PLUGINS="", GRASPAUDIT_LIMITS="image_pixels=1000")
    result = subprocess.run([sys.executable, "-m", "graspaudit", "--limit", "image_pixels=100000", "predict",
                             "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.tiff")],
                            capture_output=True, text=True, env=env, timeout=120)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 3, result.stderr
    assert len(lines) == 1 and "3,072 pixels, more than OpenCV's own cap OPENCV_IO_MAX_IMAGE_PIXELS=1000" in lines[0]
    assert "GRASPAUDIT_LIMITS=image_pixels=VALUE" in lines[0]


def test_the_held_stderr_is_restored_and_quoted(tmp_path):
    import contextlib
    import os

    from graspaudit.imaging import native_reason, native_stderr_held

    before = os.fstat(2)
    with native_stderr_held() as said:
        os.write(2, b"[ERROR:0@0.036] global grfmt_tiff.cpp:117 TIFF_Error TIFFFillStrip: Read error on strip 0\n")
        with contextlib.suppress(BlockingIOError):  # more than a pipe holds: dropped, never blocking
            os.write(2, b"x" * (1 << 17))
            os.write(2, b"x" * (1 << 17))
    after = os.fstat(2)
    assert (before.st_dev, before.st_ino) == (after.st_dev, after.st_ino)
    assert said[0].endswith("Read error on strip 0")
    assert native_reason(said) == "TIFFFillStrip: Read error on strip 0"
    assert native_reason(["libpng warning: iCCP: known incorrect sRGB profile", "libpng error: bad"]) == "libpng error: bad"
    assert native_reason([]) == ""



def test_a_torchscript_model_over_the_memory_ceiling_at_load_names_the_limit(tmp_path):
    """The worker running out of its memory ceiling while torch loads the archive is the limit
    model_memory_bytes (how to raise it), not 'a damaged archive'."""
    import torch

    from graspaudit.modelfile import load_model
    from graspaudit.modelfile.torchscript import export
    from graspaudit.models.architectures.ggcnn import GGCNN

    torch.manual_seed(0)
    contract = InputContract(modality="rgbd", channel_order="DRGB", input_size=(48, 48))
    path = export(GGCNN(input_channels=4).eval(), contract, tmp_path / "ts.pt", name="ts")
    with limits_overridden(model_memory_bytes=1 << 20), pytest.raises(LimitExceeded) as info:
        load_model(path)
    assert info.value.limit == "model_memory_bytes"
    # the ceiling is met while torch loads the archive or in the load's self-test pass, as the
    # allocator happens to go: either way the line names the limit
    assert re.match(r"(loading model ts in its sandboxed worker|model ts's .*) exceeds the limit model_memory_bytes",
                    info.value.one_line()), info.value.one_line()
    assert load_model(path).contract.input_size == (48, 48)  # within the default ceiling it loads


# ---------------------------------------------------------------- MCAP


def test_decompression_is_capped_at_the_declared_size():
    import lz4.frame
    import zstandard
    from mcap.exceptions import McapError

    body = bytes(range(256)) * 4096
    for name, packed in (("zstd", zstandard.ZstdCompressor().compress(body)), ("lz4", lz4.frame.compress(body))):
        assert bytes(decompress(name, packed, len(body))) == body
        with pytest.raises(McapError, match="more than"):
            decompress(name, packed, len(body) - 1)
        with pytest.raises(McapError, match="not the"):
            decompress(name, packed, len(body) + 1)


def test_mcap_limits_apply_to_a_good_recording():
    assert mcap_info(hi.TINY_MCAP)["frames"] == 3
    with read_mcap(hi.TINY_MCAP) as frames:
        assert len(list(frames)) == 3
    with limits_overridden(mcap_records=18), pytest.raises(LimitExceeded, match="mcap_records"):
        read_mcap(hi.TINY_MCAP)  # its index lists 18 messages, plus channels, schemas and a chunk
    with limits_overridden(mcap_chunk_bytes=1000), pytest.raises(LimitExceeded, match="mcap_chunk_bytes"):
        read_mcap(hi.TINY_MCAP)


def test_unindexed_bombs_are_refused_in_the_linear_pass(tmp_path):
    with pytest.raises(LimitExceeded, match="mcap_chunk_bytes"):
        read_mcap(hi.mcap_with_chunk(tmp_path / "a.mcap", "lz4", hi._lz4_zeros(1 << 20), 1 << 30))
    with limits_overridden(mcap_records=1000), pytest.raises(LimitExceeded, match="mcap_records"):
        read_mcap(hi.mcap_with_chunk(tmp_path / "b.mcap", "zstd", hi._zstd_zeros(1 << 20), 1 << 20))
    with pytest.raises(BadInputError, match="damaged.*decompress"):
        read_mcap(hi.mcap_with_chunk(tmp_path / "c.mcap", "zstd", b"not zstd at all", 100))


# ---------------------------------------------------------------- intrinsics, contracts, seeds


@pytest.mark.parametrize("field, value", [("fx", 0.0), ("fx", -1.0), ("fy", math.nan), ("fx", math.inf),
                                          ("cx", math.nan), ("cy", -math.inf)])
def test_impossible_intrinsics_are_refused_by_name(field, value):
    good = Intrinsics(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480)
    check_intrinsics(good, "f.mcap")
    check_intrinsics(Intrinsics(fx=600.0, fy=600.0, cx=-5.0, cy=0.0, width=640, height=480), "f.mcap")
    from dataclasses import replace

    with pytest.raises(BadInputError, match=rf"f\.mcap: .*{field} = "):
        check_intrinsics(replace(good, **{field: value}), "f.mcap")


GOOD = {"modality": "rgbd", "input_size": [144, 144]}


@pytest.mark.parametrize("name", sorted(hi.BAD_CONTRACTS))
def test_bad_contract_values_name_their_key(name):
    data, says = hi.BAD_CONTRACTS[name]
    with pytest.raises(BadInputError, match=says) as info:
        InputContract.from_dict(data, where="m.json")
    assert info.value.one_line().startswith("m.json: ") or "channel_order" in says


def test_good_contracts_still_load():
    c = InputContract.from_dict({**GOOD, "depth_clip": 2, "rgb_mean": [0.4, 0.5, 0.6], "rgb_std": [0.2, 0.2, 0.2],
                                 "rgb_norm": "dataset", "peak_distance_px": 10.0, "width_scale": 100})
    assert c.input_size == (144, 144) and c.depth_clip == 2.0 and c.rgb_mean == (0.4, 0.5, 0.6)
    assert c.peak_distance_px == 10 and isinstance(c.peak_distance_px, int)
    assert InputContract.from_dict(c.to_dict()) == c
    for bad in ([1], "rgbd", None):
        with pytest.raises(BadInputError, match="JSON object"):
            InputContract.from_dict(bad)
    with pytest.raises(BadInputError, match="rgb_std must be positive"):
        InputContract.from_dict({**GOOD, "rgb_norm": "dataset", "rgb_mean": [0, 0, 0], "rgb_std": [1, 0, 1]})


def test_seed_check():
    import typer

    assert check_seed(None) is None and check_seed(0) == 0 and check_seed(MAX_SEED) == MAX_SEED
    for bad in (-1, MAX_SEED + 1):
        with pytest.raises(typer.Exit) as info:
            check_seed(bad)
        assert info.value.exit_code == 3


# ---------------------------------------------------------------- the AQP patch cache


@pytest.fixture(scope="module")
def demo_model():
    from graspaudit.modelfile import load_model

    return load_model(hi.DEMO_MODEL)


def _patch(value: float):
    from graspaudit.qfaap.aqp import AqpResult

    return AqpResult(np.full((3, 144, 144), value, np.float32), "RGB", {"value": value}, [1.0, 0.5])


def test_cache_entries_carry_a_hash_and_round_trip(demo_model, tmp_path, monkeypatch):
    from graspaudit.qfaap import aqp

    monkeypatch.setenv(aqp.CACHE_ENV, str(tmp_path))
    path = aqp.cache_patch(demo_model, _patch(0.25))
    with zipfile.ZipFile(path) as z:
        assert "sha256.npy" in z.namelist()
    back = aqp.load_cached_patch(demo_model)
    assert back.settings == {"value": 0.25} and float(back.patch.mean()) == 0.25
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left behind


@pytest.mark.parametrize("damage", ["truncated", "garbled", "hash-mismatch", "no-hash", "not-a-zip", "wrong-shape"])
def test_a_damaged_cache_entry_is_ignored_with_one_warning(demo_model, tmp_path, monkeypatch, capsys, damage):
    from graspaudit.qfaap import aqp

    monkeypatch.setenv(aqp.CACHE_ENV, str(tmp_path))
    path = aqp.cache_patch(demo_model, _patch(0.5))
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbled":
        path.write_bytes(data[:200] + bytes(b ^ 0x5A for b in data[200:400]) + data[400:])
    elif damage in ("hash-mismatch", "no-hash", "wrong-shape"):
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        if damage == "hash-mismatch":
            arrays["patch"] = arrays["patch"] + 0.25
        elif damage == "no-hash":
            del arrays["sha256"]
        else:
            arrays["patch"] = arrays["patch"][:, :10]
            arrays.pop("sha256")
            arrays["sha256"] = np.array(aqp._payload_sha256(arrays))
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    else:
        path.write_bytes(b"garbage" * 100)
    capsys.readouterr()
    assert aqp.load_cached_patch(demo_model) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("graspaudit: warning: ignoring the cached AQP patch")
    if damage != "wrong-shape":
        with pytest.raises(BadInputError, match="intact AQP patch file" if damage != "no-hash" else "SHA-256"):
            aqp.load_patch(path, require_hash=True)
    aqp.cache_patch(demo_model, _patch(0.75))  # a refit replaces the damaged entry
    assert float(aqp.load_cached_patch(demo_model).patch.mean()) == 0.75


def test_two_concurrent_writers_never_corrupt_the_entry(demo_model, tmp_path, monkeypatch):
    from graspaudit.qfaap import aqp

    monkeypatch.setenv(aqp.CACHE_ENV, str(tmp_path))
    path = aqp.patch_cache_path(demo_model)
    patches = {0.2: _patch(0.2), 0.8: _patch(0.8)}
    for p in patches.values():  # different, incompressible contents, so a mix would show
        p.patch[:] = np.random.default_rng(int(p.settings["value"] * 10)).random(p.patch.shape, np.float32)
    start, errors, seen = threading.Barrier(3), [], set()

    def writer(value: float) -> None:
        start.wait()
        try:
            for _ in range(15):
                aqp.save_patch(patches[value], path)
        except Exception as exc:  # noqa: BLE001 - what the test looks for
            errors.append(repr(exc))

    def reader() -> None:
        start.wait()
        for _ in range(40):
            if path.exists():
                try:
                    got = aqp.load_patch(path, require_hash=True)
                except Exception as exc:  # noqa: BLE001
                    errors.append(repr(exc))
                    continue
                seen.add(got.settings["value"])
                assert np.array_equal(got.patch, patches[got.settings["value"]].patch)

    threads = [threading.Thread(target=writer, args=(v,)) for v in patches] + [threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    final = aqp.load_patch(path, require_hash=True)
    assert np.array_equal(final.patch, patches[final.settings["value"]].patch)
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_every_limit_is_documented_with_its_default():
    """docs/model-files.md's table of limits names each field of Limits once, with its default."""
    import re
    from dataclasses import fields

    from graspaudit.limits import Limits

    text = (Path(__file__).resolve().parent.parent / "docs" / "model-files.md").read_text()
    section = text.split("\n## Limits\n", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `(\w+)` \| ([^|]+) \|", section, flags=re.M)
    scale = {"KiB": 1 << 10, "MiB": 1 << 20, "GiB": 1 << 30}
    documented = {}
    for name, default in rows:
        number, _, unit = default.strip().partition(" ")
        documented[name] = int(number.replace(",", "")) * scale.get(unit, 1)
    assert len(rows) == len(documented)
    assert documented == {f.name: f.default for f in fields(Limits)}
