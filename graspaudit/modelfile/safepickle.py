"""Reading torch pickles (zip and legacy) without importing or running anything they name.

A pickle can name any importable callable and have the unpickler call it; that is how
``torch.load`` can run ``os.system``. Here every global a file names goes through
:class:`RestrictedUnpickler.find_class`, which answers only with inert stand-ins:
tensor rebuilders that record arguments, storage markers, and :class:`ModuleRecord`
for ``torch.nn`` layers and the architecture classes the registry knows. Anything
else is refused with an :class:`UnsafeModelError` naming the global. Storages are
read as raw bytes, so the result holds only tensors, containers and records.
"""

from __future__ import annotations

import io
import pickle
import pickletools
import struct
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import torch

from graspaudit.errors import BadInputError, UnsafeModelError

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


@dataclass
class StorageRef:
    """A storage the pickle points at; its bytes are read separately."""

    key: str
    dtype: torch.dtype
    numel: int
    view: tuple[str, int, int] | None = None  # legacy storage views: (root key, offset, size)


class _StorageType:
    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]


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
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise BadInputError(f"module {self.qualname} has an unexpected pickled state")
        self.state = state

    @property
    def children(self) -> "OrderedDict[str, ModuleRecord]":
        return self.state.get("_modules") or OrderedDict()

    def state_dict(self, prefix: str = "") -> "OrderedDict[str, Any]":
        """Parameters and persistent buffers, named as ``nn.Module.state_dict`` names them."""
        out: OrderedDict[str, Any] = OrderedDict()
        for name, value in (self.state.get("_parameters") or {}).items():
            if value is not None:
                out[prefix + name] = value
        skip = self.state.get("_non_persistent_buffers_set") or set()
        for name, value in (self.state.get("_buffers") or {}).items():
            if value is not None and name not in skip:
                out[prefix + name] = value
        for name, child in self.children.items():
            if isinstance(child, ModuleRecord):
                out.update(child.state_dict(prefix + name + "."))
        return out


_RECORD_CLASSES: dict[str, type] = {}


def _record_class(qualname: str) -> type:
    if qualname not in _RECORD_CLASSES:
        _RECORD_CLASSES[qualname] = type(qualname.rsplit(".", 1)[-1], (ModuleRecord,), {"qualname": qualname})
    return _RECORD_CLASSES[qualname]


def _py3_name(module: str, name: str) -> str:
    """The Python 3 name of a global a protocol-2 pickle names the Python 2 way."""
    import _compat_pickle

    if (module, name) in _compat_pickle.NAME_MAPPING:
        module, name = _compat_pickle.NAME_MAPPING[(module, name)]
    elif module in _compat_pickle.IMPORT_MAPPING:
        module = _compat_pickle.IMPORT_MAPPING[module]
    return f"{module}.{name}"


def _rebuild_tensor(storage: Any, offset: int, size: Any, stride: Any, *_: Any) -> LazyTensor:
    if not isinstance(storage, StorageRef):
        raise BadInputError("the model file's tensor data is malformed (a tensor without storage)")
    return LazyTensor(storage, int(offset), tuple(int(s) for s in size), tuple(int(s) for s in stride))


def _rebuild_parameter(data: Any, *_: Any) -> LazyTensor:
    if not isinstance(data, LazyTensor):
        raise BadInputError("the model file's parameter data is malformed")
    data.is_parameter = True
    return data


def _ordered_dict(*args: Any) -> OrderedDict:
    return OrderedDict(*args)


_SAFE_CALLABLES = {
    ("collections", "OrderedDict"): _ordered_dict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("builtins", "set"): set, ("__builtin__", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("torch", "Size"): tuple,
}


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler whose globals are inert stand-ins; everything else is refused."""

    def __init__(self, file: Any, *, module_classes: frozenset[str], storages: dict[str, Any] | None = None,
                 allow_modules: bool = True, source: str = "model file"):
        super().__init__(file)
        self.module_classes = module_classes
        self.allow_modules = allow_modules
        self.source = source
        self.storages: dict[str, StorageRef] = {} if storages is None else storages

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _SAFE_CALLABLES:
            return _SAFE_CALLABLES[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        qualname = f"{module}.{name}"
        py3 = _py3_name(module, name)
        if self.allow_modules and (
            (module.startswith("torch.nn.modules.") and name in NN_CLASSES) or qualname in self.module_classes
        ):
            return _record_class(qualname)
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
        kind = pid[0].decode("ascii") if isinstance(pid[0], bytes) else pid[0]
        if kind == "module":  # legacy format: a module class saved with its source code
            return pid[1]
        if kind != "storage" or len(pid) < 5 or not isinstance(pid[1], _StorageType):
            raise BadInputError(f"{self.source} has an unsupported persistent id {kind!r}")
        storage_type, key, numel = pid[1], str(pid[2]), int(pid[4])
        view = pid[5] if len(pid) > 5 else None
        root = self.storages.setdefault(key, StorageRef(key, storage_type.dtype, numel))
        if view is not None:
            view_key, offset, size = view
            return StorageRef(str(view_key), root.dtype, int(size), (key, int(offset), int(size)))
        return root


_MARK = object()


def pickle_globals(data: bytes) -> list[str]:
    """A static listing of the globals a pickle stream names (nothing is executed): a shadow
    stack follows each opcode's stack effect, so memo tricks and decoys cannot hide a name."""
    names: set[str] = set()
    stack: list[Any] = []
    memo: dict[int, Any] = {}
    try:
        for opcode, arg, _pos in pickletools.genops(io.BytesIO(data)):
            name = opcode.name
            if name in ("GLOBAL", "INST"):
                names.add(str(arg).replace(" ", "."))
            elif name == "STACK_GLOBAL":
                module, qual = (stack[-2], stack[-1]) if len(stack) >= 2 else (None, None)
                names.add(f"{module}.{qual}" if isinstance(module, str) and isinstance(qual, str)
                          else "<STACK_GLOBAL of a computed name>")
            elif name in ("EXT1", "EXT2", "EXT4"):
                names.add(f"<copyreg extension {arg}>")
            if name in ("PUT", "BINPUT", "LONG_BINPUT"):
                memo[int(arg)] = stack[-1] if stack else None
                continue
            if name == "MEMOIZE":
                memo[len(memo)] = stack[-1] if stack else None
                continue
            if name == "STOP":
                break
            if name == "DUP":
                stack.append(stack[-1] if stack else None)
                continue
            before = opcode.stack_before
            if pickletools.markobject in before:
                while stack and stack.pop() is not _MARK:
                    pass
                del stack[len(stack) - before.index(pickletools.markobject):]
            elif before:
                del stack[len(stack) - len(before):]
            if name == "MARK":
                stack.append(_MARK)
            elif name in ("GET", "BINGET", "LONG_BINGET"):
                stack.append(memo.get(int(arg)))
            elif "UNICODE" in name or name in ("STRING", "BINSTRING", "SHORT_BINSTRING"):
                stack.append(str(arg))
            else:
                stack.extend([None] * len(opcode.stack_after))
    except Exception:  # noqa: BLE001 - a listing of a broken stream is best effort
        names.add("<unreadable pickle stream>")
    return sorted(names)


@dataclass
class PickleContents:
    """What a torch pickle held: the object tree with real tensors, and what was seen."""

    obj: Any
    container: str  # "zip" or "legacy"
    globals: list[str] = field(default_factory=list)


def is_legacy_pickle(head: bytes) -> bool:
    """True if ``head`` starts with the legacy torch magic number pickle."""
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


def _load_zip(path: str, module_classes: frozenset[str]) -> PickleContents:
    try:
        with zipfile.ZipFile(path) as zf:
            entry = zip_data_pkl(zf.namelist())
            if entry is None:
                raise BadInputError(f"{path} is a zip archive but not a torch model file (no data.pkl)")
            prefix = entry[: -len("data.pkl")]
            byteorder = zf.read(prefix + "byteorder").decode() if prefix + "byteorder" in zf.namelist() else "little"
            if byteorder != "little":
                raise BadInputError(f"{path} was saved big-endian; graspaudit reads little-endian files only")
            data = zf.read(entry)
            found = pickle_globals(data)
            unpickler = RestrictedUnpickler(io.BytesIO(data), module_classes=module_classes, source=path)
            obj = unpickler.load()
            raw = {key: zf.read(f"{prefix}data/{key}") for key in unpickler.storages}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, KeyError, OSError) as exc:
        raise BadInputError(f"{path} is a damaged torch zip archive ({exc})",
                            hint="re-export or re-download the model file") from None
    except (pickle.UnpicklingError, struct.error, ValueError, TypeError, IndexError) as exc:
        raise BadInputError(f"{path} holds a damaged pickle ({exc})") from None
    return PickleContents(_materialize(obj, _storages(unpickler.storages, raw, path)), "zip", found)


def _load_legacy(path: str, module_classes: frozenset[str]) -> PickleContents:
    with open(path, "rb") as fh:
        data = fh.read()
    stream = io.BytesIO(data)
    inert = dict(module_classes=frozenset(), allow_modules=False, source=path)
    try:
        magic = RestrictedUnpickler(stream, **inert).load()
        if magic != LEGACY_MAGIC:
            raise BadInputError(f"{path} is not a torch model file")
        protocol = RestrictedUnpickler(stream, **inert).load()
        sys_info = RestrictedUnpickler(stream, **inert).load()
        if not isinstance(sys_info, dict) or not sys_info.get("little_endian", True):
            raise BadInputError(f"{path} was saved big-endian; graspaudit reads little-endian files only")
        start = stream.tell()
        unpickler = RestrictedUnpickler(stream, module_classes=module_classes, source=path)
        obj = unpickler.load()
        found = pickle_globals(data[start:stream.tell()])
        keys = RestrictedUnpickler(stream, **inert).load()
        raw: dict[str, bytes] = {}
        for key in keys:
            ref = unpickler.storages[str(key)]
            (count,) = struct.unpack("<q", stream.read(8))
            nbytes = count * torch.empty((), dtype=ref.dtype).element_size()
            chunk = stream.read(nbytes)
            if count != ref.numel or len(chunk) != nbytes:
                raise BadInputError(f"{path} is truncated: storage {key} has {len(chunk)} of {nbytes} bytes",
                                    hint="re-download or re-save the model file")
            raw[str(key)] = chunk
    except UnsafeModelError:
        raise
    except BadInputError:
        raise
    except (pickle.UnpicklingError, EOFError, struct.error, KeyError, ValueError, TypeError, IndexError) as exc:
        raise BadInputError(f"{path} is a damaged or truncated torch pickle ({type(exc).__name__}: {exc})",
                            hint="re-download or re-save the model file") from None
    del protocol
    return PickleContents(_materialize(obj, _storages(unpickler.storages, raw, path)), "legacy", found)


def _storages(refs: dict[str, StorageRef], raw: dict[str, bytes], path: str) -> dict[str, torch.Tensor]:
    out = {}
    for key, ref in refs.items():
        flat = torch.frombuffer(bytearray(raw[key]), dtype=ref.dtype) if raw[key] else torch.empty(0, dtype=ref.dtype)
        if flat.numel() != ref.numel:
            raise BadInputError(f"{path}: storage {key} holds {flat.numel()} values, the pickle says {ref.numel}")
        out[key] = flat
    return out


def _materialize(obj: Any, storages: dict[str, torch.Tensor], depth: int = 0) -> Any:
    if depth > 200:
        raise BadInputError("the model file nests containers too deeply")
    if isinstance(obj, LazyTensor):
        ref = obj.storage
        if ref.view is not None:
            root_key, offset, size = ref.view
            flat = storages[root_key][offset: offset + size]
        else:
            flat = storages[ref.key]
        extent = obj.offset + sum((s - 1) * st for s, st in zip(obj.size, obj.stride) if s > 0)
        if any(s == 0 for s in obj.size):
            return torch.empty(obj.size, dtype=flat.dtype)
        if obj.offset < 0 or extent >= flat.numel():
            raise BadInputError("a tensor in the model file points outside its storage (corrupt file)")
        return flat.as_strided(obj.size, obj.stride, obj.offset).clone()
    if isinstance(obj, ModuleRecord):
        obj.state = _materialize(obj.state, storages, depth + 1)
        return obj
    if isinstance(obj, dict):
        items = [(k, _materialize(v, storages, depth + 1)) for k, v in obj.items()]
        return type(obj)(items) if isinstance(obj, OrderedDict) else dict(items)
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialize(v, storages, depth + 1) for v in obj)
    return obj
