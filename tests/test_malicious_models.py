"""Model files whose unpickling would run code: graspaudit must refuse every one of them.

Every payload, if unpickled for real, creates a marker file (the positive controls below
prove that it does). Through every command that opens a model, and through the library,
graspaudit must refuse the file with exit code UNSAFE_MODEL, one error line that names
the global the pickle really contains, no traceback, and no marker afterwards.
"""

from __future__ import annotations

import builtins
import collections
import json
import os
import pickle
import pickletools
import runpy
import shlex
import shutil
import subprocess
import sys
import textwrap
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from graspaudit.cli import build_app
from graspaudit.errors import UnsafeModelError
from graspaudit.exitcodes import ExitCode
from graspaudit.modelfile import load_model
from graspaudit.modelfile.safepickle import LEGACY_MAGIC, pickle_globals

ERROR_PREFIX = "graspaudit: error:"
#: the name ``pickle`` writes for ``os.system`` (``posix.system`` on Linux)
OS_SYSTEM = f"{os.system.__module__}.system"


# ---------------------------------------------------------------- payloads


class _Call:
    """Pickles as ``func(*args)``: the unpickler calls ``func`` when it loads it."""

    def __init__(self, func: Callable, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _touch(marker: Path) -> str:
    return f"touch {shlex.quote(str(marker))}"


def _su(text: str) -> bytes:
    """SHORT_BINUNICODE of ``text``."""
    raw = text.encode()
    assert len(raw) < 256
    return b"\x8c" + bytes([len(raw)]) + raw


def _bu(text: str) -> bytes:
    """BINUNICODE of ``text`` (any length)."""
    raw = text.encode()
    return b"X" + len(raw).to_bytes(4, "little") + raw


def _os_system(marker: Path) -> bytes:
    return pickle.dumps(_Call(os.system, _touch(marker)), protocol=2)


def _exec(marker: Path) -> bytes:
    return pickle.dumps(_Call(builtins.exec, f"open({str(marker)!r}, 'w').write('pwned')"), protocol=3)


def _exec_py2_name(marker: Path) -> bytes:
    # protocol 2 writes builtins as the Python 2 name "__builtin__" (fix_imports)
    return pickle.dumps(_Call(builtins.exec, f"open({str(marker)!r}, 'w').write('pwned')"), protocol=2)


def _popen(marker: Path) -> bytes:
    return pickle.dumps(_Call(subprocess.Popen, ["touch", str(marker)]), protocol=3)


def _runpy_run_path(marker: Path) -> bytes:
    script = marker.parent / "payload_script.py"
    script.write_text(f"open({str(marker)!r}, 'w').write('pwned')\n")
    return pickle.dumps(_Call(runpy.run_path, str(script)), protocol=3)


def _runpy_run_code(marker: Path) -> bytes:
    return pickle.dumps(_Call(runpy._run_code, f"open({str(marker)!r}, 'w').write('pwned')", {}), protocol=3)


def _nested(marker: Path) -> bytes:
    # a harmless-looking state dict; one value's __reduce__ is the attack
    state = collections.OrderedDict([("conv1.weight", [0.0, 0.5, 1.0]), ("conv1.bias", [0.0]),
                                     ("bn1.num_batches_tracked", _Call(os.system, _touch(marker))),
                                     ("epoch", 30)])
    return pickle.dumps(state, protocol=2)


def _stack_global(marker: Path) -> bytes:
    data = pickle.dumps(_Call(os.system, _touch(marker)), protocol=4)
    assert any(op.name == "STACK_GLOBAL" for op, _, _ in pickletools.genops(data))
    return data


def _inst_protocol0(marker: Path) -> bytes:
    # MARK, the argument, then INST "os system": protocol 0 builds os.system(arg)
    cmd = _touch(marker)
    assert "\n" not in cmd and "\\" not in cmd
    data = b"(" + b"V" + cmd.encode("raw_unicode_escape") + b"\n" + b"ios\nsystem\n."
    assert [op.name for op, _, _ in pickletools.genops(data)] == ["MARK", "UNICODE", "INST", "STOP"]
    return data


def _memo_hidden(marker: Path) -> bytes:
    # "os" and "system" are memoized, dropped, a decoy string pushed, then fetched back
    # by BINGET for STACK_GLOBAL: the global's name never sits next to the call
    return (b"\x80\x04" + _su("os") + b"q\x00" + _su("system") + b"q\x01" + b"00"
            + _su("collections") + b"0" + b"h\x00h\x01\x93" + _bu(_touch(marker)) + b"\x85R.")


def _memo_desync(marker: Path) -> bytes:
    # as _memo_hidden, but an (unnamed) empty dict is memoized first, so a listing that
    # counts only string memo entries looks up the wrong slots
    return (b"\x80\x04" + b"}\x94" + b"0" + _su("os") + b"\x94" + _su("system") + b"\x94" + b"00"
            + b"h\x01h\x02\x93" + _bu(_touch(marker)) + b"\x85R.")


def _stack_decoy(marker: Path) -> bytes:
    # "os", "system", then a decoy string that is popped again before STACK_GLOBAL: a
    # listing that takes the last two strings seen, not the top of the stack, is fooled
    data = (b"\x80\x04" + _su("os") + _su("system") + _su("collections") + b"0" + b"\x93"
            + _bu(_touch(marker)) + b"\x85R.")
    assert [op.name for op, _, _ in pickletools.genops(data)][3:6] == ["SHORT_BINUNICODE", "POP", "STACK_GLOBAL"]
    return data


@dataclass(frozen=True)
class Variant:
    name: str
    build: Callable[[Path], bytes]
    refused: str  # the global the pickle actually names
    asynchronous: bool = False  # the payload's effect may land after the call returns


VARIANTS = [
    Variant("os_system", _os_system, OS_SYSTEM),
    Variant("builtins_exec", _exec, "builtins.exec"),
    Variant("builtins_exec_py2_name", _exec_py2_name, "__builtin__.exec"),
    Variant("subprocess_popen", _popen, "subprocess.Popen", asynchronous=True),
    Variant("runpy_run_path", _runpy_run_path, "runpy.run_path"),
    Variant("runpy_run_code", _runpy_run_code, "runpy._run_code"),
    Variant("nested_reduce_in_state_dict", _nested, OS_SYSTEM),
    Variant("stack_global", _stack_global, OS_SYSTEM),
    Variant("inst_protocol0", _inst_protocol0, "os.system"),
    Variant("memo_hidden", _memo_hidden, "os.system"),
    Variant("memo_desync", _memo_desync, "os.system"),
    Variant("stack_decoy", _stack_decoy, "os.system"),
]
VARIANT_IDS = [v.name for v in VARIANTS]


# ---------------------------------------------------------------- containers


def _legacy_header() -> bytes:
    sys_info = {"protocol_version": 1001, "little_endian": True, "type_sizes": {"short": 2, "int": 4, "long": 4}}
    return pickle.dumps(LEGACY_MAGIC, protocol=2) + pickle.dumps(1001, protocol=2) + pickle.dumps(sys_info, protocol=2)


def legacy_container(payload: bytes) -> bytes:
    """torch's legacy format: magic, protocol, sys_info pickles, the payload, storage keys."""
    return _legacy_header() + payload + pickle.dumps([], protocol=2)


def legacy_container_evil_sys_info(payload: bytes) -> bytes:
    """The legacy format with the payload in the sys_info slot, before any model data."""
    return (pickle.dumps(LEGACY_MAGIC, protocol=2) + pickle.dumps(1001, protocol=2) + payload
            + pickle.dumps({}, protocol=2) + pickle.dumps([], protocol=2))


def write_zip_container(path: Path, payload: bytes) -> Path:
    """torch's zip format, as torch.save writes it: archive/data.pkl, version, byteorder."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("archive/data.pkl", payload)
        zf.writestr("archive/version", "3\n")
        zf.writestr("archive/byteorder", "little")
    return path


def write_model(tmp_path: Path, variant: Variant, container: str) -> tuple[Path, Path]:
    """The malicious model file and the marker its payload would create."""
    marker = tmp_path / "MARKER"
    payload = variant.build(marker)
    if container == "zip":
        path = write_zip_container(tmp_path / f"{variant.name}.pt", payload)
    else:
        path = tmp_path / f"{variant.name}.pth"
        path.write_bytes(legacy_container(payload))
    assert not marker.exists()
    return path, marker


def marker_absent(marker: Path, variant: Variant | None = None) -> bool:
    if variant is not None and variant.asynchronous:
        time.sleep(0.3)  # give a wrongly started child process time to land
    return not marker.exists()


# ---------------------------------------------------------------- CLI helpers


@pytest.fixture(scope="module")
def app():
    return build_app()


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Path]:
    """A 224x224 uint8 RGB PNG and a float32 depth TIFF in metres."""
    folder = tmp_path_factory.mktemp("scene")
    rng = np.random.default_rng(7)
    rgb, depth = folder / "rgb.png", folder / "depth.tiff"
    assert cv2.imwrite(str(rgb), rng.integers(0, 256, (224, 224, 3), dtype=np.uint8))
    assert cv2.imwrite(str(depth), (0.6 + 0.05 * rng.random((224, 224))).astype(np.float32))
    return rgb, depth


COMMANDS = {
    "inspect": lambda model, scene: ["inspect", str(model)],
    "inspect_json": lambda model, scene: ["inspect", str(model), "--json"],
    "predict": lambda model, scene: ["predict", str(model), "--rgb", str(scene[0]), "--depth", str(scene[1])],
}


def invoke(app, args: list[str]):
    return CliRunner(env={"GRASPAUDIT_DEBUG": None}).invoke(app, args)


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(ERROR_PREFIX)]


def assert_refused(result, refused: str, command: str) -> None:
    """Exit 4, exactly one error line (on stderr) naming ``refused``, no traceback."""
    assert result.exit_code == ExitCode.UNSAFE_MODEL, (result.exit_code, result.output)
    # an exception that escaped the command would be swallowed by CliRunner: none may
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    lines = error_lines(result.output)
    assert len(lines) == 1, result.output
    assert error_lines(result.stderr) == lines, "the error line belongs on stderr"
    assert f"'{refused}'" in lines[0], lines[0]
    if command == "inspect_json":
        info = json.loads(result.stdout)
        assert info["kind"] == "refused"
        assert refused in info["refused_globals"]
        assert "parameters" not in info and "contract" not in info


# ---------------------------------------------------------------- positive controls


def _run_python(code: str, cwd: Path, stdin: bytes = b"", timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONSTARTUP"}
    return subprocess.run([sys.executable, "-c", code], input=stdin, cwd=cwd, capture_output=True,
                          timeout=timeout, env=env)


def _wait_for(marker: Path, seconds: float = 10.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if marker.exists():
            return True
        time.sleep(0.05)
    return marker.exists()


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_positive_control_payload_really_runs(variant: Variant, tmp_path: Path):
    """pickle.loads of the raw payload does create the marker, so the payloads are real."""
    marker = tmp_path / "MARKER"
    payload = variant.build(marker)
    proc = _run_python("import pickle, sys; pickle.loads(sys.stdin.buffer.read())", tmp_path, stdin=payload)
    assert proc.returncode == 0, proc.stderr.decode()
    assert _wait_for(marker), f"the {variant.name} payload did not create its marker"


def test_positive_control_torch_load_runs_both_containers(tmp_path: Path):
    """torch.load(weights_only=False) runs the payload in both containers, so the refusal
    below is graspaudit's doing, not a file torch could not read either."""
    markers = {}
    for container in ("legacy", "zip", "legacy_sys_info"):
        folder = tmp_path / container
        folder.mkdir()
        marker = folder / "MARKER"
        payload = _os_system(marker)
        path = folder / "model.pt"
        if container == "zip":
            write_zip_container(path, payload)
        elif container == "legacy":
            path.write_bytes(legacy_container(payload))
        else:
            path.write_bytes(legacy_container_evil_sys_info(payload))
        markers[container] = (path, marker)
    code = textwrap.dedent("""
        import sys, torch
        for path in sys.argv[1:]:
            try:
                torch.load(path, map_location="cpu", weights_only=False)
            except Exception as exc:  # the payload has run by the time torch notices
                print(path, type(exc).__name__, exc)
    """)
    proc = subprocess.run([sys.executable, "-c", code, *(str(p) for p, _ in markers.values())],
                          cwd=tmp_path, capture_output=True, timeout=180)
    assert proc.returncode == 0, proc.stderr.decode()
    for container, (_, marker) in markers.items():
        assert marker.exists(), f"torch.load did not run the payload in the {container} container"


# ---------------------------------------------------------------- the refusals


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("container", ["legacy", "zip"])
@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_cli_refuses_malicious_model(app, scene, tmp_path: Path, variant: Variant, container: str, command: str):
    path, marker = write_model(tmp_path, variant, container)
    result = invoke(app, COMMANDS[command](path, scene))
    assert_refused(result, variant.refused, command)
    assert marker_absent(marker, variant), f"{variant.name} ran its payload"


@pytest.mark.parametrize("command", list(COMMANDS))
def test_cli_refuses_payload_in_legacy_sys_info(app, scene, tmp_path: Path, command: str):
    """The payload sits before the model data, in the legacy header's sys_info pickle."""
    marker = tmp_path / "MARKER"
    path = tmp_path / "header.pth"
    path.write_bytes(legacy_container_evil_sys_info(_os_system(marker)))
    result = invoke(app, COMMANDS[command](path, scene))
    assert_refused(result, OS_SYSTEM, command)
    assert marker_absent(marker)


@pytest.mark.parametrize("container", ["legacy", "zip"])
@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_load_model_raises_unsafe(tmp_path: Path, variant: Variant, container: str):
    path, marker = write_model(tmp_path, variant, container)
    with pytest.raises(UnsafeModelError) as info:
        load_model(path)
    assert info.value.exit_code == ExitCode.UNSAFE_MODEL
    assert info.value.globals == [variant.refused]
    assert f"'{variant.refused}'" in info.value.one_line()
    assert "\n" not in info.value.one_line()
    assert marker_absent(marker, variant)


_STATIC_LISTING_XFAIL: dict = {}


@pytest.mark.parametrize("variant", [pytest.param(v, id=v.name, marks=_STATIC_LISTING_XFAIL.get(v.name, ()))
                                     for v in VARIANTS])
def test_pickle_globals_lists_dangerous_global_statically(tmp_path: Path, variant: Variant):
    marker = tmp_path / "MARKER"
    payload = variant.build(marker)
    names = pickle_globals(payload)
    assert marker_absent(marker, variant), "pickle_globals executed the payload"
    assert variant.refused in names, names


def test_pickle_globals_lists_every_global_of_a_nested_payload(tmp_path: Path):
    names = pickle_globals(_nested(tmp_path / "MARKER"))
    assert names == sorted({"collections.OrderedDict", OS_SYSTEM})
    assert not (tmp_path / "MARKER").exists()


def test_console_script_refuses_in_a_real_process(tmp_path: Path):
    """One real ``graspaudit inspect`` run, through the console script on PATH."""
    exe = shutil.which("graspaudit")
    assert exe, "the graspaudit console script is not on PATH"
    variant = next(v for v in VARIANTS if v.name == "nested_reduce_in_state_dict")
    path, marker = write_model(tmp_path, variant, "zip")
    env = {k: v for k, v in os.environ.items() if k != "GRASPAUDIT_DEBUG"}
    proc = subprocess.run([exe, "inspect", str(path)], capture_output=True, text=True, timeout=180,
                          cwd=tmp_path, env=env)
    assert proc.returncode == ExitCode.UNSAFE_MODEL, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(ERROR_PREFIX), proc.stderr
    assert f"'{OS_SYSTEM}'" in lines[0]
    assert not error_lines(proc.stdout)
    assert marker_absent(marker)


# ---------------------------------------------------------------- bare pickles


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("variant", [v for v in VARIANTS if v.name in ("os_system", "builtins_exec", "stack_global")],
                         ids=lambda v: v.name)
def test_bare_pickle_never_runs(app, scene, tmp_path: Path, variant: Variant, command: str):
    """A plain ``pickle.dump`` file (no torch container; torch.load would still run it when
    reading the magic number): whatever graspaudit calls it, it runs nothing."""
    marker = tmp_path / "MARKER"
    path = tmp_path / "model.pkl"
    path.write_bytes(variant.build(marker))
    result = invoke(app, COMMANDS[command](path, scene))
    assert result.exit_code in (ExitCode.BAD_INPUT, ExitCode.UNSAFE_MODEL), result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    assert len(error_lines(result.output)) == 1, result.output
    assert marker_absent(marker, variant)


def test_bare_pickle_is_refused_as_unsafe(app, tmp_path: Path):
    marker = tmp_path / "MARKER"
    path = tmp_path / "model.pkl"
    path.write_bytes(_os_system(marker))
    result = invoke(app, ["inspect", str(path)])
    assert_refused(result, OS_SYSTEM, "inspect")
    assert marker_absent(marker)
