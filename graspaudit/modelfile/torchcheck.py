"""The weights graspaudit audits are the weights torch.load gives, bit for bit, or the file is refused.

graspaudit reads a model file with its own bounded reader; a robot reads it with
``torch.load``. Any difference between the two readings (an archive trick, a storage view
resolved another way, a reader bug) would let an audit pass one set of weights while the
robot runs another. So once graspaudit's own reading has succeeded (the file is then within
the limits and has no ambiguous parts), torch reads it too: with
``torch.load(weights_only=True)`` where torch can, else with torch's own container reader
and graspaudit's restricted unpickler (whole-model pickles, which ``weights_only`` refuses).
The two trees must match — names and structure, and each tensor's dtype, shape and bytes —
or the file is refused (exit 4) naming the first tensor that differs.
"""

from __future__ import annotations

import contextlib
import math
import pickle
import types
import warnings
from collections import OrderedDict
from typing import Any, Iterator

import torch

from graspaudit.errors import UnsafeModelError
from graspaudit.limits import current_limits
from graspaudit.modelfile.safepickle import SAFE_GLOBALS, TRUST_HINT, ModuleRecord, is_module_class
from graspaudit.modelfile.torchzip import AMBIGUOUS_HINT

_GROUPS = ("_parameters", "_buffers", "_modules")
_BITS = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}


def check_same_weights(path: str, ours: Any, module_classes: frozenset[str]) -> None:
    """Refuse ``path`` (exit 4) if torch.load reads other tensors than ``ours``."""
    theirs, how = torch_reading(path, module_classes)
    if how is None:
        return  # torch cannot read the file at all, so no robot runs other weights from it
    where = _first_difference(ours, theirs)
    if where is not None:
        raise UnsafeModelError(f"{path}: {how} reads different weights than graspaudit audits ({where})",
                               hint=AMBIGUOUS_HINT)


def torch_reading(path: str, module_classes: frozenset[str]) -> tuple[Any, str | None]:
    """What torch makes of the file, and how it was read (None: torch cannot read it)."""
    with _quiet():
        try:
            return torch.load(path, map_location="cpu", weights_only=True), "torch.load(weights_only=True)"
        except Exception:  # noqa: BLE001 - whatever torch refuses, the second reading below decides
            pass
        try:
            return (torch.load(path, map_location="cpu", weights_only=False, pickle_module=_pickle_module(module_classes)),
                    "torch.load")
        except UnsafeModelError:
            raise
        except Exception:  # noqa: BLE001 - torch itself cannot read the file
            return None, None


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def _pickle_module(module_classes: frozenset[str]) -> types.SimpleNamespace:
    """A ``pickle_module`` for torch.load whose unpickler builds torch's own tensors but records
    modules and refuses every other global, as graspaudit's reader does."""
    import torch._utils as tu

    real = {("collections", "OrderedDict"): OrderedDict, ("torch._utils", "_rebuild_tensor_v2"): tu._rebuild_tensor_v2,
            ("torch._utils", "_rebuild_tensor"): tu._rebuild_tensor,
            ("torch._utils", "_rebuild_parameter"): tu._rebuild_parameter,
            ("torch._utils", "_rebuild_parameter_with_state"): tu._rebuild_parameter_with_state,
            ("builtins", "set"): set, ("__builtin__", "set"): set, ("builtins", "frozenset"): frozenset,
            ("torch", "Size"): torch.Size}
    assert set(real) <= SAFE_GLOBALS
    records: dict[str, type] = {}

    class Unpickler(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> Any:
            if (module, name) in real:
                return real[(module, name)]
            qualname = f"{module}.{name}"
            if is_module_class(qualname, module_classes):
                if qualname not in records:
                    records[qualname] = type(name, (ModuleRecord,), {"qualname": qualname})
                return records[qualname]
            raise UnsafeModelError(f"{qualname!r}: torch.load would read a global graspaudit's reading did not "
                                   "see", hint=TRUST_HINT, globals_=[qualname])

    def load(file: Any, **kwargs: Any) -> Any:
        return Unpickler(file, **kwargs).load()

    return types.SimpleNamespace(__name__="graspaudit_restricted_pickle", Unpickler=Unpickler, load=load,
                                 Pickler=pickle.Pickler, UnpicklingError=pickle.UnpicklingError)


def _first_difference(ours: Any, theirs: Any) -> str | None:
    """Where two readings first differ (a tensor's name and what differs), or None."""
    seen: set[tuple[int, int]] = set()
    todo: list[tuple[str, Any, Any, int]] = [("", ours, theirs, 0)]
    limit = current_limits().pickle_nesting + 8
    while todo:
        where, a, b, depth = todo.pop()
        if depth > limit:
            return f"{where or 'the top'} nests too deeply to compare"
        if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
            why = _tensor_difference(a, b)
            if why:
                return f"tensor {where or '(top)'}: {why}"
            continue
        pair = (id(a), id(b))
        if pair in seen:
            continue
        seen.add(pair)
        if isinstance(a, ModuleRecord) or isinstance(b, ModuleRecord):
            if not (isinstance(a, ModuleRecord) and isinstance(b, ModuleRecord)) or a.qualname != b.qualname:
                return f"{where or 'the model'} is {_kind(a)} for graspaudit but {_kind(b)} for torch"
            a, b = a.state, b.state
            prefix = f"{where}." if where else ""
            if set(a) != set(b):
                return f"module {where or '(top)'} has other state entries"
            for key in reversed(list(a)):
                if key in _GROUPS and isinstance(a[key], dict) and isinstance(b[key], dict):
                    if list(a[key]) != list(b[key]):
                        return f"module {where or '(top)'} has other {key[1:]}"
                    for name in reversed(list(a[key])):
                        todo.append((prefix + name, a[key][name], b[key][name], depth + 1))
                else:
                    todo.append((f"{prefix}<{key}>", a[key], b[key], depth + 1))
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            if list(a) != list(b):
                return f"{where or 'the top'} has other keys ({_keys_differ(a, b)})"
            prefix = f"{where}." if where else ""
            for key in reversed(list(a)):
                todo.append((f"{prefix}{key}", a[key], b[key], depth + 1))
            continue
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
            if (type(a) is list) != (type(b) is list) or len(a) != len(b):
                return f"{where or 'the top'} is {_kind(a)} of {len(a)} for graspaudit, {_kind(b)} of {len(b)} for torch"
            for i in reversed(range(len(a))):
                todo.append((f"{where}[{i}]", a[i], b[i], depth + 1))
            continue
        if not _same_value(a, b):
            return f"{where or 'the top'} is {_short(a)} for graspaudit but {_short(b)} for torch"
    return None


def _tensor_difference(a: Any, b: Any) -> str | None:
    if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)):
        return f"{_kind(a)} for graspaudit, {_kind(b)} for torch"
    if a.dtype != b.dtype:
        return f"dtype {a.dtype} for graspaudit, {b.dtype} for torch"
    if tuple(a.shape) != tuple(b.shape):
        return f"shape {tuple(a.shape)} for graspaudit, {tuple(b.shape)} for torch"
    if a.numel() == 0:
        return None
    bits = _BITS[a.element_size()]
    if not torch.equal(a.detach().view(bits), b.detach().view(bits)):
        return "other values"
    return None


def _same_value(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (set, frozenset)) and isinstance(b, (set, frozenset)):
        return a == b
    try:
        return type(a) is type(b) and bool(a == b)
    except Exception:  # noqa: BLE001 - values that cannot be compared are different
        return False


def _kind(value: Any) -> str:
    if isinstance(value, ModuleRecord):
        return f"module {value.qualname}"
    return f"a {type(value).__name__}"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _keys_differ(a: dict, b: dict) -> str:
    only_a = [k for k in a if k not in b][:2]
    only_b = [k for k in b if k not in a][:2]
    if only_a or only_b:
        return f"graspaudit only: {only_a}, torch only: {only_b}"
    return "in another order"
