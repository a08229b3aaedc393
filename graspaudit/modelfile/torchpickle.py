"""Reading torch model files (zip and legacy) into tensors, containers and module records.

Every pickle stream is first walked once by :func:`~graspaudit.modelfile.pickle_scan.scan_pickle`
(bounded, nothing built) and only then unpickled by the restricted unpickler
(graspaudit.modelfile.safepickle); zip archives are read by :class:`~.torchzip.TorchZip` (one
reading of the entries, sizes capped as they decompress); storages are read as raw bytes
and tensors made as views on them the way torch makes them, after their elements are
counted against ``tensor_elements``.
"""

from __future__ import annotations

import io
import pickle
import struct
import tarfile
import zipfile
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import torch

from graspaudit.errors import BadInputError, GraspauditError, UnsafeModelError
from graspaudit.limits import LimitExceeded, check_limit, current_limits
from graspaudit.modelfile.pickle_scan import OpcodeCounter, scan_pickle
from graspaudit.modelfile.safepickle import (LEGACY_MAGIC, LazyTensor, ModuleRecord, RestrictedUnpickler,
                                             StorageRef, is_module_class)
from graspaudit.modelfile.torchzip import AMBIGUOUS_HINT, TorchZip


def _scan(data: bytes, module_classes: frozenset[str], source: str, start: int = 0) -> tuple[list[str], int]:
    return scan_pickle(data, is_module=lambda q: is_module_class(q, module_classes), source=source, start=start)


@dataclass
class PickleContents:
    """What a torch pickle held: the object tree with real tensors, and what was seen."""

    obj: Any
    container: str  # "zip" or "legacy"
    globals: list[str] = field(default_factory=list)


def is_legacy_pickle(head: bytes) -> bool:
    """True if ``head`` starts with the legacy torch magic number pickle."""
    try:
        scan_pickle(head)
    except (LimitExceeded, UnsafeModelError):
        return True  # claim it, so that loading refuses it with the reason
    except BadInputError:
        return len(head) > 1 and head[0] == 0x80 and 2 <= head[1] <= 5
    try:
        value = RestrictedUnpickler(io.BytesIO(head), module_classes=frozenset(), allow_modules=False).load()
    except UnsafeModelError:
        return True  # a pickle naming a forbidden global: claim it, so that loading refuses it
    except Exception:  # noqa: BLE001 - a pickle cut off by the head: claim it if it says it is one
        return len(head) > 1 and head[0] == 0x80 and 2 <= head[1] <= 5
    return isinstance(value, int) and value == LEGACY_MAGIC


def zip_data_pkl(names: list[str]) -> str | None:
    """The ``<prefix>/data.pkl`` entry of a torch zip archive, if there is one."""
    hits = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
    return hits[0] if len(hits) == 1 else None


def load_torch_pickle(path: str, module_classes: frozenset[str]) -> PickleContents:
    """Unpickle a torch zip or legacy file with inert stand-ins and real tensor data."""
    with open(path, "rb") as fh:
        head = fh.read(64)
    if head.startswith(b"PK\x03\x04"):
        return _load_zip(path, module_classes)
    return _load_legacy(path, module_classes)


_DAMAGED = (pickle.UnpicklingError, EOFError, struct.error, KeyError, ValueError, TypeError, IndexError,
            AttributeError, OverflowError, MemoryError, RecursionError)


def _load_zip(path: str, module_classes: frozenset[str]) -> PickleContents:
    try:
        with TorchZip(path) as archive:
            if not archive.has("data.pkl"):
                raise BadInputError(f"{path} is a zip archive but not a torch model file (no data.pkl)")
            if archive.has("constants.pkl"):  # torch.load hands such a file to torch.jit.load
                raise UnsafeModelError(f"{path} is a TorchScript archive too (it has constants.pkl): torch.load "
                                       "would load its code, not the pickle graspaudit reads", hint=AMBIGUOUS_HINT)
            if archive.has("byteorder") and archive.read("byteorder") != b"little":
                raise BadInputError(f"{path} was saved big-endian; graspaudit reads little-endian files only")
            data = archive.read("data.pkl", watch=OpcodeCounter(path).feed)
            found, end = _scan(data, module_classes, path)
            stream = io.BytesIO(data)
            unpickler = RestrictedUnpickler(stream, module_classes=module_classes, source=path)
            obj = unpickler.load()
            _same_end(path, stream, end)
            raw = {}
            for key, ref in unpickler.storages.items():
                check_limit(ref.numel * _element_size(ref.dtype), "zip_entry_bytes", f"storage {key} of {path}")
                raw[key] = archive.read(f"data/{key}")
    except GraspauditError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, NotImplementedError, OSError) as exc:
        raise BadInputError(f"{path} is a damaged torch zip archive ({str(exc)[:160]})",
                            hint="re-export or re-download the model file") from None
    except _DAMAGED as exc:
        raise BadInputError(f"{path} holds a damaged pickle ({type(exc).__name__}: {str(exc)[:160]})") from None
    return PickleContents(_materialize(obj, _storages(unpickler.storages, raw, path), path), "zip", found)


def _load_legacy(path: str, module_classes: frozenset[str]) -> PickleContents:
    with open(path, "rb") as fh:
        data = fh.read()
    _refuse_tar(path, data)
    stream = io.BytesIO(data)
    inert = dict(module_classes=frozenset(), allow_modules=False, source=path)
    found: set[str] = set()

    def inert_pickle() -> Any:  # magic, protocol, sys_info and storage keys: plain data only
        names, end = _scan(data, frozenset(), path, stream.tell())
        found.update(names)
        value = RestrictedUnpickler(stream, **inert).load()
        _same_end(path, stream, end)
        return value

    try:
        magic = inert_pickle()
        if type(magic) is not int or magic != LEGACY_MAGIC:
            raise BadInputError(f"{path} is not a torch model file")
        protocol = inert_pickle()
        sys_info = inert_pickle()
        if not isinstance(sys_info, dict) or not sys_info.get("little_endian", True):
            raise BadInputError(f"{path} was saved big-endian; graspaudit reads little-endian files only")
        names, end = _scan(data, module_classes, path, stream.tell())
        found.update(names)
        unpickler = RestrictedUnpickler(stream, module_classes=module_classes, source=path, legacy=True)
        obj = unpickler.load()
        _same_end(path, stream, end)
        keys = inert_pickle()
        raw = _legacy_storages(path, stream, keys, unpickler)
    except GraspauditError:
        raise
    except _DAMAGED as exc:
        raise BadInputError(f"{path} is a damaged or truncated torch pickle ({type(exc).__name__}: "
                            f"{str(exc)[:160]})", hint="re-download or re-save the model file") from None
    del protocol
    return PickleContents(_materialize(obj, _storages(unpickler.storages, raw, path), path), "legacy",
                          sorted(found))


def _same_end(path: str, stream: io.BytesIO, end: int) -> None:
    if stream.tell() != end:  # never for a real pickle: the scan and the unpickler read alike
        raise BadInputError(f"{path} holds a pickle that ends at byte {stream.tell()} for the unpickler but at "
                            f"{end} for graspaudit's scan (a malformed file)")


def _refuse_tar(path: str, data: bytes) -> None:
    """torch.load tries a file as a tar archive (the oldest format) before anything else."""
    try:
        with tarfile.open(fileobj=io.BytesIO(data[:1 << 16]), mode="r:"):
            pass
    except (tarfile.TarError, OSError, ValueError, EOFError):
        return
    raise UnsafeModelError(f"{path} reads both as a legacy torch pickle and as a tar archive, which torch.load "
                           "reads instead", hint=AMBIGUOUS_HINT)


def _legacy_storages(path: str, stream: io.BytesIO, keys: Any, unpickler: RestrictedUnpickler) -> dict[str, bytes]:
    if not isinstance(keys, list) or not all(type(k) is str for k in keys):
        raise BadInputError(f"{path}: the legacy file's storage list is malformed")
    if len(set(keys)) != len(keys) or set(keys) != set(unpickler.storages):
        raise UnsafeModelError(f"{path}: the legacy file's storage list does not match its storages (torch "
                               "would leave storages unread or read one twice)", hint=AMBIGUOUS_HINT)
    raw: dict[str, bytes] = {}
    remaining = len(stream.getbuffer()) - stream.tell()
    for key in keys:
        ref = unpickler.storages[key]
        (count,) = struct.unpack("<q", stream.read(8))
        nbytes = ref.numel * _element_size(ref.dtype)
        if count != ref.numel or nbytes > remaining:
            raise BadInputError(f"{path} is truncated or damaged: storage {key} holds {count} values, "
                                f"its tensors say {ref.numel}", hint="re-download or re-save the model file")
        raw[key] = stream.read(nbytes)
        remaining -= 8 + nbytes
    return raw


def _element_size(dtype: torch.dtype) -> int:
    return torch.empty((), dtype=dtype).element_size()


def _storages(refs: dict[str, StorageRef], raw: dict[str, bytes], path: str) -> dict[str, torch.Tensor]:
    out = {}
    for key, ref in refs.items():
        data = raw[key]
        if len(data) != ref.numel * _element_size(ref.dtype):
            raise BadInputError(f"{path}: storage {key} holds {len(data)} bytes, the pickle says "
                                f"{ref.numel} values of {ref.dtype}")
        out[key] = torch.frombuffer(bytearray(data), dtype=ref.dtype) if data else torch.empty(0, dtype=ref.dtype)
    return out


_IN_PROGRESS = object()


def _materialize(obj: Any, storages: dict[str, torch.Tensor], path: str) -> Any:
    """The object tree with real tensors (views on the storages, as torch.load makes them); each
    object is visited once, however often it is shared, and a container holding itself is refused."""
    done: dict[int, Any] = {}
    elements = [0]
    limits = current_limits()
    try:
        return _walk(obj, storages, done, elements, limits.tensor_elements, limits.pickle_nesting, 0, path)
    except RecursionError:
        raise LimitExceeded(f"the container nesting of {path}", "pickle_nesting") from None


def _walk(obj: Any, storages: dict[str, torch.Tensor], done: dict[int, Any], elements: list[int],
          max_elements: int, max_depth: int, depth: int, path: str) -> Any:
    if isinstance(obj, (str, bytes, int, float, bool, type(None))):
        return obj
    if depth > max_depth:
        raise LimitExceeded(f"the container nesting of {path}", "pickle_nesting", depth)
    known = done.get(id(obj))
    if known is _IN_PROGRESS:
        raise BadInputError(f"{path}: a container in the model file holds itself", hint="the file is damaged or hostile")
    if known is not None:
        return known[1]
    done[id(obj)] = _IN_PROGRESS
    if isinstance(obj, LazyTensor):
        value = _tensor(obj, storages, elements, max_elements, path)
    elif isinstance(obj, StorageRef):
        raise BadInputError(f"{path} holds a bare storage, not a tensor; graspaudit reads tensors only")
    elif isinstance(obj, ModuleRecord):
        obj.state = _walk(obj.state, storages, done, elements, max_elements, max_depth, depth + 1, path)
        obj.check()
        value = obj
    elif isinstance(obj, dict):
        items = [(k, _walk(v, storages, done, elements, max_elements, max_depth, depth + 1, path))
                 for k, v in obj.items()]
        value = type(obj)(items) if isinstance(obj, OrderedDict) else dict(items)
    elif isinstance(obj, (list, tuple, set, frozenset)):
        kind = type(obj) if type(obj) in (list, tuple, set, frozenset) else list
        value = kind(_walk(v, storages, done, elements, max_elements, max_depth, depth + 1, path) for v in obj)
    else:
        value = obj
    done[id(obj)] = (obj, value)  # obj kept alive, so its id is not reused
    return value


def _tensor(obj: LazyTensor, storages: dict[str, torch.Tensor], elements: list[int], max_elements: int,
            path: str) -> torch.Tensor:
    numel = 1
    for s in obj.size:
        numel *= s
    elements[0] += numel
    check_limit(elements[0], "tensor_elements", f"the tensors of {path} (after expansion)")
    ref = obj.storage
    flat = storages[ref.key]
    if numel == 0:
        return flat[:0].view(obj.size) if flat.numel() else torch.empty(obj.size, dtype=flat.dtype)
    extent = obj.offset + sum((s - 1) * st for s, st in zip(obj.size, obj.stride))
    if extent >= ref.elements:
        raise BadInputError(f"a tensor in {path} points outside its storage (a corrupt file)")
    # a view's tensors count from the view's start, as torch counts them
    return flat.as_strided(obj.size, obj.stride, ref.offset + obj.offset)
