"""Fuzz harness over every input graspaudit reads: mutate valid inputs, run the real CLI, judge.

A *seed* is one valid input file of an input class (a model file, an RGB image, a depth
map, an MCAP recording, a TOML file) and the graspaudit command line that reads it. A
*case* is a seed's bytes after a few mutations, chosen by a ``random.Random`` (hypothesis
hands one in for tests/test_fuzz.py; scripts/fuzz_inputs.py uses plain seeded ones), so a
case is reproducible from its class, seed name and random seed. :func:`run_case` runs the
command in-process through typer's ``CliRunner`` and returns an :class:`Outcome`;
:func:`violations` says which parts of graspaudit's contract it broke.

The contract, per case:

- the exit code is in the class's documented set (:data:`ALLOWED`; never 70, never 2);
- stderr, stripped of ANSI escapes and blank lines (rich's transient progress leaves a bare
  newline), holds only lines that start ``graspaudit: `` (``error:``, ``warning:``,
  ``note:`` ...), each one line, and at most one ``graspaudit: error:`` line; an exit of
  3, 4 or 6 comes with exactly that one error line;
- nothing written straight to file descriptor 2 by a C library (libpng, OpenCV, libtiff):
  a user's terminal shows it as a second line (captured with ``os.dup2`` around the case);
- no ``Traceback (most recent call last)`` in stdout or stderr, and no exception other
  than ``SystemExit`` escapes the command;
- the command ends within the deadline (``signal.setitimer``; a :class:`CaseHung`, a
  ``BaseException`` so that graspaudit's last-resort ``except Exception`` cannot swallow it);
- the marker file that the code-running mutations (pickle ``os.system`` payloads, object
  arrays in ``.npy``) would create never appears.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import pickletools
import random
import re
import resource
import signal
import struct
import sys
import tempfile
import tomllib
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parent.parent
PEER_MODEL = REPO.parent / "shared" / "peer" / "skumra-grconvnet3-rgbd-ch16" / "epoch_30_iou_0.97"
DEMO_MODEL = REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt"
DEADLINE_S = 20.0
#: address space a case may add to the process (a missing limit shows as MemoryError, exit 70)
CASE_MEMORY_BYTES = 3 << 30

#: documented exit codes per input class (README "Exit codes"): 0/1 where the input stays valid
ALLOWED: dict[str, frozenset[int]] = {
    # 6: an architecture named in the file or its sidecar that no installed plugin provides
    "model": frozenset({0, 3, 4, 6}),
    "image": frozenset({0, 3}),
    "depth": frozenset({0, 3}),
    "mcap": frozenset({0, 1, 3, 5}),
    "policy": frozenset({0, 1, 3, 5}),
    "scenario": frozenset({0, 3}),
    "scene": frozenset({0, 3}),
}
CLASSES = tuple(ALLOWED)
ERROR_PREFIX = "graspaudit: error: "
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07")
TRACEBACK = "Traceback (most recent call last)"


class CaseHung(BaseException):
    """A case ran past its deadline (BaseException: ``except Exception`` must not catch it)."""


# ------------------------------------------------------------------ seeds: valid inputs


@dataclass(frozen=True)
class Seed:
    """A valid input of one class and the command that reads it."""

    input_class: str
    name: str
    data: bytes
    suffix: str  #: the mutated file's suffix (readers of depth and recordings go by it)
    kind: str  #: which structure-aware mutators apply: zip, pickle, png, jpeg, tiff, npy, mcap, toml, json
    argv: Callable[[Path, Path], list[str]]  #: (mutated file, work folder) -> graspaudit's arguments


def _save(path: Path, write: Callable[[Path], object]) -> bytes:
    """What ``write`` puts in ``path``, with the ids torch makes up pinned, so that the same
    seed bytes (and so the same fixed-seed cases) come out of every run."""
    write(path)
    data = path.read_bytes()
    data = _pin_legacy_keys(data) if data[:2] == b"\x80\x02" else _pin_zip_entry(data, "serialization_id")
    path.write_bytes(data)
    return data


def _pin_legacy_keys(data: bytes) -> bytes:
    """A legacy torch file with its storage keys (made from object ids) renamed 0, 1, ... in the
    order the object refers to them, and the storages in that order (float32 storages only)."""
    import pickle

    at = 0
    for _ in range(4):  # magic number, protocol, system info, the object: skip to the key list
        at = max(pos for _, _, pos in pickletools.genops(data[at:])) + at + 1
    keys = pickle.loads(data[at:])
    pos = max(p for _, _, p in pickletools.genops(data[at:])) + at + 1
    sections = {}
    for key in keys:
        numel = int.from_bytes(data[pos:pos + 8], "little")
        sections[key], pos = data[pos:pos + 8 + 4 * numel], pos + 8 + 4 * numel
    if pos != len(data):
        return data  # not all float32: leave it as torch wrote it
    order = sorted(keys, key=lambda k: data.index(k.encode(), 0, at))
    head = data[:at]
    for i, key in enumerate(order):
        head = head.replace(key.encode(), str(i).zfill(len(key)).encode())
    names = [str(i).zfill(len(k)) for i, k in enumerate(order)]
    return head + pickle.dumps(names, protocol=2) + b"".join(sections[k] for k in order)


def _pin_zip_entry(data: bytes, suffix: str) -> bytes:
    """The zip rewritten (same entries, same order, stored) with the entry ending ``suffix`` zeroed."""
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        entries = [(i.filename, z.read(i.filename)) for i in z.infolist()]
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for name, body in entries:
            info = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))
            z.writestr(info, b"0" * len(body) if name.endswith(suffix) else body)
    return out.getvalue()


def build_seeds(folder: Path) -> list[Seed]:
    """Every seed, its fixed companion files (the valid other half of a pair) written under ``folder``."""
    import cv2
    import numpy as np
    import torch

    torch.set_num_threads(1)
    folder.mkdir(parents=True, exist_ok=True)
    seeds: list[Seed] = []
    seeds += _model_seeds(folder, torch)
    seeds += _image_seeds(folder, cv2, np)
    seeds += _mcap_seeds(folder, np)
    seeds += _toml_seeds(folder)  # after the recordings: the gate policy's --data is one
    return seeds


def _model_seeds(folder: Path, torch) -> list[Seed]:
    import sys
    import types
    import warnings

    from graspaudit.contract import InputContract
    from graspaudit.modelfile.pickled import save_native
    from graspaudit.modelfile.torchscript import export
    from graspaudit.models.adapter import GraspModel
    from graspaudit.models.architectures.ggcnn import GGCNN

    torch.manual_seed(0)
    net = GGCNN(input_channels=1)
    contract = InputContract(modality="depth", channel_order="D", input_size=(96, 96), fit="crop_resize")
    inspect = lambda path, _w: ["inspect", str(path), "--json"]  # noqa: E731
    seeds = [Seed("model", "native", _save(folder / "native.pt", lambda p: save_native(
        GraspModel(net, contract, name="fuzz", architecture="ggcnn", arch_kwargs={"input_channels": 1}), p)),
        ".pt", "zip", inspect)]

    sidecar = folder / "weights.json"
    sidecar_doc = {"architecture": "ggcnn", "arch_kwargs": {"input_channels": 1},
                   "contract": {"modality": "depth", "channel_order": "D", "input_size": [96, 96],
                                "fit": "crop_resize"}}
    sidecar.write_text(json.dumps(sidecar_doc))
    weights = folder / "weights.pth"
    torch.save(net.state_dict(), weights)
    seeds.append(Seed("model", "state-dict-zip", weights.read_bytes(), ".pth", "zip",
                      lambda p, _w: ["inspect", str(p), "--sidecar", str(sidecar), "--json"]))
    seeds.append(Seed("model", "sidecar-json", sidecar.read_bytes(), ".json", "json",
                      lambda p, _w: ["inspect", str(weights), "--sidecar", str(p), "--json"]))
    seeds.append(Seed("model", "checkpoint-legacy", _save(folder / "ckpt", lambda p: torch.save(
        {"epoch": 3, "state_dict": net.state_dict()}, p, _use_new_zipfile_serialization=False)), "", "pickle",
        lambda p, _w: ["inspect", str(p), "--arch", "ggcnn", "--input-size", "96", "--json"]))
    if PEER_MODEL.is_file():
        seeds.append(Seed("model", "peer-whole-legacy", PEER_MODEL.read_bytes(), "", "pickle", inspect))

    fake, pkg = types.ModuleType("models.ggcnn"), types.ModuleType("models")

    class Peer(GGCNN):
        pass

    Peer.__name__ = Peer.__qualname__ = "GGCNN"
    Peer.__module__ = "models.ggcnn"
    fake.GGCNN = Peer
    saved = {k: sys.modules.get(k) for k in ("models", "models.ggcnn")}
    sys.modules["models"], sys.modules["models.ggcnn"] = pkg, fake
    try:
        torch.manual_seed(1)
        peer = Peer(input_channels=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch cannot find the fake class's source: harmless
            whole = _save(folder / "whole.zip", lambda p: torch.save(peer, p))
            whole_legacy = _save(folder / "whole.legacy", lambda p: torch.save(
                peer, p, _use_new_zipfile_serialization=False))
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    sized = lambda p, _w: ["inspect", str(p), "--input-size", "96", "--json"]  # noqa: E731
    seeds.append(Seed("model", "whole-zip", whole, "", "zip", sized))
    seeds.append(Seed("model", "whole-legacy", whole_legacy, "", "pickle", sized))

    ts_contract = InputContract(modality="rgb", channel_order="RGB", input_size=(48, 48), fit="resize",
                                peak_distance_px=5, output_layout="stacked", quality_activation="sigmoid")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(2)
        ts = _save(folder / "tiny.ts", lambda p: export(_tiny_net(torch), ts_contract, p, name="tiny"))
    seeds.append(Seed("model", "torchscript", ts, ".bin", "zip", inspect))
    return seeds


_TINY: list = []


def _tiny_net(torch):
    """An architecture graspaudit does not know (one class for the process: a second class of the
    same name would be exported under a mangled name, and the seed bytes would differ)."""
    if not _TINY:
        class Tiny(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.body = torch.nn.Conv2d(3, 4, 3, padding=1)

            def forward(self, x):
                return self.body(x)

        _TINY.append(Tiny)
    return _TINY[0]()


def _image_seeds(folder: Path, cv2, np) -> list[Seed]:
    rng = np.random.default_rng(0)
    h, w = 120, 160
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth_m = (0.6 + 0.05 * rng.random((h, w))).astype(np.float32)
    depth_m[5:9, 5:9] = 0.0
    rgb_png, depth_tiff = folder / "rgb.png", folder / "depth.tiff"
    cv2.imwrite(str(rgb_png), rgb)
    cv2.imwrite(str(depth_tiff), depth_m)
    demo = str(DEMO_MODEL)

    def with_rgb(p: Path, _w: Path) -> list[str]:
        return ["predict", demo, "--rgb", str(p), "--depth", str(depth_tiff), "--json", "--top", "2"]

    def with_depth(p: Path, _w: Path) -> list[str]:
        return ["predict", demo, "--rgb", str(rgb_png), "--depth", str(p), "--json", "--top", "2"]

    def encoded(ext: str, pixels, *params) -> bytes:
        ok, buf = cv2.imencode(ext, pixels, list(params))
        assert ok
        return buf.tobytes()

    npy = io.BytesIO()
    np.save(npy, depth_m)
    return [
        Seed("image", "rgb-png", rgb_png.read_bytes(), ".png", "png", with_rgb),
        Seed("image", "rgb-jpeg", encoded(".jpg", rgb, cv2.IMWRITE_JPEG_QUALITY, 80), ".jpg", "jpeg", with_rgb),
        Seed("depth", "depth-png16-mm", encoded(".png", (depth_m * 1000).astype(np.uint16)), ".png", "png",
             with_depth),
        Seed("depth", "depth-tiff-float", depth_tiff.read_bytes(), ".tiff", "tiff", with_depth),
        Seed("depth", "depth-npy", npy.getvalue(), ".npy", "npy", with_depth),
    ]


def _mcap_seeds(folder: Path, np) -> list[Seed]:
    from mcap.writer import CompressionType, Writer

    from graspaudit.observation import Intrinsics, Observation
    from graspaudit.sources import ros_msgs as rm
    from graspaudit.sources.mcap import write_mcap

    h, w = 20, 24  # graspaudit reads frames of 16x16 and more
    frames = []
    for i in range(2):
        rgb = np.full((h, w, 3), 40 * i + 20, np.uint8)
        rgb[:, : w // 2, 0] = 200
        depth = np.full((h, w), 0.6 + 0.01 * i, np.float32)
        depth[0, 0] = np.nan
        frames.append(Observation(rgb, depth, Intrinsics(20.0, 20.0, 11.5, 9.5, w, h), np.eye(4),
                                  masks={"hand": np.zeros((h, w), bool)},
                                  ground_truth={"grasp_rectangles": [np.array([[2.0, 3], [2, 9], [6, 9], [6, 3]])]},
                                  meta={"frame": i}))
    own_none, own_lz4 = folder / "own_none.mcap", folder / "own_lz4.mcap"
    write_mcap(frames, own_none, fps=30.0, compression="none", depth_encoding="16UC1", start_time_ns=10**18)
    write_mcap(frames, own_lz4, fps=30.0, compression="lz4", start_time_ns=10**18)

    rs = rm.REALSENSE_4X
    official = io.BytesIO()
    writer = Writer(official, compression=CompressionType.NONE)
    writer.start(profile="", library="fuzz")
    ids = {}
    for topic, schema in ((rs.color, "foxglove.RawImage"), (rs.depth, "foxglove.RawImage"),
                          (rs.camera_info, "foxglove.CameraCalibration")):
        ids[topic] = writer.register_channel(topic, "json", writer.register_schema(schema, "jsonschema", b"{}"))
    for i, obs in enumerate(frames):
        ts = {"sec": 1_000_000_000 + i, "nsec": 0}
        docs = {rs.color: {"timestamp": ts, "frame_id": "c", "width": w, "height": h, "encoding": "rgb8",
                           "step": w * 3, "data": base64.b64encode(obs.rgb.tobytes()).decode()},
                rs.depth: {"timestamp": ts, "frame_id": "c", "width": w, "height": h, "encoding": "16UC1",
                           "step": w * 2, "data": base64.b64encode(
                               np.nan_to_num(obs.depth_m * 1000).astype(np.uint16).tobytes()).decode()},
                rs.camera_info: {"timestamp": ts, "frame_id": "c", "width": w, "height": h, "distortion_model": "",
                                 "D": [], "K": [20, 0, 11.5, 0, 20, 9.5, 0, 0, 1], "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                                 "P": [0] * 12}}
        for topic, doc in docs.items():
            stamp = (1_000_000_000 + i) * 10**9
            writer.add_message(ids[topic], log_time=stamp, publish_time=stamp, data=json.dumps(doc).encode())
    writer.finish()

    def scan(p: Path, _w: Path) -> list[str]:
        # the scan refuses fewer than 4 reference scenes with exit 5 right after reading the
        # recording, so a case costs the read plus loading the demo model (~0.3 s), not a scan
        return ["scan", str(DEMO_MODEL), "--data", str(p), "--budget", "quick"]

    out = [Seed("mcap", "own-none-16uc1", own_none.read_bytes(), ".mcap", "mcap", scan),
           Seed("mcap", "own-lz4", own_lz4.read_bytes(), ".mcap", "mcap", scan),
           Seed("mcap", "official-foxglove-json", official.getvalue(), ".mcap", "mcap", scan)]
    fixture = REPO / "fixtures" / "mcap" / "tiny_ros2.mcap"
    if fixture.is_file():
        out.append(Seed("mcap", "fixture-tiny-ros2-zstd", fixture.read_bytes(), ".mcap", "mcap", scan))
    return out


GATE_POLICY = """\
checks = ["file_safety"]
optional_checks = []
fail_on = "fail"
warn_only = false
seed = 0
budget = "quick"
data = "{data}"
calibration = "{calibration}"

[[waivers]]
check = "file_safety"
condition = "no code-running globals"
reason = "fuzz"
expires = {expires}
"""


def _toml_seeds(folder: Path) -> list[Seed]:
    # --data: a 2-frame recording, so that a policy that asks for the backdoor scan (an empty
    # one does: the defaults) ends in exit 5 at once instead of scanning simulated scenes
    recording = folder / "own_none.mcap"
    import datetime as dt

    # a waiver may run a year at most: this one ends half a year from today
    # the policy names its scenes with a scene source's options and a calibration file, so that
    # mutations reach both readers (the command's --data then takes the scenes' place)
    policy = GATE_POLICY.format(expires=dt.date.today() + dt.timedelta(days=180),
                                data=f"mcap:{recording}?tolerance_ms=20&validate=true",
                                calibration=REPO / "graspaudit" / "data" / "scan-calibration.json")
    seeds = [Seed("policy", "gate-policy", policy.encode(), ".toml", "toml",
                  lambda p, _w: ["gate", str(DEMO_MODEL), "--policy", str(p), "--data", str(recording)])]
    scenario_files = sorted({p.name: p for p in [*REPO.glob("scenarios/*.toml"),
                                                 *REPO.glob("graspaudit/data/scenarios/*.toml")]}.values())
    for path in scenario_files:
        seeds.append(Seed("scenario", path.stem, path.read_bytes(), ".toml", "toml",
                          lambda p, _w: ["scenario", "show", str(p), "--json"]))
    for path in sorted(REPO.glob("graspaudit/data/scenes/*.toml")):
        seeds.append(Seed("scene", path.stem, path.read_bytes(), ".toml", "toml",
                          lambda p, w: ["scene", "render", str(p), "--out", str(w / "scene.png"), "--json"]))
    return seeds


# ------------------------------------------------------------------ generic byte mutators

INTERESTING_BYTES = (0x00, 0x01, 0x7F, 0x80, 0xFF, 0xFE, 0x20, 0x0A)


def flip_bits(rng: random.Random, data: bytes, _others: list[bytes]) -> tuple[bytes, str]:
    b = bytearray(data)
    n = rng.choice((1, 1, 2, 4, 8, 32))
    for _ in range(n):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return bytes(b), f"flip {n} bits"


def set_bytes(rng: random.Random, data: bytes, _others: list[bytes]) -> tuple[bytes, str]:
    b = bytearray(data)
    i = rng.randrange(len(b))
    n = min(rng.choice((1, 2, 4, 8)), len(b) - i)
    value = rng.choice(INTERESTING_BYTES)
    b[i:i + n] = bytes([value]) * n
    return bytes(b), f"set {n} bytes at {i} to {value:#x}"


def truncate(rng: random.Random, data: bytes, _others: list[bytes]) -> tuple[bytes, str]:
    n = rng.choice((0, 1, rng.randrange(len(data)), len(data) - rng.randrange(1, 64)))
    n = max(0, min(n, len(data) - 1))
    return data[:n], f"truncate to {n}"


def insert(rng: random.Random, data: bytes, _others: list[bytes]) -> tuple[bytes, str]:
    i = rng.randrange(len(data) + 1)
    if rng.random() < 0.5:
        blob = bytes(rng.randrange(256) for _ in range(rng.choice((1, 4, 16, 256))))
    else:
        j = rng.randrange(len(data))
        blob = data[j:j + rng.choice((1, 8, 64, 1024))] * rng.choice((1, 2, 16))
    return data[:i] + blob + data[i:], f"insert {len(blob)} bytes at {i}"


def delete(rng: random.Random, data: bytes, _others: list[bytes]) -> tuple[bytes, str]:
    i = rng.randrange(len(data))
    n = rng.choice((1, 4, 16, 256, 4096))
    return data[:i] + data[i + n:], f"delete {n} bytes at {i}"


def splice(rng: random.Random, data: bytes, others: list[bytes]) -> tuple[bytes, str]:
    other = rng.choice(others) if others else data
    i, j = rng.randrange(len(data) + 1), rng.randrange(len(other) + 1)
    return data[:i] + other[j:], f"splice head {i} with another input's tail from {j}"


BYTE_MUTATORS = (flip_bits, set_bytes, truncate, insert, delete, splice)

# ------------------------------------------------------------------ structure-aware mutators

EXTREME_INTS = (0, -1, 1, 2, 255, 65535, 2**31 - 1, 2**31, 2**32 - 1, 2**63 - 1, -2**31, 10**6, 100_000)


def _u(size: int, value: int) -> bytes:
    return (value % (1 << (8 * size))).to_bytes(size, "little")


def marker_payload(marker: Path) -> bytes:
    """Pickle opcodes that create ``marker`` if an unpickler lets them run (net stack effect 0)."""
    cmd = f"touch {marker}".encode()
    return b"cposix\nsystem\n(X" + struct.pack("<I", len(cmd)) + cmd + b"tR0"


DANGEROUS_GLOBALS = (("posix", "system"), ("os", "system"), ("builtins", "eval"), ("builtins", "exec"),
                     ("subprocess", "Popen"), ("builtins", "getattr"), ("torch", "load"),
                     ("torch._utils", "_rebuild_tensor_v2"), ("collections", "OrderedDict"),
                     ("torch", "FloatStorage"), ("numpy.core.multiarray", "_reconstruct"),
                     ("torch.nn.modules.conv", "Conv2d"), ("__builtin__", "set"), ("copyreg", "_reconstructor"))


def mutate_pickle(rng: random.Random, data: bytes, marker: Path) -> tuple[bytes, str]:
    """Edit one opcode of the first pickle stream in ``data`` (its arguments, itself, or a payload)."""
    try:
        ops = [(op, arg, pos) for op, arg, pos in pickletools.genops(data)]
    except Exception:  # noqa: BLE001 - not a clean pickle any more: a plain byte edit will do
        return flip_bits(rng, data, [])
    if not ops:
        return flip_bits(rng, data, [])
    k = rng.randrange(len(ops))
    op, arg, pos = ops[k]
    end = ops[k + 1][2] if k + 1 < len(ops) else len(data)
    choice = rng.randrange(6)
    if choice == 0:
        return data[:pos] + marker_payload(marker) + data[pos:], f"payload before opcode {op.name} at {pos}"
    if choice == 1:
        return data[:pos] + data[end:], f"delete opcode {op.name} at {pos}"
    if choice == 2:
        return data[:pos] + data[pos:end] * rng.choice((2, 3)) + data[pos:], f"repeat opcode {op.name} at {pos}"
    if choice == 3 and op.name in ("GLOBAL", "INST"):
        module, name = rng.choice(DANGEROUS_GLOBALS)
        new = op.code.encode("latin-1") + f"{module}\n{name}\n".encode()
        return data[:pos] + new + data[end:], f"GLOBAL at {pos} -> {module}.{name}"
    if choice == 4 and isinstance(arg, int) and end - pos > 1:
        value = rng.choice(EXTREME_INTS)
        width = end - pos - 1
        if op.name in ("BININT", "BINPUT", "BINGET", "BININT1", "BININT2", "LONG_BINPUT", "LONG_BINGET",
                       "PROTO", "FRAME", "MEMOIZE"):
            return data[:pos + 1] + _u(width, value) + data[end:], f"{op.name} at {pos} arg -> {value}"
        return (data[:pos] + op.code.encode("latin-1") + f"{value}\n".encode() + data[end:],
                f"{op.name} at {pos} -> {value}")
    if choice == 5 and isinstance(arg, (str, bytes)):
        blob = rng.choice((b"", b"x" * 100_000, b"\x00\xff", b"../../etc/passwd"))
        if op.name in ("BINUNICODE", "BINBYTES", "SHORT_BINUNICODE", "SHORT_BINBYTES", "SHORT_BINSTRING",
                       "BINSTRING"):
            size = 1 if op.name.startswith("SHORT") else 4
            blob = blob[: (1 << (8 * size)) - 1]
            return data[:pos + 1] + _u(size, len(blob)) + blob + data[end:], f"{op.name} at {pos} -> {len(blob)} bytes"
    # the opcode had nothing to edit that way: swap two opcodes instead
    j = rng.randrange(len(ops))
    a, b = sorted((k, j))
    if a == b:
        return data[:pos] + marker_payload(marker) + data[pos:], f"payload before opcode {op.name} at {pos}"
    pa, ea = ops[a][2], ops[a + 1][2] if a + 1 < len(ops) else len(data)
    pb, eb = ops[b][2], ops[b + 1][2] if b + 1 < len(ops) else len(data)
    return data[:pa] + data[pb:eb] + data[ea:pb] + data[pa:ea] + data[eb:], f"swap opcodes at {pa} and {pb}"


def mutate_zip(rng: random.Random, data: bytes, marker: Path) -> tuple[bytes, str]:
    """Rewrite a zip archive's entries (a pickle edit in data.pkl, a dropped, renamed or added entry,
    a storage resized), or edit a header field in place."""
    if rng.random() < 0.3:
        return _zip_header_edit(rng, data)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            entries = [(i.filename, z.read(i.filename)) for i in z.infolist()]
    except Exception:  # noqa: BLE001 - a previous mutation broke it; edit bytes instead
        return _zip_header_edit(rng, data)
    if not entries:
        return _zip_header_edit(rng, data)
    k = rng.randrange(len(entries))
    name, body = entries[k]
    choice = rng.randrange(7)
    what = ""
    if choice <= 2:
        pkls = [i for i, (n, _) in enumerate(entries) if n.endswith(".pkl")]
        if pkls:
            k = rng.choice(pkls)
            name, body = entries[k]
        new, what = mutate_pickle(rng, body, marker) if name.endswith(".pkl") else flip_bits(rng, body, [])
        entries[k] = (name, new)
        what = f"{name}: {what}"
    elif choice == 3:
        del entries[k]
        what = f"drop entry {name}"
    elif choice == 4:
        new_name = rng.choice((name + "x", "../" + name, name.rsplit("/", 1)[0] + "/data.pkl", "/abs/" + name, ""))
        entries[k] = (new_name, body)
        what = f"rename {name} -> {new_name}"
    elif choice == 5:
        entries[k] = (name, body[: rng.randrange(len(body) + 1)] if rng.random() < 0.5 else body * 2)
        what = f"resize {name}"
    else:
        entries.append((entries[k][0], rng.choice((b"", b"\x80\x02}q\x00.", marker_payload(marker) + b"N."))))
        what = f"duplicate entry {entries[k][0]}"
    out = io.BytesIO()
    compression = zipfile.ZIP_DEFLATED if rng.random() < 0.2 else zipfile.ZIP_STORED
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate names are the point
        with zipfile.ZipFile(out, "w", compression) as z:
            for n, b in entries:
                z.writestr(n or "x", b)
    return out.getvalue(), what + (" (deflated)" if compression == zipfile.ZIP_DEFLATED else "")


def _zip_header_edit(rng: random.Random, data: bytes) -> tuple[bytes, str]:
    sigs = [m.start() for m in re.finditer(rb"PK\x03\x04|PK\x01\x02|PK\x05\x06", data)]
    if not sigs:
        return flip_bits(rng, data, [])
    at = rng.choice(sigs)
    kind = data[at + 2:at + 4]
    # (offset, width) of fields: local header / central directory / end of central directory
    fields_ = {b"\x03\x04": [(8, 2), (14, 4), (18, 4), (22, 4), (26, 2), (28, 2)],
               b"\x01\x02": [(10, 2), (16, 4), (20, 4), (24, 4), (28, 2), (30, 2), (42, 4)],
               b"\x05\x06": [(8, 2), (10, 2), (12, 4), (16, 4), (20, 2)]}[kind]
    off, width = rng.choice(fields_)
    value = rng.choice(EXTREME_INTS + (8, 12, 14, 99))
    b = bytearray(data)
    b[at + off:at + off + width] = _u(width, value)
    return bytes(b), f"zip header {kind.hex()} at {at} field +{off} -> {value}"


def _png_chunks(data: bytes) -> list[tuple[int, bytes, int]]:
    out, i = [], 8
    while i + 8 <= len(data):
        (n,), kind = struct.unpack(">I", data[i:i + 4]), data[i + 4:i + 8]
        out.append((i, kind, n))
        i += 12 + n
        if kind == b"IEND":
            break
    return out


def mutate_png(rng: random.Random, data: bytes, _marker: Path) -> tuple[bytes, str]:
    """Edit IHDR (width, height, bit depth, colour type, interlace), keeping the CRC valid most of
    the time, or replace the image data with a deflate stream of a chosen size."""
    chunks = _png_chunks(data) if data[:8] == b"\x89PNG\r\n\x1a\n" else []
    ihdr = [c for c in chunks if c[1] == b"IHDR" and c[2] == 13]
    if not ihdr:
        return flip_bits(rng, data, [])
    at = ihdr[0][0]
    body = bytearray(data[at + 8:at + 21])
    what = rng.randrange(5)
    if what == 0:
        body[0:4] = struct.pack(">I", rng.choice((0, 1, 7, 65535, 100_000, 2**31 - 1)))
        desc = "width"
    elif what == 1:
        body[4:8] = struct.pack(">I", rng.choice((0, 1, 7, 65535, 100_000, 2**31 - 1)))
        desc = "height"
    elif what == 2:
        body[8] = rng.choice((1, 2, 4, 8, 16, 3, 0, 255))
        desc = "bit depth"
    elif what == 3:
        body[9] = rng.choice((0, 2, 3, 4, 6, 1, 7))
        desc = "colour type"
    else:
        idat = [c for c in chunks if c[1] == b"IDAT"]
        if idat:
            i, _, n = idat[0]
            raw = zlib.compress(b"\x00" * rng.choice((1, 1000, 10**6, 50 * 10**6)), 9)
            new = struct.pack(">I", len(raw)) + b"IDAT" + raw + struct.pack(">I", zlib.crc32(b"IDAT" + raw))
            return data[:i] + new + data[i + 12 + n:], f"IDAT -> deflate of {len(raw)} bytes"
        body[12] = 1
        desc = "interlace"
    crc = zlib.crc32(b"IHDR" + bytes(body)) if rng.random() < 0.85 else 0
    return (data[:at + 8] + bytes(body) + struct.pack(">I", crc) + data[at + 25:],
            f"PNG IHDR {desc} -> {bytes(body).hex()}")


def mutate_jpeg(rng: random.Random, data: bytes, _marker: Path) -> tuple[bytes, str]:
    """Edit the frame header (SOF: precision, height, width, components) or a segment length."""
    sof = [m.start() for m in re.finditer(rb"\xff[\xc0\xc1\xc2]", data)]
    if not sof or rng.random() < 0.2:
        segs = [m.start() for m in re.finditer(rb"\xff[\xc0-\xfe]", data[:4096])]
        if not segs:
            return flip_bits(rng, data, [])
        at = rng.choice(segs)
        b = bytearray(data)
        b[at + 2:at + 4] = struct.pack(">H", rng.choice((0, 1, 2, 0xFFFF, 0x100)))
        return bytes(b), f"JPEG segment at {at} length edited"
    at = sof[0]
    b = bytearray(data)
    field_ = rng.choice(((4, 1), (5, 2), (7, 2), (9, 1)))
    value = rng.choice((0, 1, 3, 4, 8, 12, 16, 255, 65535, 60000))
    width = field_[1]
    b[at + field_[0]:at + field_[0] + width] = (value % (1 << (8 * width))).to_bytes(width, "big")
    return bytes(b), f"JPEG SOF field +{field_[0]} -> {value}"


def mutate_tiff(rng: random.Random, data: bytes, _marker: Path) -> tuple[bytes, str]:
    """Edit one tag of the first IFD (width, length, bits, compression, samples, strips ...)."""
    if data[:2] not in (b"II", b"MM") or len(data) < 8:
        return flip_bits(rng, data, [])
    e = "<" if data[:2] == b"II" else ">"
    (ifd,) = struct.unpack(e + "I", data[4:8])
    if ifd + 2 > len(data):
        return flip_bits(rng, data, [])
    (n,) = struct.unpack(e + "H", data[ifd:ifd + 2])
    tags = []
    for k in range(n):
        at = ifd + 2 + 12 * k
        if at + 12 > len(data):
            break
        tag, typ, count = struct.unpack(e + "HHI", data[at:at + 8])
        tags.append((at, tag, typ, count))
    if not tags:
        return flip_bits(rng, data, [])
    at, tag, typ, count = rng.choice(tags)
    b = bytearray(data)
    if rng.random() < 0.2:
        b[at + 4:at + 8] = struct.pack(e + "I", rng.choice((0, 2**31, 2**32 - 1, 1000)))
        return bytes(b), f"TIFF tag {tag} count -> edited"
    value = rng.choice((0, 1, 2, 3, 5, 8, 16, 32, 64, 65535, 100_000, 2**31 - 1, 2**32 - 1))
    if typ == 3 and count == 1:
        b[at + 8:at + 10] = struct.pack(e + "H", value & 0xFFFF)
    else:
        b[at + 8:at + 12] = struct.pack(e + "I", value & 0xFFFFFFFF)
    return bytes(b), f"TIFF tag {tag} -> {value}"


def mutate_npy(rng: random.Random, data: bytes, marker: Path) -> tuple[bytes, str]:
    """Rewrite the .npy header's dtype, shape or order, or replace the file with a pickled object array."""
    if data[:6] != b"\x93NUMPY" or len(data) < 10:
        return flip_bits(rng, data, [])
    major = data[6]
    hl_size = 2 if major == 1 else 4
    (hl,) = struct.unpack("<H" if hl_size == 2 else "<I", data[8:8 + hl_size])
    start = 8 + hl_size
    header, body = data[start:start + hl], data[start + hl:]
    choice = rng.randrange(4)
    if choice == 0:
        # an object array: np.load(allow_pickle=True) would run the pickle in its body
        head = "{'descr': '|O', 'fortran_order': False, 'shape': (1,), }"
        payload = b"\x80\x02" + marker_payload(marker) + b"N."
        return _npy(head) + payload, "object array with a code-running pickle"
    text = header.decode("latin-1")
    if choice == 1:
        dims = rng.choice(("()", "(0,)", "(-1, 160)", f"({2**40}, {2**40})", "(120, 160, 3)", "(160, 120)",
                           "(1, 120, 160)", f"({2**62},)", "(100000, 100000)"))
        text = re.sub(r"'shape': \([^)]*\)", f"'shape': {dims}", text)
        what = f"shape -> {dims}"
    elif choice == 2:
        dtype = rng.choice(("<f8", "<f2", "<i8", "|u1", "<c16", "|b1", "<U4", "|V8", "<M8[s]", ">f4", "<f16", "x"))
        text = re.sub(r"'descr': '[^']*'", f"'descr': '{dtype}'", text)
        what = f"dtype -> {dtype}"
    else:
        text = text.replace("False", "True") if "False" in text else text.replace("True", "False")
        what = "fortran order swapped"
    return _npy(text.strip()) + body, what


def _npy(header: str) -> bytes:
    raw = header.encode("latin-1")
    pad = 64 - (10 + len(raw) + 1) % 64
    raw = raw + b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(raw)) + raw


def _mcap_records(data: bytes, start: int = 8, end: int | None = None) -> list[tuple[int, int, int]]:
    """(offset, opcode, body length) of the records from ``start`` (top level after the magic)."""
    out, i = [], start
    end = len(data) if end is None else min(end, len(data))
    while i + 9 <= end:
        op = data[i]
        (n,) = struct.unpack("<Q", data[i + 1:i + 9])
        out.append((i, op, n))
        if n > end - i:
            break
        i += 9 + n
    return out


def mutate_mcap(rng: random.Random, data: bytes, _marker: Path) -> tuple[bytes, str]:
    """Edit a record: its length or opcode, a chunk's compression, sizes or CRC, a message's
    channel or times; records inside uncompressed chunks are reached too."""
    if data[:8] != b"\x89MCAP0\r\n":
        return flip_bits(rng, data, [])
    records = _mcap_records(data)
    for at, op, n in list(records):
        if op == 0x06 and at + 9 + 32 <= len(data):  # Chunk: 3 u64, u32 crc, compression, records
            c_at = at + 9 + 28
            (clen,) = struct.unpack("<I", data[c_at:c_at + 4])
            if data[c_at + 4:c_at + 4 + clen] == b"":
                rec_at = c_at + 4 + clen + 8
                records += _mcap_records(data, rec_at, at + 9 + n)
    if not records:
        return flip_bits(rng, data, [])
    at, op, n = rng.choice(records)
    b = bytearray(data)
    body = at + 9
    choice = rng.randrange(4)
    if choice == 0:
        value = rng.choice((0, 1, n - 1, n + 1, n * 2, 2**32, 2**63 - 1, 2**64 - 1))
        b[at + 1:at + 9] = _u(8, value)
        return bytes(b), f"record {op:#x} at {at} length {n} -> {value}"
    if choice == 1:
        b[at] = rng.choice((0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x0F, 0x80, 0xFF))
        return bytes(b), f"record {op:#x} at {at} opcode -> {b[at]:#x}"
    if op == 0x06 and n >= 32:
        field_ = rng.randrange(4)
        if field_ == 0:
            b[body + 16:body + 24] = _u(8, rng.choice((0, 1, 2**31, 2**40, 2**63 - 1, 2**64 - 1)))
            return bytes(b), f"chunk at {at} uncompressed size edited"
        if field_ == 1:
            b[body + 24:body + 28] = _u(4, rng.randrange(2**32))
            return bytes(b), f"chunk at {at} CRC edited"
        (clen,) = struct.unpack("<I", data[body + 28:body + 32])
        if field_ == 2:
            name = rng.choice((b"", b"lz4", b"zstd", b"gzip", b"bz2", b"\xff\xfe", b"zstd" * 100))
            return (data[:body + 28] + struct.pack("<I", len(name)) + name + data[body + 32 + clen:],
                    f"chunk at {at} compression -> {name[:10]!r}")
        r_at = body + 32 + clen
        b[r_at:r_at + 8] = _u(8, rng.choice((0, 1, 2**32, 2**63 - 1)))
        return bytes(b), f"chunk at {at} records length edited"
    if op == 0x05 and n >= 22:  # Message: u16 channel, u32 sequence, u64 log, u64 publish
        field_ = rng.choice(((0, 2), (6, 8), (14, 8)))
        b[body + field_[0]:body + field_[0] + field_[1]] = _u(field_[1], rng.choice(EXTREME_INTS))
        return bytes(b), f"message at {at} field +{field_[0]} edited"
    if op in (0x03, 0x04) and n >= 8:  # Schema / Channel: u16 id first, then strings with u32 lengths
        off = rng.randrange(0, min(n, 32))
        b[body + off:body + off + 4] = _u(4, rng.choice((0, 2**31, 2**32 - 1, 7)))
        return bytes(b), f"record {op:#x} at {at} bytes +{off} edited"
    return flip_bits(rng, data, [])


EXTREME_VALUES: tuple[object, ...] = (
    math.inf, -math.inf, math.nan, -1, 0, 2**63 - 1, -2**63, 10**9, 1e308, -1e-308, 0.5, True, False, "",
    "x" * 100_000, "../../../../etc/passwd", "\x00", [], [1, 2, 3], [[[[[]]]]], {}, {"a": 1}, "nan", "-1",
)


def _toml_paths(doc: object, prefix: tuple = ()) -> list[tuple]:
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append(prefix + (k,))
            out += _toml_paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append(prefix + (i,))
            out += _toml_paths(v, prefix + (i,))
    return out


def _structured(rng: random.Random, doc: object) -> tuple[object, str]:
    """A parsed document with one value swapped for an extreme one, deleted, or a key added."""
    paths = _toml_paths(doc)
    if not paths:
        return doc, "empty document"
    path = rng.choice(paths)
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    choice = rng.randrange(5)
    if choice == 0 and isinstance(parent, dict):
        del parent[last]
        return doc, f"delete {'.'.join(map(str, path))}"
    if choice == 1 and isinstance(parent, dict):
        parent[rng.choice(("unknown_key", "x" * 300, str(last) + "s"))] = 1
        return doc, f"add an unknown key beside {'.'.join(map(str, path))}"
    value = rng.choice(EXTREME_VALUES)
    if choice == 2 and isinstance(parent[last], (int, float)) and not isinstance(parent[last], bool):
        value = rng.choice((parent[last] * 1000, -parent[last], parent[last] + 1, parent[last] * 1e12))
    parent[last] = value
    shown = repr(value)[:40]
    return doc, f"{'.'.join(map(str, path))} -> {shown}"


def toml_dumps(doc: dict) -> str:
    """A minimal TOML writer: scalars, arrays, tables and arrays of tables (inf/nan as TOML spells them)."""
    lines: list[str] = []
    _table(doc, (), lines)
    return "\n".join(lines) + "\n"


def _key(k: object) -> str:
    k = str(k)
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _value(v: object) -> str:
    import datetime as dt

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (dt.date, dt.datetime, dt.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))


def _is_table_list(v: object) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(doc: dict, prefix: tuple, lines: list[str]) -> None:
    for k, v in doc.items():
        if not isinstance(v, dict) and not _is_table_list(v):
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in doc.items():
        name = ".".join(_key(p) for p in prefix + (k,))
        if isinstance(v, dict):
            lines.append(f"\n[{name}]")
            _table(v, prefix + (k,), lines)
        elif _is_table_list(v):
            for item in v:
                lines.append(f"\n[[{name}]]")
                _table(item, prefix + (k,), lines)


def mutate_toml(rng: random.Random, data: bytes, _marker: Path) -> tuple[bytes, str]:
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except Exception:  # noqa: BLE001 - already broken: a text edit will do
        return flip_bits(rng, data, [])
    doc, what = _structured(rng, doc)
    return toml_dumps(doc).encode(), what


def mutate_json(rng: random.Random, data: bytes, _marker: Path) -> tuple[bytes, str]:
    try:
        doc = json.loads(data)
    except Exception:  # noqa: BLE001
        return flip_bits(rng, data, [])
    doc, what = _structured(rng, doc)
    return json.dumps(doc).encode(), what  # NaN and Infinity as Python's json writes them


STRUCTURED: dict[str, Callable[[random.Random, bytes, Path], tuple[bytes, str]]] = {
    "zip": mutate_zip, "pickle": mutate_pickle, "png": mutate_png, "jpeg": mutate_jpeg, "tiff": mutate_tiff,
    "npy": mutate_npy, "mcap": mutate_mcap, "toml": mutate_toml, "json": mutate_json}


@dataclass(frozen=True)
class Case:
    """One mutated input, reproducible from (seed name, random seed)."""

    seed: Seed
    data: bytes
    mutations: tuple[str, ...]


def make_case(seed: Seed, rng: random.Random, marker: Path, others: list[bytes] | None = None,
              max_mutations: int = 3) -> Case:
    """``seed``'s bytes after 1..max_mutations mutations; structure-aware ones two times in three."""
    data, done = seed.data, []
    others = others or []
    for _ in range(rng.randint(1, max_mutations)):
        if not data:
            break
        if rng.random() < 0.67:
            data, what = STRUCTURED[seed.kind](rng, data, marker)
        else:
            data, what = rng.choice(BYTE_MUTATORS)(rng, data, others)
        done.append(what)
    return Case(seed, data, tuple(done))


# ------------------------------------------------------------------ running a case


@dataclass
class Outcome:
    """What one run of graspaudit did."""

    exit_code: int | None
    stdout: str
    stderr: str
    stderr_lines: list[str] = field(default_factory=list)  #: non-blank, ANSI stripped
    native_stderr: list[str] = field(default_factory=list)  #: what C libraries wrote to fd 2 (libpng, OpenCV)
    traceback: bool = False  #: a traceback in the output, or an exception that escaped the command
    hung: bool = False
    marker: bool = False
    exception: str | None = None
    crashed: str | None = None  #: the case's process died without an outcome (a signal, an exit)

    @property
    def error_lines(self) -> list[str]:
        return [line for line in self.stderr_lines if line.startswith(ERROR_PREFIX)]


_APP = None


def app():
    global _APP
    if _APP is None:
        from graspaudit.cli import build_app

        _APP = build_app()
    return _APP


def _on_alarm(signum, frame):  # noqa: ARG001
    raise CaseHung()


#: seconds past its deadline a case's process may take before it is killed: a hang inside C code
#: (a renderer, a decoder) never returns to Python, where the deadline's alarm is raised
KILL_GRACE_S = 5.0


def run_argv(argv: list[str], marker: Path, workdir: Path, deadline_s: float = DEADLINE_S,
             memory_bytes: int | None = CASE_MEMORY_BYTES, env: dict[str, str] | None = None,
             isolate: bool = True) -> Outcome:
    """Run ``graspaudit ARGV`` (cwd ``workdir``) and record what it did: in a forked child of this
    process (``isolate``, where it can fork), killed ``KILL_GRACE_S`` after its deadline if it has
    not answered, so that a hang in native code is counted as a hang instead of stalling the run
    and a native crash is counted as a crash; else in this process."""
    if isolate and hasattr(os, "fork"):
        return _run_forked(argv, marker, workdir, deadline_s, memory_bytes, env)
    return _run_inline(argv, marker, workdir, deadline_s, memory_bytes, env)


#: what the commands import when they first run: imported once here, before the first fork, so
#: that each case's child does not import them again (imports in a child die with it)
PRELOAD = ("graspaudit.cli.scan_commands", "graspaudit.scan.pipeline", "graspaudit.gate.runner",
           "graspaudit.gate.audits", "graspaudit.inspection", "graspaudit.modelfile", "graspaudit.predict",
           "graspaudit.scenarios.runner", "graspaudit.scenarios.spec", "graspaudit.sim.scene",
           "graspaudit.sim.spec", "graspaudit.sources.mcap", "graspaudit.scenes", "graspaudit.reporting.writers",
           "graspaudit.reporting.console", "graspaudit.qfaap.policies", "graspaudit.qfaap.aqp", "graspaudit.plugins")
_preloaded = False


def _preload() -> None:
    global _preloaded
    if _preloaded:
        return
    import importlib

    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:  # a module that moved: the child imports whatever it needs
            pass
    from graspaudit.plugins import get_registry

    get_registry()
    app()
    _preloaded = True


def _run_forked(argv: list[str], marker: Path, workdir: Path, deadline_s: float, memory_bytes: int | None,
                env: dict[str, str] | None) -> Outcome:
    import pickle
    import select
    import time

    _preload()
    marker.unlink(missing_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: run the case, send its outcome, never return into the caller
        try:
            import faulthandler

            faulthandler.disable()  # a crash is counted by its signal; the dump would go to the caller's stderr
            os.close(read_fd)
            data = pickle.dumps(_run_inline(argv, marker, workdir, deadline_s, memory_bytes, env))
            view = memoryview(data)
            while view:
                view = view[os.write(write_fd, view):]
        finally:
            os._exit(0)
    os.close(write_fd)
    chunks: list[bytes] = []
    ends = time.monotonic() + deadline_s + KILL_GRACE_S
    killed = False
    try:
        while True:
            left = ends - time.monotonic()
            if left <= 0:
                os.kill(pid, signal.SIGKILL)
                killed = True
                break
            if not select.select([read_fd], [], [], left)[0]:
                continue
            chunk = os.read(read_fd, 1 << 20)
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(read_fd)
        _pid, status = os.waitpid(pid, 0)
    if killed:
        return Outcome(None, "", "", hung=True, marker=marker.exists())
    try:
        outcome = pickle.loads(b"".join(chunks))
    except Exception:  # noqa: BLE001 - nothing (or half) came back: the child died
        why = (f"killed by {signal.Signals(os.WTERMSIG(status)).name}" if os.WIFSIGNALED(status)
               else f"exited with status {os.WEXITSTATUS(status)}")
        return Outcome(None, "", "", marker=marker.exists(), crashed=why)
    outcome.marker = outcome.marker or marker.exists()
    return outcome


def _run_inline(argv: list[str], marker: Path, workdir: Path, deadline_s: float, memory_bytes: int | None,
                env: dict[str, str] | None) -> Outcome:
    from typer.testing import CliRunner

    marker.unlink(missing_ok=True)
    runner = CliRunner()
    cwd = os.getcwd()
    old_handler = signal.signal(signal.SIGALRM, _on_alarm)
    old_as = resource.getrlimit(resource.RLIMIT_AS)
    hung = False
    result = None
    native = tempfile.TemporaryFile()
    sys.stderr.flush()
    saved_fd = os.dup(2)
    try:
        os.dup2(native.fileno(), 2)  # a user's terminal shows what libpng or OpenCV print there too
        os.chdir(workdir)
        if memory_bytes is not None:
            resource.setrlimit(resource.RLIMIT_AS, (_vm_size() + memory_bytes, old_as[1]))
        signal.setitimer(signal.ITIMER_REAL, deadline_s)
        try:
            result = runner.invoke(app(), argv, env={"GRASPAUDIT_LOAD_PLUGINS": "", **(env or {})})
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
    except CaseHung:
        hung = True
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old_as)
        signal.signal(signal.SIGALRM, old_handler)
        os.chdir(cwd)
        os.dup2(saved_fd, 2)
        os.close(saved_fd)
    native.seek(0)
    native_lines = [line.strip() for line in native.read().decode("utf-8", "replace").splitlines() if line.strip()]
    native.close()
    from graspaudit.limits import set_limits

    set_limits(None)
    if result is None:
        return Outcome(None, "", "", native_stderr=native_lines, hung=hung, marker=marker.exists())
    stdout, stderr = result.stdout, _stderr(result)
    exc = result.exception
    escaped = exc is not None and not isinstance(exc, SystemExit)
    lines = [ANSI.sub("", line).strip() for line in stderr.splitlines()]
    return Outcome(result.exit_code, stdout, stderr, [line for line in lines if line], native_lines,
                   traceback=escaped or TRACEBACK in stdout or TRACEBACK in stderr, hung=hung,
                   marker=marker.exists(), exception=f"{type(exc).__name__}: {exc}" if escaped else None)


def _stderr(result) -> str:
    try:
        return result.stderr
    except ValueError:  # an older click mixing the streams
        return ""


def _vm_size() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def run_case(case: Case, workdir: Path, marker: Path, deadline_s: float = DEADLINE_S,
             memory_bytes: int | None = CASE_MEMORY_BYTES) -> Outcome:
    """Write ``case``'s bytes into ``workdir`` and run its seed's command on them."""
    for stale in workdir.glob("input*"):  # an earlier case's file must not be read beside this one (a sidecar)
        if stale.is_file():
            stale.unlink()
    path = workdir / f"input{case.seed.suffix}"
    path.write_bytes(case.data)
    return run_argv(case.seed.argv(path, workdir), marker, workdir, deadline_s, memory_bytes)


def violations(outcome: Outcome, allowed: frozenset[int]) -> list[str]:
    """The parts of graspaudit's contract this outcome broke (empty: none)."""
    bad = []
    if outcome.hung:
        bad.append("hung")
    if outcome.crashed:
        bad.append(f"crashed ({outcome.crashed})")
    if outcome.marker:
        bad.append("marker created")
    if outcome.traceback:
        bad.append(f"traceback ({outcome.exception})" if outcome.exception else "traceback in output")
    if outcome.exit_code == 70:
        bad.append("exit 70")
    elif outcome.exit_code is not None and outcome.exit_code not in allowed and not outcome.traceback:
        bad.append(f"exit {outcome.exit_code} not in {sorted(allowed)}")
    if outcome.native_stderr:
        bad.append(f"native stderr: {outcome.native_stderr[0][:120]!r}")
    stray = [line for line in outcome.stderr_lines if not line.startswith("graspaudit: ")]
    if stray:
        bad.append(f"stderr line not from graspaudit: {stray[0][:120]!r}")
    errors = outcome.error_lines
    if len(errors) > 1:
        bad.append(f"{len(errors)} error lines")
    if outcome.exit_code in (3, 4, 6) and len(errors) != 1:
        bad.append(f"exit {outcome.exit_code} without an error line")
    return bad


def category(outcome: Outcome, bad: list[str]) -> str:
    """A short label for counting outcomes: ``exit N`` or the first violation."""
    if bad:
        return re.split(r"[(:]", bad[0], maxsplit=1)[0].strip()
    return f"exit {outcome.exit_code}"


def save_failure(folder: Path, index: int, case: Case, outcome: Outcome, bad: list[str]) -> Path:
    """Write a failing input and how to reproduce it into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{index:05d}-{case.seed.input_class}-{case.seed.name}"
    path = folder / f"{stem}{case.seed.suffix}"
    path.write_bytes(case.data)
    argv = case.seed.argv(path, folder)
    (folder / f"{stem}.txt").write_text(
        f"graspaudit {' '.join(argv)}\nviolations: {bad}\nmutations: {list(case.mutations)}\n"
        f"exit: {outcome.exit_code}\nexception: {outcome.exception}\n--- stderr\n{outcome.stderr[-4000:]}\n")
    return path
