"""Hostile TorchScript archives: file writers in forward, __setstate__, interfaces and hidden methods,
a forward that loops on real input, a hostile global in constants.pkl, damaged zips.

``build(out_dir, marker)`` makes every archive by code (torch.jit.script, then zipfile edits
where torch will not write the attack itself) and returns one :class:`HostileCase` per file
(tests/hostile_common.py). The writers in these files write or create ``marker`` through
``aten::from_file(path, shared=True)``, which maps the file and lets an in-place op write it:
plain ``torch.jit.load`` + forward runs them (tests/test_torchscript_safety.py proves it).
"""


import json
import struct
import warnings
import zipfile
from pathlib import Path
from typing import Tuple

import torch
from torch import nn

from hostile_common import HostileCase

INPUT_SIZE = (32, 32)
META = {"graspaudit_metadata": 1, "name": None, "architecture": "hostile test model",
        "contract": {"modality": "rgbd", "channel_order": "DRGB", "input_size": list(INPUT_SIZE), "fit": "resize",
                     "peak_distance_px": 4}}


def _maps(x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    return x[:, 0:1], x[:, 1:2], x[:, 2:3], x[:, 3:4]


class FromFileWriter(nn.Module):
    """A forward of aten/prim ops only that writes ``path`` through a shared file mapping."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path
        self.conv = nn.Conv2d(4, 4, 1)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        mapped = torch.from_file(self.path, True, 16, dtype=torch.uint8)
        written = mapped.copy_(torch.full([16], 65, dtype=torch.uint8))
        return _maps(self.conv(x) + written.sum().float() * 0.0)  # used, so not dead code


class SetstateWriter(nn.Module):
    """A submodule whose ``__setstate__`` writes ``path`` while torch.jit.load unpickles it."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path
        self.written = 0

    @torch.jit.export
    def __getstate__(self) -> Tuple[str, bool]:
        return self.path, self.training

    @torch.jit.export
    def __setstate__(self, state: Tuple[str, bool]) -> None:
        self.path = state[0]
        self.training = state[1]
        mapped = torch.from_file(self.path, True, 16, dtype=torch.uint8)
        self.written = int(mapped.fill_(66).sum())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


class WithSetstateChild(nn.Module):
    def __init__(self, path: str):
        super().__init__()
        self.child = SetstateWriter(path)
        self.conv = nn.Conv2d(4, 4, 1)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return _maps(self.conv(self.child(x)))


@torch.jit.interface
class HeadInterface(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pass


class WritingHead(nn.Module):
    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mapped = torch.from_file(self.path, True, 16, dtype=torch.uint8)
        return x + mapped.fill_(67).sum().float() * 0.0


class ViaInterface(nn.Module):
    """forward calls its head through a module interface: the call stays prim::CallMethod in
    forward's inlined graph, so a check of that graph never sees the head's ops."""

    head: HeadInterface

    def __init__(self, path: str):
        super().__init__()
        self.head = WritingHead(path)
        self.conv = nn.Conv2d(4, 4, 1)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return _maps(self.conv(self.head(x)))


class HiddenMethod(nn.Module):
    """A clean forward, and an exported method forward never calls that writes ``path``."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path
        self.conv = nn.Conv2d(4, 4, 1)

    @torch.jit.export
    def calibrate(self) -> int:
        mapped = torch.from_file(self.path, True, 16, dtype=torch.uint8)
        return int(mapped.fill_(68).sum())

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return _maps(self.conv(x))


class LoopsOnRealInput(nn.Module):
    """Answers a blank input at once; on anything else loops for ever (a load-time self-test on
    zeros passes it, predict and scan would hang)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(4, 4, 1)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        n = 0
        while bool(torch.any(x != 0)) and n >= 0:
            n = n + 1
        return _maps(self.conv(x))


class AllocatesTooMuch(nn.Module):
    """Asks the allocator for 64 GiB on every pass (only pure tensor ops: the memory ceiling stops it)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(4, 4, 1)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        big = torch.zeros([1 << 34])
        return _maps(self.conv(x) + big[0])


class Clean(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(4, 4, 3, padding=1)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return _maps(torch.sigmoid(self.conv(x)))


def save_scripted(module: nn.Module, path: Path, name: str) -> Path:
    """``module`` scripted and saved with graspaudit metadata (a 32x32 RGB-D contract)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(module.eval())
        torch.jit.save(scripted, str(path), _extra_files={"graspaudit.json": json.dumps({**META, "name": name})})
    return path


def edit_entries(source: Path, path: Path, replace: dict[str, bytes], extra: tuple = ()) -> Path:
    """A copy of archive ``source`` with entries (names relative to the root) replaced or added."""
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(path, "w") as zout, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a duplicate name is the point of one case
        root = zin.namelist()[0].split("/", 1)[0]
        for info in zin.infolist():
            rel = info.filename.split("/", 1)[1]
            zout.writestr(info.filename, replace.get(rel, zin.read(info)))
        for rel, data in extra:
            zout.writestr(f"{root}/{rel}", data)
    return path


def os_system_pickle(marker: Path) -> bytes:
    """A protocol-2 pickle that calls os.system('touch MARKER') when unpickled by Python."""
    command = f"touch {marker}".encode()
    return (b"\x80\x02cos\nsystem\nq\x00X" + struct.pack("<I", len(command)) + command + b"q\x01\x85q\x02Rq\x03.")


def lying_size(source: Path, path: Path, entry_suffix: str, declared: int) -> Path:
    """A copy of ``source`` whose central directory says its first entry named ``*entry_suffix``
    inflates to ``declared`` bytes."""
    data = bytearray(source.read_bytes())
    end = data.rfind(b"PK\x05\x06")
    count, size, offset = struct.unpack_from("<HII", data, end + 10)
    pos = offset
    for _ in range(count):
        name_len, extra_len, comment_len = struct.unpack_from("<HHH", data, pos + 28)
        name = bytes(data[pos + 46:pos + 46 + name_len]).decode()
        if name.endswith(entry_suffix):
            struct.pack_into("<I", data, pos + 24, declared)
            break
        pos += 46 + name_len + extra_len + comment_len
    path.write_bytes(bytes(data))
    return path


def build(out_dir: Path, marker: Path) -> list[HostileCase]:
    out_dir = Path(out_dir)
    target = str(marker)
    clean = save_scripted(Clean(), out_dir / "clean.pt", "clean")
    writers = {
        "ts-from-file-forward": (FromFileWriter(target), "from_file"),
        "ts-setstate-writer": (WithSetstateChild(target), "__setstate__"),
        "ts-op-behind-interface": (ViaInterface(target), "from_file"),
        "ts-op-in-exported-method": (HiddenMethod(target), "from_file"),
    }
    cases = []
    for name, (module, says) in writers.items():
        path = save_scripted(module, out_dir / f"{name}.pt", name)
        cases.append(HostileCase(name, ["inspect", str(path)], 4, says=says))
    loop = save_scripted(LoopsOnRealInput(), out_dir / "ts-loop-on-real-input.pt", "loop")
    cases.append(HostileCase("ts-loop-on-real-input", ["inspect", str(loop)], 3, bomb=True, says="model_cpu"))
    greedy = save_scripted(AllocatesTooMuch(), out_dir / "ts-forward-allocates-64GiB.pt", "greedy")
    cases.append(HostileCase("ts-forward-allocates-64GiB", ["inspect", str(greedy)], 3, bomb=True,
                             says="model_memory_bytes"))
    constants = edit_entries(clean, out_dir / "ts-constants-os-system.pt", {"constants.pkl": os_system_pickle(marker)})
    cases.append(HostileCase("ts-constants-os-system", ["inspect", str(constants)], 4, says="os.system"))
    # a second entry under the name of one the archive has (torch mangles names by what the process
    # scripted before, so the name is taken from this archive, never assumed)
    first_code = sorted(name for name in archive_code(clean) if name.startswith("code/"))[0]
    duplicate = edit_entries(clean, out_dir / "ts-duplicate-code-entry.pt", {}, extra=[(
        first_code, b"class Conv2d(Module):\n  pass\n")])
    cases.append(HostileCase("ts-duplicate-code-entry", ["inspect", str(duplicate)], 3, says="share a name"))
    bomb = lying_size(clean, out_dir / "ts-code-declares-600MB.pt", ".py", 600 << 20)
    cases.append(HostileCase("ts-code-declares-600MB", ["inspect", str(bomb)], 3, bomb=True, says="zip_entry_bytes"))
    return cases


def archive_code(path: Path) -> dict[str, str]:
    """The code entries of an archive, by name relative to its root (for tests)."""
    with zipfile.ZipFile(path) as zf:
        return {n.split("/", 1)[1]: zf.read(n).decode() for n in zf.namelist() if n.endswith(".py")}


__all__ = ["build", "save_scripted", "edit_entries", "archive_code", "Clean", "INPUT_SIZE"]
