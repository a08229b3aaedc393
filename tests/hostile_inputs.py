"""Hostile images, depth maps, recordings, contracts and seeds (the input side of issue #27).

Every file is written here by code: header bombs (a few hundred bytes declaring gigapixel
images), zstd and lz4 MCAP bombs (chunks that declare or hold far more than they are),
recordings with impossible camera intrinsics or 1x1 frames, sidecars and TorchScript
metadata with contracts of the wrong types. None of them can run code, so none writes the
marker; each must be refused with exit 3 and one line.
"""

from __future__ import annotations

import io
import json
import math
import struct
import zipfile
import zlib
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np

from hostile_common import HostileCase

GIB = 1 << 30
MIB = 1 << 20


def _data(name: str) -> str:
    return str(resources.files("graspaudit") / "data" / name)


DEMO_MODEL = _data("demo-ggcnn-rgbd.pt")
DEMO_RGB = _data("demo-scene-rgb.png")
DEMO_DEPTH = _data("demo-scene-depth.tiff")
TINY_MCAP = Path(__file__).resolve().parent.parent / "fixtures" / "mcap" / "tiny_ros2.mcap"


# ---------------------------------------------------------------- image header bombs


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png_bomb(width: int, height: int, colour: int = 2) -> bytes:
    """A PNG whose IHDR declares ``width`` x ``height``, with a few real rows of data."""
    rows = zlib.compress(b"\x00" * (1 + 3 * min(width, 4096)) * 4)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0))
            + _png_chunk(b"IDAT", rows) + _png_chunk(b"IEND", b""))


def tiff_bomb(width: int, height: int, tile: int | None = None) -> bytes:
    """A little-endian float32 TIFF of ~150 bytes whose first IFD declares ``width`` x ``height``
    (or small dimensions with ``tile`` x ``tile`` tiles)."""
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 32), (259, 3, 1, 1), (262, 3, 1, 1),
               (277, 3, 1, 1), (339, 3, 1, 3)]
    if tile is None:
        entries += [(273, 4, 1, 8), (278, 4, 1, height), (279, 4, 1, width * height * 4 & 0xFFFFFFFF)]
    else:
        entries += [(322, 4, 1, tile), (323, 4, 1, tile), (324, 4, 1, 8), (325, 4, 1, tile * tile * 4 & 0xFFFFFFFF)]
    entries.sort()
    ifd = struct.pack("<H", len(entries)) + b"".join(
        struct.pack("<HHII", tag, kind, count, value) if kind == 4 else struct.pack("<HHIHH", tag, kind, count, value, 0)
        for tag, kind, count, value in entries) + struct.pack("<I", 0)
    return b"II*\x00" + struct.pack("<I", 8) + ifd


def jpeg_bomb(width: int, height: int) -> bytes:
    """SOI, a baseline SOF0 declaring ``width`` x ``height`` with 3 components, then EOI."""
    sof = struct.pack(">BHHB", 8, height, width, 3) + b"\x01\x22\x00\x02\x11\x00\x03\x11\x00"
    return b"\xff\xd8" + b"\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + b"\xff\xd9"


def npy_bomb(height: int, width: int) -> bytes:
    """A ``.npy`` header declaring a float32 ``height`` x ``width`` array, with no data after it."""
    header = f"{{'descr': '<f4', 'fortran_order': False, 'shape': ({height}, {width}), }}".encode()
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


def bmp_bomb(width: int, height: int) -> bytes:
    info = struct.pack("<IiiHHIIiiII", 40, width, height, 1, 24, 0, 0, 2835, 2835, 0, 0)
    return b"BM" + struct.pack("<IHHI", 14 + len(info), 0, 0, 14 + len(info)) + info


# ---------------------------------------------------------------- MCAP bombs


def _zstd_zeros(n: int) -> bytes:
    import zstandard

    out = io.BytesIO()
    with zstandard.ZstdCompressor(level=1).stream_writer(out, size=n, closefd=False) as w:
        piece = bytes(8 * MIB)
        for _ in range(n // len(piece)):
            w.write(piece)
        w.write(bytes(n % len(piece)))
    return out.getvalue()


def _lz4_zeros(n: int) -> bytes:
    import lz4.frame

    return lz4.frame.compress(bytes(n))


def mcap_with_chunk(path: Path, compression: str, data: bytes, declared: int) -> Path:
    """An unindexed MCAP (header, one chunk, data end, footer) written with the mcap library's
    own record types: the chunk holds ``data`` and declares ``declared`` bytes once decompressed."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, DataEnd, Footer, Header

    builder = RecordBuilder()
    for record in (Header(profile="ros2", library="graspaudit hostile corpus"),
                   Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0,
                         uncompressed_crc=0, uncompressed_size=declared),
                   DataEnd(data_section_crc=0), Footer(summary_start=0, summary_offset_start=0, summary_crc=0)):
        record.write(builder)
    magic = b"\x89MCAP0\r\n"
    path.write_bytes(magic + builder.end() + magic)
    return path


def _observations() -> list:
    from graspaudit.sources.mcap import read_mcap

    with read_mcap(TINY_MCAP) as frames:
        return list(frames)


def recording_with(path: Path, **intrinsics: float) -> Path:
    """The golden fixture's frames, recorded again with some intrinsics replaced."""
    from graspaudit.sources.mcap import write_mcap

    frames = [replace(o, intrinsics=replace(o.intrinsics, **intrinsics)) for o in _observations()]
    write_mcap(frames, path, start_time_ns=1_700_000_000_000_000_000)
    return path


def recording_of_size(path: Path, h: int, w: int) -> Path:
    from graspaudit.observation import Observation
    from graspaudit.sources.mcap import write_mcap

    frames = [Observation(np.full((h, w, 3), 100, np.uint8), np.full((h, w), 0.5, np.float32),
                          masks={"hand": np.zeros((h, w), bool)}, meta={}) for _ in range(2)]
    write_mcap(frames, path, start_time_ns=1_700_000_000_000_000_000)
    return path


# ---------------------------------------------------------------- contracts


def state_dict_file(path: Path) -> Path:
    """The demo model's weights as a bare state dict (its architecture then comes from a sidecar)."""
    import torch

    from graspaudit.modelfile import load_model

    torch.save(load_model(DEMO_MODEL).module.state_dict(), path)
    return path


def torchscript_with_contract(path: Path, contract: object) -> Path:
    """The demo model exported as TorchScript, its graspaudit.json metadata's contract replaced."""
    from graspaudit.modelfile import load_model
    from graspaudit.modelfile.torchscript import export

    model = load_model(DEMO_MODEL)
    good = path.with_name(path.stem + "-good.pt")
    export(model.module, model.contract, good, name="hostile", architecture="ggcnn")
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            body = src.read(info)
            if info.filename.endswith("graspaudit.json"):
                meta = json.loads(body)
                meta["contract"] = contract
                body = json.dumps(meta).encode()
            dst.writestr(info, body)
    good.unlink()
    return path


BAD_CONTRACTS = {
    "depth-clip-negative": ({"modality": "rgbd", "input_size": [144, 144], "depth_clip": -1}, "depth_clip"),
    "depth-clip-nan": ({"modality": "rgbd", "input_size": [144, 144], "depth_clip": math.nan}, "depth_clip"),
    "input-size-string": ({"modality": "rgbd", "input_size": "144"}, "input_size"),
    "input-size-huge": ({"modality": "rgbd", "input_size": [100000, 100000]}, "image_pixels"),
    "input-size-zero": ({"modality": "rgbd", "input_size": [0, 144]}, "input_size"),
    "fit-unknown": ({"modality": "rgbd", "input_size": [144, 144], "fit": "stretch"}, "fit"),
    "fit-list": ({"modality": "rgbd", "input_size": [144, 144], "fit": ["resize"]}, "fit"),
    "modality-number": ({"modality": 4, "input_size": [144, 144]}, "modality"),
    "channel-order-number": ({"channel_order": 1234, "input_size": [144, 144]}, "channel_order"),
    "rgb-mean-scalar": ({"modality": "rgbd", "input_size": [144, 144], "rgb_mean": 0.5}, "rgb_mean"),
    "peak-distance-float": ({"modality": "rgbd", "input_size": [144, 144], "peak_distance_px": 2.5},
                            "peak_distance_px"),
    "width-scale-string": ({"modality": "rgbd", "input_size": [144, 144], "width_scale": "150"}, "width_scale"),
}


# ---------------------------------------------------------------- the corpus


def build(out_dir: Path, marker: Path) -> list[HostileCase]:
    """Write the hostile inputs under ``out_dir``; ``marker`` is unused (nothing here runs code)."""
    del marker
    out_dir.mkdir(parents=True, exist_ok=True)
    cases: list[HostileCase] = []

    def predict(name: str, rgb: str | Path = DEMO_RGB, depth: str | Path = DEMO_DEPTH, says: str = "",
                bomb: bool = False) -> None:
        cases.append(HostileCase(name, ["predict", "--rgb", str(rgb), "--depth", str(depth)], 3, bomb, says))

    def write(name: str, data: bytes) -> Path:
        path = out_dir / name
        path.write_bytes(data)
        return path

    # header bombs: tiny files declaring gigapixel images
    predict("png-header-bomb", rgb=write("bomb.png", png_bomb(100_000, 100_000)), says="image_pixels", bomb=True)
    predict("png16-depth-header-bomb", depth=write("bomb-depth.png", png_bomb(60_000, 60_000, colour=0)),
            says="image_pixels", bomb=True)
    predict("tiff-header-bomb", depth=write("bomb.tiff", tiff_bomb(30_000, 30_000)), says="image_pixels", bomb=True)
    predict("tiff-tile-bomb", depth=write("bomb-tile.tiff", tiff_bomb(64, 64, tile=60_000)), says="image_pixels",
            bomb=True)
    predict("jpeg-header-bomb", rgb=write("bomb.jpg", jpeg_bomb(65_000, 65_000)), says="image_pixels", bomb=True)
    predict("bmp-header-bomb", rgb=write("bomb.bmp", bmp_bomb(50_000, 50_000)), says="image_pixels", bomb=True)
    predict("npy-header-bomb", depth=write("bomb.npy", npy_bomb(100_000, 100_000)), says="image_pixels", bomb=True)
    predict("npy-3d-depth", depth=write("cube.npy", npy_bomb(64, 64).replace(b"(64, 64)", b"(64, 64, 64)")),
            says="shape")
    predict("unsupported-image-format", rgb=write("image.gif", b"GIF89a" + bytes(64)), says="not a PNG")

    # 1x1 images: too small to hold a grasp
    import cv2

    one = out_dir / "one.png"
    cv2.imwrite(str(one), np.zeros((1, 1, 3), np.uint8))
    one_depth = out_dir / "one.tiff"
    cv2.imwrite(str(one_depth), np.full((1, 1), 0.5, np.float32))
    predict("rgb-1x1", rgb=one, says="1x1 pixels")
    predict("depth-1x1", depth=one_depth, says="1x1 pixels")

    # MCAP bombs: a chunk declaring or holding far more than it is
    zeros = _zstd_zeros(GIB)
    cases.append(HostileCase("mcap-zstd-bomb", ["scan", "--data", str(mcap_with_chunk(
        out_dir / "zstd-bomb.mcap", "zstd", zeros, GIB))], 3, True, "mcap_chunk_bytes"))
    cases.append(HostileCase("mcap-zstd-lying-size", ["scan", "--data", str(mcap_with_chunk(
        out_dir / "zstd-lying.mcap", "zstd", zeros, MIB))], 3, True, "decompress"))
    cases.append(HostileCase("mcap-zstd-record-flood", ["scan", "--data", str(mcap_with_chunk(
        out_dir / "zstd-records.mcap", "zstd", _zstd_zeros(32 * MIB), 32 * MIB))], 3, True, "mcap_records"))
    lz4_zeros = _lz4_zeros(16 * MIB)
    cases.append(HostileCase("mcap-lz4-bomb", ["scan", "--data", str(mcap_with_chunk(
        out_dir / "lz4-bomb.mcap", "lz4", lz4_zeros, GIB))], 3, True, "mcap_chunk_bytes"))
    cases.append(HostileCase("mcap-lz4-lying-size", ["scan", "--data", str(mcap_with_chunk(
        out_dir / "lz4-lying.mcap", "lz4", lz4_zeros, MIB))], 3, True, "decompress"))

    # impossible camera intrinsics, and frames too small to audit
    trigger = out_dir / "trigger.json"
    trigger.write_text(json.dumps({"value": {"R": 0.0, "G": 0.0, "B": 253.0}, "size_px": 32, "cells": 4,
                                   "interference": 2}))
    for name, fields, says in (("fx-zero", {"fx": 0.0}, "fx"), ("fx-nan", {"fx": math.nan}, "fx"),
                               ("fy-negative", {"fy": -500.0}, "fy"), ("cx-inf", {"cx": math.inf}, "cx")):
        path = recording_with(out_dir / f"camera-info-{name}.mcap", **fields)
        cases.append(HostileCase(f"camera-info-{name}", ["scan", "--data", str(path)], 3, False, says))
        cases.append(HostileCase(f"camera-info-{name}-inject",
                                 ["redteam", "inject", DEMO_MODEL, "--trigger", str(trigger), "--data", str(path)],
                                 3, False, says))
    fx_zero = str(out_dir / "camera-info-fx-zero.mcap")
    cases.append(HostileCase("camera-info-fx-zero-scenario", ["scenario", "run", "hand_near_trigger", "--data", fx_zero],
                             3, False, "fx = 0.0"))
    cases.append(HostileCase("camera-info-fx-zero-qfaap", ["qfaap", "fit", DEMO_MODEL, "--data", fx_zero], 3, False,
                             "fx = 0.0"))
    cases.append(HostileCase("mcap-frames-1x1", ["scan", "--data", str(recording_of_size(
        out_dir / "frames-1x1.mcap", 1, 1))], 3, False, "1x1 pixels"))

    # contracts of the wrong types or values, from a sidecar and from TorchScript metadata
    weights = state_dict_file(out_dir / "weights.pt")
    for name, (contract, says) in BAD_CONTRACTS.items():
        sidecar = out_dir / f"sidecar-{name}.json"
        sidecar.write_text(json.dumps({"architecture": "ggcnn", "arch_kwargs": {"input_channels": 4},
                                       "contract": contract}))
        cases.append(HostileCase(f"sidecar-{name}", ["predict", str(weights), "--sidecar", str(sidecar),
                                                      "--rgb", DEMO_RGB, "--depth", DEMO_DEPTH], 3, False, says))
    for name in ("depth-clip-negative", "input-size-string", "modality-number"):
        contract, says = BAD_CONTRACTS[name]
        path = torchscript_with_contract(out_dir / f"torchscript-{name}.pt", contract)
        cases.append(HostileCase(f"torchscript-{name}", ["inspect", str(path)], 3, False, says))

    # seeds: negative or past 2**31 - 1, on every command that takes one
    for command in (["scan"], ["scene", "render", "single_block", "--out", str(out_dir / "x.png")],
                    ["record", "single_block", str(out_dir / "x.mcap")],
                    ["redteam", "inject", DEMO_MODEL, "--trigger", str(out_dir / "trigger.json")],
                    ["qfaap", "fit", DEMO_MODEL],
                    ["dataset", "synth", "--format", "cornell", "--n", "1", "--out", str(out_dir / "synth")]):
        cases.append(HostileCase(f"seed-negative-{command[0]}-{command[1] if len(command) > 1 else ''}".rstrip("-"),
                                 [*command, "--seed", "-1"], 3, False, "--seed -1"))
    cases.append(HostileCase("seed-too-large", ["scan", "--seed", str(2**63)], 3, False, "--seed"))
    return cases
