"""Property: graspaudit's tensors are torch.load(weights_only=True)'s, bit for bit, or the file is refused.

Random state dicts (dtypes, views, offsets, shared storages, non-contiguous and expanded tensors,
odd names, nested checkpoints) are saved in the zip and the legacy format, or written by hand
as legacy files with storage views, then optionally damaged at the byte level (entries
duplicated, renamed, hidden, bytes flipped, files cut). For every file graspaudit either
refuses with a one-line error (exit 3 or 4) or returns tensors equal to torch's; a file torch
wrote and nobody touched is never refused. A fixed-seed profile runs ~150 examples.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hostile_pickles as hp
from graspaudit.errors import GraspauditError
from graspaudit.modelfile.pickled import read
from graspaudit.plugins import get_registry

pytestmark = pytest.mark.filterwarnings("ignore:Detected pickle protocol")
PROFILE = settings(max_examples=150, derandomize=True, deadline=None, database=None,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                          HealthCheck.function_scoped_fixture])
DTYPES = [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64, torch.int32, torch.int16,
          torch.int8, torch.uint8, torch.bool]
NAMES = st.text(alphabet="abcXYZ._0189-", min_size=1, max_size=12)
_BITS = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}


def _base(dtype: torch.dtype, numel: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    if dtype.is_floating_point:
        return (torch.randn(numel, generator=g) * 10).to(dtype)
    if dtype == torch.bool:
        return torch.rand(numel, generator=g) > 0.5
    info = torch.iinfo(dtype)
    return torch.randint(max(info.min, -1000), min(info.max, 1000), (numel,), generator=g, dtype=torch.int64).to(dtype)


@st.composite
def tensors(draw, previous: list[torch.Tensor]) -> torch.Tensor:
    """One tensor, often a view: sliced, strided, transposed, expanded or sharing an earlier one's storage."""
    if previous and draw(st.booleans()) and draw(st.booleans()):
        other = draw(st.sampled_from(previous))
        if other.dim() and other.shape[0] > 1:
            return other[draw(st.integers(0, other.shape[0] - 1)):]
        return other
    dtype = draw(st.sampled_from(DTYPES))
    shape = tuple(draw(st.lists(st.integers(0, 4), max_size=3)))
    numel = 1
    for s in shape:
        numel *= s
    kind = draw(st.sampled_from(["plain", "offset", "step", "transpose", "expand", "scalar"]))
    seed = draw(st.integers(0, 2**16))
    if kind == "scalar":
        return _base(dtype, 1, seed).reshape(())
    if kind == "offset":
        extra = draw(st.integers(1, 5))
        return _base(dtype, numel + extra, seed)[extra:].reshape(shape)
    if kind == "step" and numel:
        return _base(dtype, numel * 2, seed)[::2].reshape(shape) if len(shape) <= 1 else \
            _base(dtype, numel * 2, seed).reshape(*shape[:-1], shape[-1] * 2)[..., ::2]
    if kind == "transpose" and len(shape) >= 2:
        return _base(dtype, numel, seed).reshape(shape[::-1]).transpose(0, -1)
    if kind == "expand" and shape:
        return _base(dtype, max(1, shape[-1]), seed)[: shape[-1]].expand(*shape) if shape[-1] else \
            _base(dtype, 0, seed).reshape(shape)
    return _base(dtype, numel, seed).reshape(shape)


@st.composite
def checkpoints(draw) -> Any:
    names = draw(st.lists(NAMES, min_size=1, max_size=6, unique=True))
    made: list[torch.Tensor] = []
    state = collections.OrderedDict()
    for name in names:
        t = draw(tensors(made))
        made.append(t)
        state[name] = t
    shape = draw(st.sampled_from(["bare", "checkpoint", "nested"]))
    if shape == "bare":
        return state
    extra = {"epoch": draw(st.integers(0, 100)), "loss": draw(st.floats(allow_nan=False, width=32)),
             "tags": draw(st.lists(NAMES, max_size=3))}
    if shape == "nested":
        extra["history"] = [dict(step=i, value=made[i % len(made)]) for i in range(draw(st.integers(0, 3)))]
    return {"state_dict": state, **extra}


def _flatten(obj: Any, where: str = "") -> dict[str, Any]:
    """Leaves by path, independently of graspaudit's own comparison."""
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            out.update(_flatten(value, f"{where}/{key}"))
        return out | {f"{where}/": list(obj)}
    if isinstance(obj, (list, tuple)):
        out = {f"{where}#": len(obj)}
        for i, value in enumerate(obj):
            out.update(_flatten(value, f"{where}[{i}]"))
        return out
    return {where: obj}


def assert_same(ours: Any, theirs: Any) -> None:
    a, b = _flatten(ours), _flatten(theirs)
    assert list(a) == list(b)
    for key in a:
        x, y = a[key], b[key]
        if isinstance(y, torch.Tensor):
            assert isinstance(x, torch.Tensor), key
            assert (x.dtype, tuple(x.shape)) == (y.dtype, tuple(y.shape)), key
            if y.numel():
                bits = _BITS[y.element_size()]
                assert torch.equal(x.detach().view(bits), y.detach().view(bits)), key
        else:
            assert x == y or (x != x and y != y), key


def graspaudit_reading(path: Path) -> tuple[Any, GraspauditError | None]:
    try:
        return read(path, get_registry()).obj, None
    except GraspauditError as exc:
        assert "\n" not in exc.one_line()
        assert int(exc.exit_code) in (3, 4), exc.one_line()
        return None, exc


def torch_reading(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - torch cannot read it: nothing to compare
        return None


def check(path: Path, untouched: bool) -> None:
    ours, refusal = graspaudit_reading(path)
    if untouched:
        assert refusal is None, refusal.one_line()
    if refusal is None:
        theirs = torch_reading(path)
        if theirs is not None:
            assert_same(ours, theirs)


@st.composite
def zip_damage(draw, entries: list[tuple[bytes, bytes, dict]]) -> bytes:
    """A torch zip rewritten with one of the tricks two readers may resolve differently."""
    kind = draw(st.sampled_from(["duplicate", "nul_twin", "case_twin", "count", "hide_first", "flip", "cut",
                                 "append", "deflate", "rename_prefix"]))
    entries = list(entries)
    storages = hp.storage_entries(entries) or [0]
    i = draw(st.sampled_from(storages))
    name, data, opts = entries[i]
    other = entries[draw(st.sampled_from(storages))][1]
    twin = other if len(other) == len(data) else bytes(len(data))
    if kind == "duplicate":
        entries.insert(draw(st.integers(0, len(entries))), (name, twin, {}))
    elif kind == "nul_twin":
        entries.append((name + b"\x00" + draw(st.binary(max_size=3)), twin, {}))
    elif kind == "case_twin":
        entries.append((name.upper(), twin, {}))
    elif kind == "hide_first":
        entries.insert(0, (name, twin, {}))
        return hp.raw_zip(entries, count=len(entries) - 1)
    elif kind == "deflate":
        entries = [(n, d, {"deflate": True}) for n, d, _ in entries]
    elif kind == "rename_prefix":
        entries[i] = (b"other/" + name.split(b"/", 1)[1], data, opts)
    raw = hp.raw_zip(entries, count=len(entries) + 1 if kind == "count" else None)
    if kind == "flip":
        at = draw(st.integers(0, len(raw) - 1))
        raw = raw[:at] + bytes([raw[at] ^ (1 << draw(st.integers(0, 7)))]) + raw[at + 1:]
    elif kind == "cut":
        raw = raw[:draw(st.integers(1, len(raw) - 1))]
    elif kind == "append":
        raw += draw(st.binary(min_size=1, max_size=30))
    return raw


@PROFILE
@given(obj=checkpoints(), legacy=st.booleans(), protocol=st.sampled_from([2, 2, 4, 5]), damage=st.data())
def test_graspaudit_reads_what_torch_reads(tmp_path_factory, obj, legacy, protocol, damage):
    folder = tmp_path_factory.mktemp("prop")
    path = folder / "model.pt"
    torch.save(obj, path, _use_new_zipfile_serialization=not legacy, pickle_protocol=protocol)
    check(path, untouched=True)
    if not damage.draw(st.booleans()):
        return
    if legacy:
        raw = path.read_bytes()
        if damage.draw(st.booleans()):
            at = damage.draw(st.integers(0, len(raw) - 1))
            raw = raw[:at] + bytes([raw[at] ^ 0xFF]) + raw[at + 1:]
        else:
            raw = raw[:damage.draw(st.integers(1, len(raw) - 1))]
    else:
        raw = damage.draw(zip_damage(hp.torch_zip_entries(path)))
    bad = folder / "damaged.pt"
    bad.write_bytes(raw)
    check(bad, untouched=False)


@settings(PROFILE, max_examples=30)
@given(layers=st.lists(st.tuples(st.integers(1, 4), st.integers(1, 3), st.booleans()), min_size=1, max_size=3),
       legacy=st.booleans(), seed=st.integers(0, 999))
def test_whole_model_pickles_give_the_modules_own_weights(tmp_path_factory, layers, legacy, seed):
    """torch.save(net) of torch.nn layers: the recorded state dict is the module's, bit for bit."""
    torch.manual_seed(seed)
    modules, channels = [], 2
    for out, kernel, norm in layers:
        modules.append(torch.nn.Conv2d(channels, out, kernel))
        if norm:
            modules.append(torch.nn.BatchNorm2d(out))
            modules[-1].running_mean.uniform_()
        modules.append(torch.nn.ReLU())
        channels = out
    net = torch.nn.Sequential(*modules)
    path = tmp_path_factory.mktemp("whole") / "net.pt"
    torch.save(net, path, _use_new_zipfile_serialization=not legacy)
    record, refusal = graspaudit_reading(path)
    assert refusal is None, refusal.one_line()
    assert_same(dict(record.state_dict()), dict(net.state_dict()))


@st.composite
def legacy_views(draw) -> tuple[Any, dict[str, torch.Tensor], bool]:
    """A hand-made legacy file whose tensors sit in storage views at random offsets; whether it
    stays inside torch's rules (views within their storage, one meaning per view key)."""
    numel = draw(st.integers(1, 24))
    dtype = draw(st.sampled_from([torch.float32, torch.int16, torch.float64]))
    root = _base(dtype, numel, draw(st.integers(0, 999)))
    storage_type = {torch.float32: torch.FloatStorage, torch.int16: torch.ShortStorage,
                    torch.float64: torch.DoubleStorage}[dtype]
    state = collections.OrderedDict()
    inside = True
    views: dict[str, tuple[int, int]] = {}
    for i in range(draw(st.integers(1, 4))):
        key = draw(st.sampled_from(["v0", "v1", "v2"]))
        if key in views and draw(st.booleans()):
            offset, size = views[key]
        elif draw(st.integers(0, 3)):  # mostly views inside their storage
            offset = draw(st.integers(0, numel))
            size = draw(st.integers(0, numel - offset))
        else:
            offset = draw(st.integers(0, numel + 2))
            size = draw(st.integers(0, numel + 2))
        inside &= offset + size <= numel and views.setdefault(key, (offset, size)) == (offset, size)
        length = draw(st.integers(0, 4))
        t_offset = draw(st.integers(0, 3))
        stride = draw(st.integers(0, 2))
        mark = hp.StorageMark(("storage", storage_type, "0", "cpu", numel, (key, offset, size)))
        state[f"t{i}"] = hp.tensor_ref(mark, t_offset, (length,), (stride,))
    return state, {"0": root}, inside


@PROFILE
@given(case=legacy_views())
def test_storage_views_match_torch(tmp_path_factory, case):
    state, storages, inside = case
    path = tmp_path_factory.mktemp("views") / "views.pth"
    path.write_bytes(hp.legacy_file(state, storages))
    ours, refusal = graspaudit_reading(path)
    theirs = torch_reading(path)
    if refusal is None:
        assert theirs is not None, "graspaudit read a file torch cannot"
        assert_same(ours, theirs)
    elif inside and theirs is not None and refusal.exit_code == 4:
        raise AssertionError(f"a view file torch reads alike was refused as ambiguous: {refusal.one_line()}")


def test_the_profile_is_fixed_and_sized():
    assert PROFILE.derandomize and 100 <= PROFILE.max_examples <= 200
