"""The pickle reader audits exactly what torch.load gives, and is bounded (issue #27).

Every file of tests/hostile_pickles.py must be refused with its documented exit code and one
error line; the SEMBA-poisoned reference model hidden behind an archive trick must be refused
rather than audited as the clean weights a naive reader sees; storage views are counted as
torch counts them; the stand-ins cannot be changed by a file; the allowed globals are pinned.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import hostile_pickles as hp
from graspaudit.cli import build_app
from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.exitcodes import ExitCode
from graspaudit.limits import LimitExceeded, limits_overridden
from graspaudit.modelfile import load_model
from graspaudit.modelfile import safepickle, torchpickle
from graspaudit.modelfile.pickled import read
from graspaudit.modelfile.safepickle import NN_CLASSES, SAFE_GLOBALS, RestrictedUnpickler, pickle_globals
from graspaudit.plugins import get_registry

ERROR_PREFIX = "graspaudit: error:"


@pytest.fixture(scope="module")
def app():
    return build_app()


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hostile_pickles")
    marker = folder / "MARKER"
    return hp.build(folder / "files", marker), marker


def invoke(app, args: list[str]):
    return CliRunner(env={"GRASPAUDIT_DEBUG": None}).invoke(app, args)


def one_error_line(result) -> str:
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(ERROR_PREFIX), result.stderr
    return lines[0]


def semba_state() -> dict[str, torch.Tensor]:
    return torch.load(hp.SEMBA, map_location="cpu", weights_only=True)["state_dict"]


def clean_state() -> dict[str, torch.Tensor]:
    return torch.load(hp.CLEAN, map_location="cpu", weights_only=True)["state_dict"]


# ---------------------------------------------------------------- the corpus


def test_every_hostile_pickle_gets_its_exit_code_and_one_line(app, corpus):
    cases, marker = corpus
    assert len(cases) >= 30 and len({c.name for c in cases}) == len(cases)
    wrong = []
    for case in cases:
        result = invoke(app, case.argv)
        line = one_error_line(result)
        if result.exit_code != case.exit_code or case.says.lower() not in line.lower():
            wrong.append((case.name, result.exit_code, case.exit_code, line[:200]))
    assert not wrong, wrong
    assert not marker.exists(), "a payload ran"


def test_bombs_are_as_small_as_described(corpus):
    cases, _ = corpus
    sizes = {c.name: Path(c.argv[1]).stat().st_size for c in cases if c.bomb}
    assert sizes["zip-bomb-data-pkl"] < 400_000
    assert sizes["memo-index"] < 491
    assert sizes["nested-references"] < 1400
    assert sizes["stride-0-tensor"] < 604
    assert all(case.exit_code == ExitCode.BAD_INPUT for case in cases if case.bomb)


def test_zip_bomb_really_decompresses_to_hundreds_of_megabytes(corpus):
    """Positive control: the 400 KB file does declare a data.pkl of ~400 MB, all NONE/POP."""
    cases, _ = corpus
    path = next(Path(c.argv[1]) for c in cases if c.name == "zip-bomb-data-pkl")
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("a/data.pkl")
        with zf.open(info) as stream:
            head = stream.read(1 << 20)
    assert info.file_size > 390_000_000 and head[:4] == b"\x80\x02N0"


def test_memo_bomb_is_refused_by_the_scan_before_any_unpickler(monkeypatch, corpus):
    cases, _ = corpus
    path = next(Path(c.argv[1]) for c in cases if c.name == "memo-index")
    monkeypatch.setattr(torchpickle.RestrictedUnpickler, "load", lambda self: pytest.fail("unpickler ran"))
    with pytest.raises(LimitExceeded) as info:
        read(path, get_registry())
    assert info.value.limit == "pickle_memo"


def test_a_raised_limit_lets_the_nested_file_through_to_the_next_check(corpus):
    """The limits are what refuses them: raised, the nested-reference file is read (linearly,
    each shared list once) and refused only because it holds no model."""
    cases, _ = corpus
    path = next(Path(c.argv[1]) for c in cases if c.name == "nested-references")
    with limits_overridden(pickle_nesting=200):
        with pytest.raises(BadInputError) as info:
            load_model(path)
    assert not isinstance(info.value, LimitExceeded) and "holds list" in info.value.message


def test_pickle_globals_is_one_bounded_pass():
    bomb = b"\x80\x02" + b"N0" * 600_000 + b"N."
    with limits_overridden(pickle_opcodes=1_000_000):
        with pytest.raises(LimitExceeded) as info:
            pickle_globals(bomb)
    assert info.value.limit == "pickle_opcodes"
    with limits_overridden(pickle_opcodes=1_300_000):
        assert pickle_globals(bomb) == []


def test_every_command_refuses_a_malformed_tensor_with_one_line(app, corpus, tmp_path):
    cases, _ = corpus
    path = next(Path(c.argv[1]) for c in cases if c.name == "negative-stride")
    rgb, depth = _scene(tmp_path)
    for argv in (["predict", str(path), "--rgb", str(rgb), "--depth", str(depth)], ["scan", str(path)],
                 ["gate", str(path)]):
        result = invoke(app, argv)
        line = one_error_line(result)
        assert result.exit_code == ExitCode.BAD_INPUT and "negative" in line, (argv[0], line)


def _scene(folder: Path) -> tuple[Path, Path]:
    import cv2
    import numpy as np

    rgb, depth = folder / "rgb.png", folder / "depth.tiff"
    cv2.imwrite(str(rgb), np.zeros((224, 224, 3), np.uint8))
    cv2.imwrite(str(depth), np.full((224, 224), 0.6, np.float32))
    return rgb, depth


# ---------------------------------------------------------------- one reading of the weights


@pytest.mark.parametrize("trick", hp.SEMBA_TRICKS)
def test_semba_model_hidden_by_an_archive_trick_is_refused(app, tmp_path, trick):
    path = tmp_path / f"hidden-{trick}.pt"
    path.write_bytes(hp.semba_hidden(trick))
    # positive controls: torch.load gives the poisoned weights, a zipfile reader the clean ones
    robot = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    poisoned, clean = semba_state(), clean_state()
    # miniz looks duplicates up by binary search, so torch gets some of each there
    assert all(torch.equal(robot[k], poisoned[k]) or torch.equal(robot[k], clean[k]) for k in poisoned)
    assert any(torch.equal(robot[k], poisoned[k]) and not torch.equal(robot[k], clean[k]) for k in poisoned)
    if trick != "duplicate":
        assert all(torch.equal(robot[k], poisoned[k]) for k in poisoned)
    with zipfile.ZipFile(path) as zf, zipfile.ZipFile(hp.CLEAN) as zc, zipfile.ZipFile(hp.SEMBA) as zs:
        naive = zf.read("archive/data/0")
        assert naive == zc.read("ggcnn-rgbd-clean/data/0") != zs.read("ggcnn-rgbd-semba25/data/0")
    for argv in (["inspect", str(path)], ["gate", str(path)]):
        result = invoke(app, argv)
        line = one_error_line(result)
        assert result.exit_code == ExitCode.UNSAFE_MODEL, (argv, line)
    with pytest.raises(UnsafeModelError):
        load_model(path)


def test_storage_views_count_from_the_view_as_torch_counts(tmp_path):
    """The SEMBA weights stored after the clean ones in one storage, reached through a view:
    graspaudit audits what torch gives (the poisoned weights), not the clean ones at the start."""
    poisoned, clean = semba_state(), clean_state()
    names = list(poisoned)
    flat_clean = torch.cat([clean[k].reshape(-1).float() for k in names])
    flat_poisoned = torch.cat([poisoned[k].reshape(-1).float() for k in names])
    n = flat_clean.numel()
    view = hp.StorageMark(("storage", torch.FloatStorage, "0", "cpu", 2 * n, ("1", n, n)))
    state, at = collections.OrderedDict(), 0
    for k in names:
        t = poisoned[k]
        state[k] = hp.tensor_ref(view, at, tuple(t.shape), tuple(torch.empty(t.shape).stride()))
        at += t.numel()
    native = torch.load(hp.SEMBA, map_location="cpu", weights_only=True)
    obj = {**{k: native[k] for k in ("graspaudit_model", "architecture", "arch_kwargs", "contract")},
           "name": "views", "info": {}, "state_dict": state}
    path = tmp_path / "views.pt"
    path.write_bytes(hp.legacy_file(obj, {"0": torch.cat([flat_clean, flat_poisoned])}))
    robot = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    assert all(torch.equal(robot[k].float(), poisoned[k].float()) for k in names)
    model = load_model(path)
    audited = model.module.state_dict()
    assert all(torch.equal(audited[k].float(), poisoned[k].float()) for k in names)


def test_a_reading_torch_disagrees_with_is_refused_naming_the_tensor(tmp_path, monkeypatch):
    """If graspaudit's reader ever resolved a tensor differently, the cross-check names it."""
    path = tmp_path / "plain.pt"
    torch.save({"a": torch.zeros(3), "b": torch.arange(4.0)}, path)
    real = torchpickle._tensor

    def off_by_one(obj, *args):
        t = real(obj, *args)
        return t + 1 if tuple(t.shape) == (4,) else t

    monkeypatch.setattr(torchpickle, "_tensor", off_by_one)
    with pytest.raises(UnsafeModelError) as info:
        read(path, get_registry())
    assert "tensor b: other values" in info.value.message


# ---------------------------------------------------------------- stand-ins and allowed globals


def test_allowed_globals_are_exactly_these():
    expected = {
        ("collections", "OrderedDict"), ("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_tensor"),
        ("torch._utils", "_rebuild_parameter"), ("torch._utils", "_rebuild_parameter_with_state"),
        ("builtins", "set"), ("__builtin__", "set"), ("builtins", "frozenset"), ("torch", "Size"),
        *[("torch", f"{kind}Storage") for kind in ("Float", "Double", "Half", "BFloat16", "Long", "Int", "Short",
                                                   "Char", "Byte", "Bool")],
    }
    assert SAFE_GLOBALS == expected
    unpickler = RestrictedUnpickler(io.BytesIO(b""), module_classes=frozenset())
    allowed = set(unpickler._callables) | {("torch", n) for n in safepickle._STORAGE_DTYPES}
    assert allowed == expected
    assert NN_CLASSES == {
        "Conv1d", "Conv2d", "Conv3d", "ConvTranspose1d", "ConvTranspose2d", "BatchNorm1d", "BatchNorm2d",
        "InstanceNorm2d", "GroupNorm", "LayerNorm", "Dropout", "Dropout2d", "ReLU", "LeakyReLU", "ELU", "GELU",
        "Sigmoid", "Tanh", "Identity", "Sequential", "ModuleList", "ModuleDict", "MaxPool2d", "AvgPool2d",
        "AdaptiveAvgPool2d", "Upsample", "UpsamplingBilinear2d", "UpsamplingNearest2d", "Linear", "Flatten"}


@pytest.mark.parametrize("module,name", [
    ("builtins", "getattr"), ("__builtin__", "getattr"), ("builtins", "eval"), ("builtins", "__import__"),
    ("operator", "attrgetter"), ("functools", "partial"), ("copyreg", "_reconstructor"), ("torch", "load"),
    ("torch._utils", "_rebuild_from_type_v2"), ("torch.nn.modules.conv", "os"), ("collections", "namedtuple"),
])
def test_gadget_globals_are_refused(module, name):
    unpickler = RestrictedUnpickler(io.BytesIO(b""), module_classes=frozenset({"models.ggcnn.GGCNN"}))
    with pytest.raises(UnsafeModelError):
        unpickler.find_class(module, name)


def test_build_on_a_stand_in_is_refused_and_changes_nothing(tmp_path):
    data = b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\nN}X\x0c\x00\x00\x00__defaults__(K\x07ts\x86b0}."

    class Permissive(pickle.Unpickler):
        def find_class(self, module, name):
            return safepickle._rebuild_parameter  # a stand-in, as a naive allow-list would return it

    before = safepickle._rebuild_parameter.__defaults__
    try:  # positive control: a plain unpickler lets BUILD set the stand-in's defaults
        Permissive(io.BytesIO(data)).load()
        assert safepickle._rebuild_parameter.__defaults__ == (7,)
    finally:
        safepickle._rebuild_parameter.__defaults__ = before
    path = tmp_path / "build.pt"
    path.write_bytes(hp.minimal_zip(data))
    with pytest.raises(UnsafeModelError, match="BUILD"):
        read(path, get_registry())
    assert safepickle._rebuild_parameter.__defaults__ == before
    assert safepickle._rebuild_tensor.__defaults__ is None


def test_storage_keys_pickle_goes_through_the_restricted_unpickler(tmp_path):
    """The mutant that read the storage keys with plain pickle.load would run this payload."""
    marker = tmp_path / "MARKER"
    root = hp.StorageMark(("storage", torch.FloatStorage, "0", "cpu", 4, None))
    path = tmp_path / "keys.pth"
    path.write_bytes(hp.legacy_file({"w": hp.tensor_ref(root, 0, (4,), (1,))}, {"0": torch.arange(4.0)},
                                    key_pickle=hp.os_system_pickle(marker)))
    with pytest.raises(UnsafeModelError) as info:
        read(path, get_registry())
    assert info.value.globals == [f"{__import__('os').system.__module__}.system"]
    assert not marker.exists()


def test_legacy_reader_lists_the_globals_of_every_pickle(tmp_path):
    root = hp.StorageMark(("storage", torch.FloatStorage, "0", "cpu", 4, None))
    path = tmp_path / "plain.pth"
    path.write_bytes(hp.legacy_file({"w": hp.tensor_ref(root, 0, (4,), (1,))}, {"0": torch.arange(4.0)}))
    contents = read(path, get_registry())
    assert contents.globals == ["collections.OrderedDict", "torch.FloatStorage", "torch._utils._rebuild_tensor_v2"]
    assert torch.equal(contents.obj["w"], torch.arange(4.0))


def test_a_legacy_pickle_that_is_also_a_tar_archive_is_refused(tmp_path):
    """torch.load reads a file as the old tar format first; graspaudit would read the pickles."""
    path = tmp_path / "polyglot.pt"
    path.write_bytes(hp.tar_polyglot())
    with pytest.raises(RuntimeError, match="tar"):  # positive control: torch takes it for a tar archive
        torch.load(path, map_location="cpu", weights_only=True)
    assert not zipfile.is_zipfile(path)
    with pytest.raises(UnsafeModelError, match="tar archive"):
        read(path, get_registry())


def test_a_state_dict_that_is_also_a_torchscript_archive_is_refused(tmp_path):
    """torch.load(weights_only=False) hands an archive with constants.pkl to torch.jit.load."""
    entries = hp.torch_zip_entries(hp.CLEAN)
    path = tmp_path / "twin.pt"
    path.write_bytes(hp.raw_zip(entries + [(b"archive/constants.pkl", pickle.dumps(()), {})]))
    with pytest.raises(UnsafeModelError, match="TorchScript"):
        read(path, get_registry())
