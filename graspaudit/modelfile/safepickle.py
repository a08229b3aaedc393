"""Unpickling torch pickles without importing or running anything they name.

A pickle can name any importable callable and have the unpickler call it; that is how
``torch.load`` can run ``os.system``. Here every global a file names goes through
:class:`RestrictedUnpickler.find_class`, which answers only with inert stand-ins:
tensor rebuilders that record (and check) arguments, storage markers resolved as torch
resolves them, and :class:`ModuleRecord` for ``torch.nn`` layers and the architecture
classes the registry knows. Anything else is refused with an :class:`UnsafeModelError`
naming the global. The stand-ins are bound methods or per-reading classes, so nothing a
file does outlives its reading. graspaudit.modelfile.torchpickle reads the containers.
"""

from __future__ import annotations

import pickle
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import torch

from graspaudit.errors import BadInputError, GraspauditError, UnsafeModelError
from graspaudit.limits import LimitExceeded, current_limits
from graspaudit.modelfile.pickle_scan import stream_globals
from graspaudit.modelfile.torchzip import AMBIGUOUS_HINT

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
