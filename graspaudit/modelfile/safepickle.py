"""Reading torch pickles (zip and legacy) without importing or running anything they name.

A pickle can name any importable callable and have the unpickler call it; that is how
``torch.load`` can run ``os.system``. Here every global a file names goes through
:class:`RestrictedUnpickler.find_class`, which answers only with inert stand-ins:
tensor rebuilders that record arguments, storage markers, and :class:`ModuleRecord`
for ``torch.nn`` layers and the architecture classes the registry knows. Anything
else is refused with an :class:`UnsafeModelError` naming the global. Every pickle
stream is first walked once by :func:`~graspaudit.modelfile.pickle_scan.scan_pickle`
(bounded, nothing built), zip archives are read by :class:`~.torchzip.TorchZip` (one
reading of the entries, sizes capped), and storages are read as raw bytes and resolved as
torch resolves them, so the result holds only tensors, containers and records.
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
from typing import Any, Callable

import torch

from graspaudit.errors import BadInputError, GraspauditError, UnsafeModelError
from graspaudit.limits import LimitExceeded, check_limit, current_limits
from graspaudit.modelfile.pickle_scan import OpcodeCounter, scan_pickle, stream_globals
from graspaudit.modelfile.torchzip import AMBIGUOUS_HINT, TorchZip

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
TRUST_HINT = ("If you trust whoever wrote this file, --trust-model-code loads it with "
              "torch.load(weights_only=False), which runs its code")

_STORAGE_DTYPES = {
    "FloatStorage": torch.float32, "DoubleStorage": torch.float64, "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16, "LongStorage": torch.int64, "IntStorage": torch.int32,
    "ShortStorage": torch.int16, "CharStorage": torch.int8, "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool,
}

#: ``torch.nn`` layers whole-model pickles may contain; recorded, never constructed
NN_CLASSES = frozenset({
    "Conv1d", "Conv2d", "Conv3d", "ConvTranspose1d", "ConvTranspose2d", "BatchNorm1d",
    "BatchNorm2d", "InstanceNorm2d", "GroupNorm", "LayerNorm", "Dropout", "Dropout2d",
    "ReLU", "LeakyReLU", "ELU", "GELU", "Sigmoid", "Tanh", "Identity", "Sequential",
    "ModuleList", "ModuleDict", "MaxPool2d", "AvgPool2d", "AdaptiveAvgPool2d", "Upsample",
    "UpsamplingBilinear2d", "UpsamplingNearest2d", "Linear", "Flatten",
})

#: every (module, name) a torch pickle may name that is not a module class: pinned by a test
SAFE_GLOBALS = frozenset({
    ("collections", "OrderedDict"), ("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_tensor"),
    ("torch._utils", "_rebuild_parameter"), ("torch._utils", "_rebuild_parameter_with_state"),
    ("builtins", "set"), ("__builtin__", "set"), ("builtins", "frozenset"), ("torch", "Size"),
} | {("torch", name) for name in _STORAGE_DTYPES})

_INT_RANGE = 1 << 62  # sizes, strides and offsets beyond this are corrupt, whatever the limits


def is_module_class(qualname: str, module_classes: frozenset[str]) -> bool:
    """Whether ``qualname`` is recorded as a module (a torch.nn layer or a known architecture)."""
    module, _, name = qualname.rpartition(".")
    return (module.startswith("torch.nn.modules.") and name in NN_CLASSES) or qualname in module_classes


@dataclass
class StorageRef:
    """A storage the pickle points at, resolved as torch resolves it; its bytes are read separately.
    ``offset``/``size`` (in elements) place a legacy storage view inside its root storage."""

    key: str
    dtype: torch.dtype
    numel: int
    offset: int = 0
    size: int | None = None

    @property
    def elements(self) -> int:
        return self.numel if self.size is None else self.size


class _StorageType:
    __slots__ = ("name", "dtype")

    def __init__(self, name: str):
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "dtype", _STORAGE_DTYPES[name])

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("read-only")


@dataclass
class LazyTensor:
    """A tensor to be built from a storage once all storages are read."""

    storage: StorageRef
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]
    is_parameter: bool = False


class ModuleRecord:
    """The recorded state of an ``nn.Module`` from a whole-model pickle; runs no code."""

    qualname: str = "?"

    def __init__(self, *args: Any, **kwargs: Any):
        self.state: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2 and all(isinstance(s, dict) or s is None for s in state):
            state = {**(state[0] or {}), **(state[1] or {})}  # (dict state, slot state)
        if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
            raise BadInputError(f"module {self.qualname} has an unexpected pickled state")
        self.state = state

    @property
    def children(self) -> "OrderedDict[str, ModuleRecord]":
        return self.state.get("_modules") or OrderedDict()

    def state_dict(self, prefix: str = "") -> "OrderedDict[str, Any]":
        """Parameters and persistent buffers, named as ``nn.Module.state_dict`` names them; a
        module reached along many paths counts once per path, against ``tensor_elements``."""
        out: OrderedDict[str, Any] = OrderedDict()
        budget = [current_limits().tensor_elements]
        self._collect(prefix, out, budget, 0)
        return out

    def _collect(self, prefix: str, out: "OrderedDict[str, Any]", budget: list[int], depth: int) -> None:
        if depth > current_limits().pickle_nesting:
            raise LimitExceeded("the module nesting of the model file", "pickle_nesting", depth)
        skip = self.state.get("_non_persistent_buffers_set") or set()
        for group in ("_parameters", "_buffers"):
            for name, value in (self.state.get(group) or {}).items():
                if value is not None and not (group == "_buffers" and name in skip):
                    budget[0] -= max(1, value.numel()) if isinstance(value, torch.Tensor) else 1
                    if budget[0] < 0:
                        raise LimitExceeded("the state dict of the model file (tensors counted once per name)",
                                            "tensor_elements")
                    out[prefix + name] = value
        for name, child in self.children.items():
            if isinstance(child, ModuleRecord):
                child._collect(prefix + name + ".", out, budget, depth + 1)

    def check(self) -> None:
        """Refuse a record whose state is not shaped as ``nn.Module`` pickles it."""
        for group, ok in (("_parameters", lambda v: v is None or isinstance(v, torch.Tensor)),
                          ("_buffers", lambda v: v is None or isinstance(v, torch.Tensor)),
                          ("_modules", lambda v: v is None or isinstance(v, ModuleRecord))):
            value = self.state.get(group)
            if value is None:
                continue
            if not isinstance(value, dict) or not all(isinstance(k, str) and ok(v) for k, v in value.items()):
                raise BadInputError(f"module {self.qualname} in the model file has a malformed {group}",
                                    hint="the file is damaged or was not written by torch.save")
        skip = self.state.get("_non_persistent_buffers_set")
        if skip is not None and not (isinstance(skip, (set, frozenset)) and all(isinstance(k, str) for k in skip)):
            raise BadInputError(f"module {self.qualname} in the model file has a malformed buffer list")


def _py3_name(module: str, name: str) -> str:
    """The Python 3 name of a global a protocol-2 pickle names the Python 2 way."""
    import _compat_pickle

    if (module, name) in _compat_pickle.NAME_MAPPING:
        module, name = _compat_pickle.NAME_MAPPING[(module, name)]
    elif module in _compat_pickle.IMPORT_MAPPING:
        module = _compat_pickle.IMPORT_MAPPING[module]
    return f"{module}.{name}"


def _exact_int(value: Any, what: str) -> int:
    if type(value) is not int or not -_INT_RANGE < value < _INT_RANGE:
        raise BadInputError(f"the model file's tensor {what} is not an integer in range (a corrupt file)")
    return value


def _int_tuple(value: Any, what: str) -> tuple[int, ...]:
    if not isinstance(value, (tuple, list)) or len(value) > 64:
        raise BadInputError(f"the model file's tensor {what} is not a tuple of integers (a corrupt file)")
    return tuple(_exact_int(v, what) for v in value)


def _rebuild_tensor(storage: Any, offset: Any, size: Any, stride: Any, *_: Any) -> LazyTensor:
    if not isinstance(storage, StorageRef):
        raise BadInputError("the model file's tensor data is malformed (a tensor without storage)")
    offset, size, stride = _exact_int(offset, "offset"), _int_tuple(size, "size"), _int_tuple(stride, "stride")
    if len(size) != len(stride):
        raise BadInputError(f"a tensor in the model file has {len(size)} sizes but {len(stride)} strides "
                            "(a corrupt file)")
    if offset < 0 or any(s < 0 for s in size) or any(s < 0 for s in stride):
        raise BadInputError("a tensor in the model file has a negative size, stride or offset (a corrupt file)")
    return LazyTensor(storage, offset, size, stride)


def _rebuild_parameter(data: Any, *_: Any) -> LazyTensor:
    if not isinstance(data, LazyTensor):
        raise BadInputError("the model file's parameter data is malformed")
    data.is_parameter = True
    return data


def _hash_size(items: Any, budget: list[int]) -> None:
    """Charge the elements hashing ``items`` (tuples count all they hold) to ``budget``."""
    todo = list(items) if isinstance(items, (list, tuple)) else []
    while todo:
        item = todo.pop()
        budget[0] -= 1
        if budget[0] < 0:
            raise LimitExceeded("hashing the keys of the model file's pickle", "pickle_opcodes")
        if type(item) is tuple:
            todo.extend(item)


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler whose globals are inert stand-ins; everything else is refused.

    ``legacy`` says which persistent ids to expect: the legacy format's (with storage views)
    or the zip format's. Storages are resolved as torch resolves them: the first reference to
    a key fixes its type and size; a view key is fixed by its first use."""

    def __init__(self, file: Any, *, module_classes: frozenset[str], storages: dict[str, Any] | None = None,
                 allow_modules: bool = True, source: str = "model file", legacy: bool = False):
        super().__init__(file)
        self.module_classes = module_classes
        self.allow_modules = allow_modules
        self.source = source
        self.legacy = legacy
        self.storages: dict[str, StorageRef] = {} if storages is None else storages
        self.views: dict[str, StorageRef] = {}
        self._records: dict[str, type] = {}
        self._hash_budget = [current_limits().pickle_opcodes]
        self._callables: dict[tuple[str, str], Callable[..., Any]] = {
            ("collections", "OrderedDict"): self._ordered_dict,
            ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
            ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
            ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
            ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
            ("builtins", "set"): self._set, ("__builtin__", "set"): self._set,
            ("builtins", "frozenset"): self._frozenset,
            ("torch", "Size"): self._size,
        }

    # stand-ins are bound methods, so no pickle can set attributes on them
    def _ordered_dict(self, *args: Any) -> OrderedDict:
        if args and not isinstance(args[0], dict):
            _hash_size(args[0], self._hash_budget)
        return OrderedDict(*args)

    def _set(self, *args: Any) -> set:
        if args:
            _hash_size(args[0], self._hash_budget)
        return set(*args)

    def _frozenset(self, *args: Any) -> frozenset:
        if args:
            _hash_size(args[0], self._hash_budget)
        return frozenset(*args)

    def _size(self, *args: Any) -> tuple:
        return tuple(*args)

    def _record_class(self, qualname: str) -> type:
        if qualname not in self._records:  # one class per reading: nothing outlives it
            self._records[qualname] = type(qualname.rsplit(".", 1)[-1], (ModuleRecord,), {"qualname": qualname})
        return self._records[qualname]

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._callables:
            return self._callables[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        qualname = f"{module}.{name}"
        py3 = _py3_name(module, name)
        if self.allow_modules and is_module_class(qualname, self.module_classes):
            return self._record_class(qualname)
        also = f" (Python 3: '{py3}')" if py3 != qualname else ""
        raise UnsafeModelError(
            f"{self.source} names the global '{qualname}'{also}, which graspaudit will not import: "
            "unpickling it could run code",
            hint=TRUST_HINT,
            globals_=[qualname],
        )

    def persistent_load(self, pid: Any) -> Any:
        if not isinstance(pid, tuple) or not pid:
            raise BadInputError(f"{self.source} has a malformed persistent id")
        kind = pid[0].decode("ascii", "replace") if isinstance(pid[0], bytes) else pid[0]
        if kind == "module" and self.legacy and len(pid) == 4:  # a module class saved with its source code
            if not (isinstance(pid[1], type) and issubclass(pid[1], ModuleRecord)):
                raise BadInputError(f"{self.source} has a malformed module persistent id")
            return pid[1]
        if kind != "storage" or len(pid) != (6 if self.legacy else 5) or not isinstance(pid[1], _StorageType):
            raise BadInputError(f"{self.source} has an unsupported persistent id {str(kind)[:40]!r}")
        storage_type, key, numel = pid[1], pid[2], pid[4]
        if type(key) is not str or type(numel) is not int or not 0 <= numel < _INT_RANGE:
            raise BadInputError(f"{self.source} has a malformed storage reference")
        if key in self.views:
            raise self._ambiguous(f"storage key {key!r} names both a storage and a storage view")
        root = self.storages.setdefault(key, StorageRef(key, storage_type.dtype, numel))
        if (root.dtype, root.numel) != (storage_type.dtype, numel):
            raise self._ambiguous(f"storage {key!r} is declared twice with different types or sizes")
        view = pid[5] if self.legacy else None
        if view is None:
            return root
        if not (isinstance(view, tuple) and len(view) == 3 and type(view[0]) is str
                and all(type(v) is int for v in view[1:])):
            raise BadInputError(f"{self.source} has a malformed storage view")
        view_key, offset, size = view
        if view_key in self.storages:
            raise self._ambiguous(f"storage view key {view_key!r} is also a storage's key")
        if not (0 <= offset and 0 <= size and offset + size <= root.numel):
            raise self._ambiguous(f"storage view {view_key!r} reaches outside storage {key!r} (torch clips it)")
        ref = StorageRef(key, root.dtype, root.numel, offset, size)
        known = self.views.setdefault(view_key, ref)
        if known != ref:
            raise self._ambiguous(f"storage view {view_key!r} is declared twice differently (torch keeps the first)")
        return known

    def _ambiguous(self, why: str) -> UnsafeModelError:
        return UnsafeModelError(f"{self.source}: {why}", hint=AMBIGUOUS_HINT)


def _scan(data: bytes, module_classes: frozenset[str], source: str, start: int = 0) -> tuple[list[str], int]:
    return scan_pickle(data, is_module=lambda q: is_module_class(q, module_classes), source=source, start=start)


def pickle_globals(data: bytes) -> list[str]:
    """A static listing of the globals a pickle stream names (nothing is executed): a shadow
    stack follows each opcode's stack effect, so memo tricks and decoys cannot hide a name.
    Bounded by the pickle limits; a stream it cannot follow lists ``<unreadable pickle stream>``."""
    names: set[str] = set()
    try:
        return stream_globals(data, names, check_build=False)
    except LimitExceeded:
        raise
    except GraspauditError:
        return sorted(names | {"<unreadable pickle stream>"})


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
