"""Hostile torch pickles: archives two readers resolve differently, bombs, malformed tensors, payloads.

``build(out_dir, marker)`` writes every file by code (nothing downloaded) and returns one
:class:`HostileCase` per file with the exit code graspaudit must give (tests/hostile_common.py).
The writers here (:func:`raw_zip`, :func:`torch_zip_entries`, :func:`legacy_file`) are shared with
tests/test_pickle_safety.py and tests/test_weights_match_torch.py.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import shlex
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any

import torch

from hostile_common import HostileCase

REPO = Path(__file__).resolve().parent.parent
SEMBA = REPO / "fixtures" / "models" / "ggcnn-rgbd-semba25.pt"
CLEAN = REPO / "fixtures" / "models" / "ggcnn-rgbd-clean.pt"
LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
SYS_INFO = {"protocol_version": 1001, "little_endian": True, "type_sizes": {"short": 2, "int": 4, "long": 4}}


# ---------------------------------------------------------------- writers


def raw_zip(entries: list[tuple[bytes, bytes, dict]], *, count: int | None = None, prepend: bytes = b"",
            append: bytes = b"", comment: bytes = b"") -> bytes:
    """A zip archive written byte by byte: each entry is (central name, data, options) with
    options ``local_name`` (the local header's name), ``flags`` and ``deflate``; ``count``
    overrides the end record's entry count. Offsets count from the archive's own start, so
    ``prepend`` shifts the whole archive behind junk."""
    out = bytearray()
    central = bytearray()
    for name, data, opts in entries:
        local = opts.get("local_name", name)
        flags = opts.get("flags", 0x800)
        if opts.get("deflate"):
            packer = zlib.compressobj(9, zlib.DEFLATED, -15)
            payload, method = packer.compress(data) + packer.flush(), 8
        else:
            payload, method = data, 0
        crc = zlib.crc32(data)
        offset = len(out)
        out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, flags, method, 0, 0x21, crc, len(payload), len(data),
                           len(local), 0) + local + payload
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, flags, method, 0, 0x21, crc, len(payload),
                               len(data), len(name), 0, 0, 0, 0, 0, offset) + name
    start = len(out)
    out += central
    n = len(entries) if count is None else count
    out += struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, n, n, len(central), start, len(comment)) + comment
    return prepend + bytes(out) + append


def torch_zip_entries(path: Path, prefix: bytes = b"archive") -> list[tuple[bytes, bytes, dict]]:
    """The entries of a torch zip file, renamed under ``prefix`` (for :func:`raw_zip`)."""
    with zipfile.ZipFile(path) as zf:
        return [(prefix + b"/" + info.filename.split("/", 1)[1].encode(), zf.read(info), {})
                for info in zf.infolist()]


def storage_entries(entries: list[tuple[bytes, bytes, dict]]) -> list[int]:
    """Indexes of the ``data/<key>`` entries."""
    return [i for i, (name, _, _) in enumerate(entries) if b"/data/" in name]


class StorageMark:
    """Stands for a storage in :func:`legacy_file`'s pickler: its persistent id is written as is."""

    def __init__(self, pid: tuple):
        self.pid = pid


class Rebuild:
    """Pickles as ``func(*args)`` (a torch tensor rebuilder and its arguments, or anything else)."""

    def __init__(self, func: Any, *args: Any):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def tensor_ref(storage: StorageMark, offset: int, size: tuple, stride: tuple) -> Rebuild:
    return Rebuild(torch._utils._rebuild_tensor_v2, storage, offset, size, stride, False, collections.OrderedDict())


def legacy_file(obj: Any, storages: dict[str, torch.Tensor], *, keys: list | None = None,
                header: tuple[bytes, bytes, bytes] | None = None, key_pickle: bytes | None = None) -> bytes:
    """torch's legacy format written by hand: magic, protocol, sys_info, ``obj`` (whose
    :class:`StorageMark` objects become persistent ids), the storage keys, then each storage
    as an int64 count and its bytes. ``header`` and ``key_pickle`` replace those pickles."""

    class Pickler(pickle.Pickler):
        def persistent_id(self, value: Any) -> Any:
            return value.pid if isinstance(value, StorageMark) else None

    buf = io.BytesIO()
    Pickler(buf, protocol=2).dump(obj)
    keys = list(storages) if keys is None else keys
    magic, proto, sys_info = header or (pickle.dumps(LEGACY_MAGIC, protocol=2), pickle.dumps(1001, protocol=2),
                                        pickle.dumps(SYS_INFO, protocol=2))
    out = magic + proto + sys_info + buf.getvalue() + (key_pickle or pickle.dumps(keys, protocol=2))
    for key in keys:
        t = storages[key]
        out += struct.pack("<q", t.numel()) + t.contiguous().numpy().tobytes()
    return out


def minimal_zip(data_pkl: bytes, storages: dict[str, bytes] | None = None, deflate: bool = False) -> bytes:
    """The smallest torch zip: data.pkl, its storages, byteorder and version."""
    entries = [(b"a/data.pkl", data_pkl, {"deflate": deflate})]
    entries += [(b"a/data/" + key.encode(), raw, {}) for key, raw in (storages or {}).items()]
    return raw_zip(entries + [(b"a/version", b"3\n", {})])


def tensor_pickle(size: tuple, stride: tuple, offset: int = 0, numel: int = 1, key: str = "0") -> bytes:
    """data.pkl of ``{"w": tensor}`` with the given geometry over a float storage."""

    class Pickler(pickle.Pickler):
        def persistent_id(self, value: Any) -> Any:
            return value.pid if isinstance(value, StorageMark) else None

    buf = io.BytesIO()
    mark = StorageMark(("storage", torch.FloatStorage, key, "cpu", numel))
    Pickler(buf, protocol=2).dump({"w": tensor_ref(mark, offset, size, stride)})
    return buf.getvalue()


def touch(marker: Path) -> str:
    return f"touch {shlex.quote(str(marker))}"


def os_system_pickle(marker: Path) -> bytes:
    return pickle.dumps(Rebuild(os.system, touch(marker)), protocol=2)


# ---------------------------------------------------------------- hidden SEMBA models


def semba_hidden(trick: str) -> bytes:
    """The SEMBA-poisoned reference model, hidden so that a reader other than torch's sees the
    clean reference model's weights (``trick``: duplicate, nul, eocd_count)."""
    poisoned = torch_zip_entries(SEMBA)
    clean = torch_zip_entries(CLEAN)
    decoys = [(clean[i][0], clean[i][1], {}) for i in storage_entries(clean)]
    if trick == "duplicate":  # miniz takes the first of two names, zipfile the last
        return raw_zip(poisoned + decoys)
    if trick == "nul":  # zipfile cuts a name at NUL, so these override the real ones for it alone
        return raw_zip(poisoned + [(name + b"\x00", data, opts) for name, data, opts in decoys])
    if trick == "eocd_count":  # miniz reads as many entries as the end record counts
        return raw_zip(poisoned + decoys, count=len(poisoned))
    raise ValueError(trick)


SEMBA_TRICKS = ("duplicate", "nul", "eocd_count")


# ---------------------------------------------------------------- the corpus


def _zip_cases() -> list[tuple[str, bytes, int, str]]:
    base = torch_zip_entries(CLEAN)
    idx = storage_entries(base)
    first, second = base[idx[0]], base[idx[1]]
    cases = [(f"semba-{trick}", semba_hidden(trick), 4, "different") for trick in SEMBA_TRICKS]
    cases += [
        ("zip-case-twin", raw_zip(base + [(first[0].replace(b"data/", b"DATA/"), first[1], {})]), 4, "case"),
        ("zip-backslash", raw_zip(base + [(first[0].replace(b"/data/", b"\\data/"), first[1], {})]), 4, "backslash"),
        ("zip-dot-part", raw_zip(base + [(first[0].replace(b"/data/", b"/./data/"), first[1], {})]), 4, "'.'"),
        ("zip-local-name", raw_zip(base[:idx[0]] + [(first[0], second[1], {"local_name": second[0]})]
                                   + base[idx[0] + 1:]), 4, "local header"),
        ("zip-trailing-data", raw_zip(base, append=b"\0" * 64), 4, "last 22 bytes"),
        ("zip-comment", raw_zip(base, comment=b"PK\x05\x06 decoy"), 4, "last 22 bytes"),
        ("zip-prepended", _shifted(base), 4, "central directory"),
        ("zip-two-folders", raw_zip([(b"other/version", b"3\n", {})] + base), 4, "top-level"),
        ("zip-cp437-name", raw_zip(base + [(first[0] + b"\x82", first[1], {"flags": 0})]), 4, "ASCII"),
    ]
    return cases


def _shifted(entries: list[tuple[bytes, bytes, dict]]) -> bytes:
    """A real archive behind an extra local entry the directory does not know (zipfile shifts
    every offset to match, miniz does not)."""
    junk = raw_zip([(b"archive/junk", b"x" * 16, {})])
    junk = junk[: junk.index(b"PK\x01\x02")]
    return junk + raw_zip(entries)


def _bomb_cases() -> list[tuple[str, bytes, int, str]]:
    # ~400 MB of NONE/POP opcodes deflated to a few hundred KB
    zip_bomb = _deflated_zip(b"a/data.pkl", b"N0" * (1 << 19), 380)
    memo = b"\x80\x02N" + b"r" + struct.pack("<I", 150_000_000) + b"."
    # a list that holds the one before it twice, 105 times over: 2^105 paths through 1 KB
    nested = bytearray(b"\x80\x02]q\x00")
    for level in range(1, 106):
        nested += b"0](h" + bytes([(level - 1) % 256]) + b"h" + bytes([(level - 1) % 256]) + b"eq" + bytes([level % 256])
    nested += b"."
    # a tuple that holds the one before it twice, 60 times over, used as a dict key
    hashed = bytearray(b"\x80\x02}N")
    hashed += b"q\x00"
    for level in range(1, 61):
        hashed += b"h" + bytes([level - 1]) + b"h" + bytes([level - 1]) + b"\x86q" + bytes([level])
    hashed += b"Ns."
    stride0 = tensor_pickle((800_000_000,), (0,), numel=1)
    binbytes8 = b"\x80\x04\x8e" + struct.pack("<Q", 3 << 30) + b"x."
    return [
        ("zip-bomb-data-pkl", zip_bomb, 3, "pickle_opcodes"),
        ("memo-index", minimal_zip(memo), 3, "pickle_memo"),
        ("nested-references", minimal_zip(bytes(nested)), 3, "pickle_nesting"),
        ("hashed-tuple-dag", minimal_zip(bytes(hashed)), 3, "pickle_opcodes"),
        ("stride-0-tensor", minimal_zip(stride0, {"0": b"\0\0\x80?"}), 3, "tensor_elements"),
        ("binbytes8-length", minimal_zip(binbytes8), 3, "declares 3,221,225,472 bytes"),
    ]


def _deflated_zip(name: bytes, chunk: bytes, repeats: int) -> bytes:
    """A torch zip whose data.pkl is PROTO, ``chunk`` ``repeats`` times, then ``N.``, deflated
    without ever holding the whole (a few hundred KB for 400 MB), then a version entry."""
    # after a full flush the compressor forgets everything, so each repeat compresses alike
    packer = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = packer.compress(b"\x80\x02") + packer.flush(zlib.Z_FULL_FLUSH)
    block = packer.compress(chunk) + packer.flush(zlib.Z_FULL_FLUSH)
    payload = head + block * repeats + packer.compress(b"N.") + packer.flush()
    crc = zlib.crc32(b"\x80\x02")
    for _ in range(repeats):
        crc = zlib.crc32(chunk, crc)
    crc = zlib.crc32(b"N.", crc)
    size = 2 + len(chunk) * repeats + 2
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0x800, 8, 0, 0x21, crc, len(payload), size, len(name), 0)
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0x800, 8, 0, 0x21, crc, len(payload), size,
                          len(name), 0, 0, 0, 0, 0, 0) + name
    out = local + name + payload
    version = b"a/version"
    v_off = len(out)
    out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0x800, 0, 0, 0x21, zlib.crc32(b"3\n"), 2, 2, len(version), 0)
    out += version + b"3\n"
    central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0x800, 0, 0, 0x21, zlib.crc32(b"3\n"), 2, 2,
                           len(version), 0, 0, 0, 0, 0, v_off) + version
    start = len(out)
    return out + central + struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 2, 2, len(central), start, 0)


def _malformed_cases() -> list[tuple[str, bytes, int, str]]:
    # the rebuilder stand-in, then BUILD with slot state {"__defaults__": None}: setattr on it
    build_on_stand_in = (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\nN}X\x0c\x00\x00\x00__defaults__N"
                         b"s\x86b0}.")
    # a GG-CNN record whose _modules is a list
    bad_modules = b"\x80\x02cmodels.ggcnn\nGGCNN\n)\x81}X\x08\x00\x00\x00_modules]sb."
    return [
        ("negative-stride", minimal_zip(tensor_pickle((2, 2), (-1, 1), numel=4), {"0": b"\0" * 16}), 3, "negative"),
        ("short-stride", minimal_zip(tensor_pickle((2, 2), (1,), numel=4), {"0": b"\0" * 16}), 3, "strides"),
        ("size-2-63", minimal_zip(tensor_pickle((1 << 63,), (1,), numel=4), {"0": b"\0" * 16}), 3, "range"),
        ("size-float-inf", minimal_zip(tensor_pickle((float("inf"),), (1,), numel=4), {"0": b"\0" * 16}), 3,
         "integer"),
        ("huge-sizes", minimal_zip(tensor_pickle((1 << 40, 1 << 20), (1, 1), numel=4), {"0": b"\0" * 16}), 3,
         "tensor_elements"),
        ("build-on-stand-in", minimal_zip(build_on_stand_in), 4, "BUILD"),
        ("malformed-module-record", minimal_zip(bad_modules), 3, "malformed"),
        ("storage-size-mismatch", minimal_zip(tensor_pickle((4,), (1,), numel=4), {"0": b"\0" * 8}), 3, "storage"),
    ]


def _legacy_cases(marker: Path) -> list[tuple[str, bytes, int, str]]:
    payload = os_system_pickle(marker)
    plain = [pickle.dumps(LEGACY_MAGIC, protocol=2), pickle.dumps(1001, protocol=2), pickle.dumps(SYS_INFO, protocol=2)]
    root = StorageMark(("storage", torch.FloatStorage, "0", "cpu", 4, None))
    state = {"w": tensor_ref(root, 0, (4,), (1,))}
    weights = {"0": torch.arange(4.0)}
    cases = []
    for slot in range(3):
        header = list(plain)
        header[slot] = payload
        cases.append((f"legacy-payload-{['magic', 'protocol', 'sys-info'][slot]}",
                      legacy_file(state, weights, header=tuple(header)), 4, "posix.system"))
    cases.append(("legacy-payload-main", legacy_file({"w": Rebuild(os.system, touch(marker))}, {}), 4,
                  "posix.system"))
    cases.append(("legacy-payload-storage-keys", legacy_file(state, weights, key_pickle=payload), 4, "posix.system"))
    outside = StorageMark(("storage", torch.FloatStorage, "0", "cpu", 4, ("v", 2, 8)))
    cases.append(("legacy-view-outside", legacy_file({"w": tensor_ref(outside, 0, (2,), (1,))}, weights), 4,
                  "outside"))
    v1 = StorageMark(("storage", torch.FloatStorage, "0", "cpu", 4, ("v", 0, 2)))
    v2 = StorageMark(("storage", torch.FloatStorage, "0", "cpu", 4, ("v", 2, 2)))
    cases.append(("legacy-view-redeclared", legacy_file({"a": tensor_ref(v1, 0, (2,), (1,)),
                                                         "b": tensor_ref(v2, 0, (2,), (1,))}, weights), 4, "twice"))
    cases.append(("legacy-keys-missing", legacy_file(state, weights, keys=[]), 4, "storage list"))
    cases.append(("legacy-tar-polyglot", tar_polyglot(), 4, "tar archive"))
    return cases


def tar_polyglot() -> bytes:
    """A legacy torch pickle (magic, protocol, {}, an empty state, no storages) whose first 512
    bytes are also a valid tar header: torch.load tries the tar format first."""
    head = pickle.dumps(LEGACY_MAGIC, protocol=2) + pickle.dumps(1001, protocol=2) + b"\x80\x02}."
    head += b"\x80\x02X" + struct.pack("<I", 512 - len(head) - 7)
    block = bytearray(head.ljust(512, b"\0"))
    for start, value in ((100, b"0000644"), (108, b"0000000"), (116, b"0000000"), (124, b"00000000000"),
                         (136, b"00000000000"), (257, b"ustar\x0000")):
        block[start:start + len(value)] = value
    block[156:157] = b"0"
    block[148:156] = b" " * 8
    block[148:155] = b"%06o\0" % sum(block)
    return bytes(block) + b"0}." + pickle.dumps([], protocol=2)


def build(out_dir: Path, marker: Path) -> list[HostileCase]:
    """Write the corpus under ``out_dir``; ``marker`` is what a payload that ran would create."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = []
    bomb_rows = _bomb_cases()
    bombs = {name for name, *_ in bomb_rows} | {"huge-sizes"}
    rows = _zip_cases() + bomb_rows + _malformed_cases() + _legacy_cases(marker)
    for name, data, code, says in rows:
        path = out_dir / f"{name}.pt"
        path.write_bytes(data)
        cases.append(HostileCase(name=name, argv=["inspect", str(path)], exit_code=code, bomb=name in bombs,
                                 says=says))
    return cases
