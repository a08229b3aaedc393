"""A TorchScript archive read statically, within the limits, and rebuilt from what was read.

torch reads the zip with its own reader (miniz), graspaudit with :mod:`zipfile`; two readers
can disagree about a crafted zip (duplicate names, a second central directory). So what runs
is never the user's file: the entries graspaudit read and checked are written into a fresh
archive with torch's own writer, and only that copy reaches ``torch.jit.load``. Debug tables,
bytecode for the lite interpreter and extra files are left out of the copy.
"""

from __future__ import annotations

import io
import pickletools
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.limits import check_limit

_STORAGES = ("Float", "Double", "Half", "BFloat16", "Long", "Int", "Short", "Char", "Byte", "Bool")
#: globals TorchScript's own unpickler answers in data.pkl / constants.pkl, besides the archive's classes
PICKLE_GLOBALS = frozenset({
    "torch._utils._rebuild_tensor_v2", "collections.OrderedDict", "torch.jit._pickle.build_intlist",
    "torch.jit._pickle.build_floatlist", "torch.jit._pickle.build_boollist",
    "torch.jit._pickle.build_tensorlist", "torch.jit._pickle.build_doublelist",
    "torch.jit._pickle.restore_type_tag",
} | {f"torch.{kind}Storage" for kind in _STORAGES})

_STORAGE_ENTRY = re.compile(r"(data|constants)/[0-9]+")
_DROPPED = re.compile(r"code/.+\.py\.debug_pkl|extra/.+|bytecode\.pkl|mobile_info\.json|producer_info\.json"
                      r"|traced_inputs\.pkl|traced_inputs/[0-9]+")
_BOOKKEEPING = frozenset({"version", ".data/version", "byteorder", ".data/serialization_id"})


@dataclass
class Archive:
    """The entries of a TorchScript archive (names relative to its root folder)."""

    path: Path
    root: str
    entries: dict[str, bytes] = field(default_factory=dict)
    version: int = 0

    def code(self) -> dict[str, str]:
        """The serialised TorchScript source, by entry name (``code/__torch__/....py``)."""
        out = {}
        for name, data in self.entries.items():
            if name.startswith("code/") and name.endswith(".py"):
                try:
                    out[name] = data.decode("utf-8")
                except UnicodeDecodeError:
                    raise BadInputError(f"{self.path} is a damaged TorchScript archive "
                                        f"({name} is not UTF-8 text)") from None
        return out

    def extra(self, name: str) -> bytes | None:
        return self.entries.get(f"extra/{name}")

    def rebuilt(self) -> bytes:
        """A fresh archive holding only the checked entries torch needs to load the model."""
        import torch

        buffer = io.BytesIO()
        writer = torch._C.PyTorchFileWriter(buffer)
        if self.version:
            writer.set_min_version(self.version)
        for name, data in sorted(self.entries.items()):
            if name in ("data.pkl", "constants.pkl") or _STORAGE_ENTRY.fullmatch(name) or (
                    name.startswith("code/") and name.endswith(".py")):
                writer.write_record(name, data, len(data))
        writer.write_end_of_file()
        return buffer.getvalue()


def read_archive(path: Path) -> Archive:
    """Every entry of the zip, sizes checked against the limits before anything is inflated;
    BadInputError for a damaged or unexpected archive."""
    size = path.stat().st_size
    check_limit(size, "zip_total_bytes", f"TorchScript archive {path}")
    data = path.read_bytes()  # checked and rebuilt from these bytes: the file may change meanwhile
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise BadInputError(f"{path} is a damaged TorchScript archive ({exc})") from None
    names = [i.filename for i in infos]
    if len(set(names)) != len(names):
        raise BadInputError(f"{path} is a damaged TorchScript archive (two entries share a name)",
                            hint="readers disagree on which one counts; re-export the model")
    roots = {n.split("/", 1)[0] for n in names}
    if len(roots) != 1 or any("/" not in n for n in names):
        raise BadInputError(f"{path} is a damaged TorchScript archive (its entries are not in one folder)")
    check_limit(sum(i.file_size for i in infos), "zip_total_bytes", f"the entries of {path}")
    archive = Archive(path, roots.pop())
    for info in infos:
        name = info.filename.split("/", 1)[1]
        if not name or name.endswith("/"):
            continue
        if ".." in name.split("/") or "\\" in name:
            raise BadInputError(f"{path} is a damaged TorchScript archive (entry {info.filename!r})")
        if _DROPPED.fullmatch(name) and not name.startswith("extra/"):
            continue
        if not (name in _BOOKKEEPING or name in ("data.pkl", "constants.pkl") or name.startswith("extra/")
                or _STORAGE_ENTRY.fullmatch(name) or (name.startswith("code/") and name.endswith(".py"))):
            raise BadInputError(f"{path} holds an entry TorchScript archives do not have ({name[:80]})",
                                hint="re-export the model with torch.jit.save")
        check_limit(info.file_size, "zip_entry_bytes", f"entry {name} of {path}")
        try:
            archive.entries[name] = zf.read(info)
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError) as exc:
            raise BadInputError(f"{path} is a damaged TorchScript archive ({name}: {exc})") from None
    if "data.pkl" not in archive.entries:
        raise BadInputError(f"{path} is a damaged TorchScript archive (it has no data.pkl)")
    version = archive.entries.get("version") or archive.entries.get(".data/version") or b"0"
    try:
        archive.version = int(version.strip() or b"0")
    except ValueError:
        raise BadInputError(f"{path} is a damaged TorchScript archive (version {version[:20]!r})") from None
    return archive


def check_pickles(archive: Archive, classes: set[str]) -> None:
    """Refuse (exit 4) a data.pkl or constants.pkl naming a global TorchScript does not use to
    rebuild a model: anything but tensors, storages, typed lists and the archive's own classes."""
    from graspaudit.modelfile.safepickle import pickle_globals

    for name in ("data.pkl", "constants.pkl"):
        data = archive.entries.get(name)
        if data is None:
            continue
        _count_opcodes(data, f"{name} of {archive.path}")
        found = pickle_globals(data)
        foreign = [g for g in found if g not in PICKLE_GLOBALS and not (
            name == "data.pkl" and g in classes and not g.startswith("__torch__.torch.classes."))]
        if "<unreadable pickle stream>" in foreign:
            raise BadInputError(f"{archive.path} is a damaged TorchScript archive ({name} is not a pickle)")
        if foreign:
            raise UnsafeModelError(
                f"{archive.path}'s {name} names {', '.join(foreign[:5])}, which TorchScript models do not "
                "hold; graspaudit does not load it", globals_=foreign)


def _count_opcodes(data: bytes, what: str) -> None:
    count = 0
    try:
        for count, _ in enumerate(pickletools.genops(io.BytesIO(data)), 1):
            if count % 65536 == 0:
                check_limit(count, "pickle_opcodes", what)
    except ValueError:
        return  # pickle_globals reports the damage
    check_limit(count, "pickle_opcodes", what)
