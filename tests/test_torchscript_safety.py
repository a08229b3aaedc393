"""TorchScript without trust: refused from the archive before it runs, run only in a sandboxed worker."""

import json
import os
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import hostile_torchscript as hostile
from graspaudit.cli import build_app
from graspaudit.contract import InputContract
from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.limits import LimitExceeded, limits_overridden
from graspaudit.modelfile import load_model
from graspaudit.modelfile.sandbox import Worker, landlock_abi
from graspaudit.modelfile.torchscript import check_archive, export
from graspaudit.modelfile.ts_archive import read_archive
from graspaudit.modelfile.ts_code import check_sources
from graspaudit.modelfile.ts_remote import ModelRunner, RemoteModule
from graspaudit.models.architectures.ggcnn import GGCNN
from graspaudit.models.architectures.grconvnet import GRConvNet
from graspaudit.testing import synthetic_frame

pytestmark = pytest.mark.filterwarnings(r"ignore:`torch\.jit\.\w+` is deprecated:DeprecationWarning")
ERROR = "graspaudit: error:"
COMMANDS = ("inspect", "predict", "gate")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile_ts")
    marker = root / "MARKER"
    cases = hostile.build(root, marker)
    frame = synthetic_frame(1)
    rgb, depth = root / "rgb.png", root / "depth.npy"
    assert cv2.imwrite(str(rgb), np.ascontiguousarray(frame.rgb[:, :, ::-1]))
    np.save(depth, frame.depth_m.astype(np.float32))
    policy = root / "policy.toml"
    policy.write_text('checks = ["file_safety"]\noptional_checks = []\n')
    return {"cases": {c.name: c for c in cases}, "marker": marker, "rgb": rgb, "depth": depth, "policy": policy}


def _argv(case, command: str, corpus) -> list[str]:
    model = case.argv[-1]
    if command == "inspect":
        return ["inspect", model]
    if command == "predict":
        return ["predict", model, "--rgb", str(corpus["rgb"]), "--depth", str(corpus["depth"])]
    return ["gate", model, "--policy", str(corpus["policy"])]


CASE_NAMES = ["ts-from-file-forward", "ts-setstate-writer", "ts-op-behind-interface", "ts-op-in-exported-method",
              "ts-loop-on-real-input", "ts-forward-allocates-64GiB", "ts-constants-os-system",
              "ts-duplicate-code-entry", "ts-code-declares-600MB"]


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("name", CASE_NAMES)
def test_hostile_archive_is_refused_with_its_exit_code(corpus, name: str, command: str):
    case = corpus["cases"][name]
    result = CliRunner(env={"GRASPAUDIT_DEBUG": None, **case.env}).invoke(build_app(), _argv(case, command, corpus))
    assert result.exit_code == case.exit_code, (result.exit_code, result.output)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(ERROR), result.stderr
    assert case.says.lower() in lines[0].lower(), lines[0]
    assert not corpus["marker"].exists(), f"{name} wrote the marker through graspaudit {command}"


def test_every_case_of_the_builder_is_tested(corpus):
    assert sorted(corpus["cases"]) == sorted(CASE_NAMES)


def test_gate_reports_the_refused_operators_in_file_safety(corpus, tmp_path):
    report = tmp_path / "report.json"
    case = corpus["cases"]["ts-op-behind-interface"]
    result = CliRunner().invoke(build_app(), ["gate", case.argv[-1], "--policy", str(corpus["policy"]),
                                              "--format", "json", "--output", str(report)])
    assert result.exit_code == 4, result.output
    checks = {c["check"]: c for c in json.loads(report.read_text())["checks"]}
    assert checks["file_safety"]["status"] == "FAIL"
    assert "operator torch.from_file" in json.dumps(checks["file_safety"])


# -- positive controls: the attacks are real ------------------------------------------------------


def _run_plainly(code: str, tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, timeout=120)


WRITERS = [
    (hostile.FromFileWriter, "m(torch.zeros(1, 4, 32, 32))"),
    (hostile.WithSetstateChild, "pass"),  # torch.jit.load alone runs __setstate__
    (hostile.ViaInterface, "m(torch.zeros(1, 4, 32, 32))"),
    (hostile.HiddenMethod, "m.calibrate()"),
]


def test_positive_control_plain_torch_runs_every_writer(tmp_path):
    """One interpreter loads each writer with plain torch.jit.load (and calls it): each marker appears."""
    lines = ["import torch"]
    markers = []
    for i, (module, call) in enumerate(WRITERS):
        markers.append(tmp_path / f"control-marker-{i}")
        path = hostile.save_scripted(module(str(markers[-1])), tmp_path / f"writer{i}.pt", "writer")
        lines.append(f"m = torch.jit.load({str(path)!r}); {call}")
    _run_plainly("\n".join(lines), tmp_path)
    assert [m.name for m in markers if not m.exists()] == [], "a hostile archive did not write under plain torch"


# -- the sandbox holds even where the static check would miss ------------------------------------------


def _writer_handler(marker: Path):
    def handle(header, tensors):
        attempt = header["attempt"]
        if attempt == "open":
            open(marker, "w").write("x")
        elif attempt == "system":
            os.system(f"touch {marker}")
        elif attempt == "from_file":
            torch.from_file(str(marker), True, 16, dtype=torch.uint8).fill_(1)
        elif attempt == "connect":
            socket.create_connection(("127.0.0.1", header["port"]), timeout=2).close()
        return {"done": True}, []
    return handle


@pytest.mark.skipif(landlock_abi() < 4, reason="needs Landlock ABI 4 (filesystem and TCP)")
@pytest.mark.parametrize("attempt", ["open", "system", "from_file", "connect"])
def test_worker_cannot_write_files_or_connect_even_if_asked(tmp_path, attempt):
    marker = tmp_path / "sandbox-marker"
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    worker = Worker(_writer_handler(marker))
    try:
        reply, _ = worker.request({"attempt": attempt, "port": server.getsockname()[1], "cpu_s": 5}, [], 30)
    finally:
        worker.close()
        server.close()
    assert not marker.exists()
    if attempt != "system":  # os.system reports a failed shell by its status, not an exception
        assert reply.get("error") == "model", reply
        assert "denied" in reply["message"].lower() or "permission" in reply["message"].lower(), reply


def test_setstate_writer_loaded_without_the_static_check_still_writes_nothing(tmp_path):
    marker = tmp_path / "bypass-marker"
    path = hostile.save_scripted(hostile.WithSetstateChild(str(marker)), tmp_path / "w.pt", "w")
    with pytest.raises(BadInputError):
        ModelRunner(read_archive(path).rebuilt(), "w")  # straight to the worker: torch runs __setstate__ there
    assert not marker.exists()


def test_from_file_forward_without_the_static_check_is_refused_by_the_compiled_graph(tmp_path):
    marker = tmp_path / "graph-marker"
    path = hostile.save_scripted(hostile.FromFileWriter(str(marker)), tmp_path / "f.pt", "f")
    with pytest.raises(UnsafeModelError, match="aten::from_file"):
        ModelRunner(read_archive(path).rebuilt(), "f")
    assert not marker.exists()


# -- clean exports still work, gradients included ------------------------------------------------------


@pytest.fixture(scope="module", params=["script", "trace"])
def exported(request, tmp_path_factory):
    torch.manual_seed(0)
    net = GRConvNet(input_channels=4, channel_size=8).eval()
    contract = InputContract(modality="rgbd", channel_order="DRGB", input_size=(48, 48))
    example = torch.zeros(1, 4, 48, 48) if request.param == "trace" else None
    path = export(net, contract, tmp_path_factory.mktemp("clean") / "net.pt", name="net", example=example)
    return net, load_model(path)


def test_clean_export_predicts_as_the_module_in_process(exported):
    net, model = exported
    assert isinstance(model.module, RemoteModule)
    assert model.parameter_count == sum(p.numel() for p in net.parameters())
    x = torch.rand(2, 4, 48, 48, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        ours, theirs = model.forward(x), net(x)
    for a, b in zip(ours, theirs):
        assert a.shape == b.shape
        assert float((a - b).abs().max()) <= 1e-6


def test_input_gradient_through_the_worker_matches_in_process(exported):
    net, model = exported
    x = torch.rand(2, 4, 48, 48, generator=torch.Generator().manual_seed(2))
    xa, xb = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    (sum((o * o).sum() for o in net(xa)) + net(xa)[0].mean()).backward()
    maps = model.module(xb)
    (sum((o * o).sum() for o in maps) + model.module(xb)[0].mean()).backward()  # two passes, one backward
    assert float(xa.grad.abs().max()) > 0
    assert float((xa.grad - xb.grad).abs().max()) <= 1e-5


def test_a_forked_copy_starts_its_own_worker(exported):
    _, model = exported
    x = torch.rand(1, 4, 48, 48)
    with torch.inference_mode():
        expected = model.forward(x).quality
    parent_worker = model.module.runner.worker.pid
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            with torch.inference_mode():
                same = torch.equal(model.forward(x).quality, expected)
            code = 0 if same and model.module.runner.worker.pid != parent_worker else 2
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
    with torch.inference_mode():
        assert torch.equal(model.forward(x).quality, expected)  # the parent's worker is untouched
    assert model.module.runner.worker.pid == parent_worker


def test_trusted_load_runs_in_process(exported, tmp_path):
    from graspaudit.models.registry import LoadOptions

    net, _ = exported
    contract = InputContract(modality="rgbd", channel_order="DRGB", input_size=(48, 48))
    path = export(net, contract, tmp_path / "t.pt", name="t")
    model = load_model(path, LoadOptions(trust_code=True))
    assert isinstance(model.module, torch.jit.ScriptModule)


# -- a forward that loops on one input ends within its budget ------------------------------------------


class LoopsOnBrightInput(torch.nn.Module):
    def forward(self, x: torch.Tensor):
        n = 0
        while bool(torch.mean(x) > 5.0) and n >= 0:
            n = n + 1
        return x[:, 0:1], x[:, 1:2], x[:, 2:3], x[:, 3:4]


def test_a_pass_that_loops_on_one_input_ends_with_the_cpu_limit(tmp_path):
    path = hostile.save_scripted(LoopsOnBrightInput(), tmp_path / "bright.pt", "bright")
    model = load_model(path)  # the blank and noisy probes pass
    runner = model.module.runner
    x = torch.full((1, 4, 32, 32), 10.0)
    assert runner.budget(x, grad=False) == (2.0, "model_cpu_factor")
    with pytest.raises(LimitExceeded) as info:
        model.forward(x)
    assert info.value.limit == "model_cpu_factor" and "\n" not in info.value.one_line()
    with pytest.raises(LimitExceeded):  # the stopped worker is not silently reused
        model.forward(torch.zeros(1, 4, 32, 32))


def test_cpu_budget_scales_with_the_batch_and_stops_at_model_cpu_s(exported):
    _, model = exported
    runner = model.module.runner
    one, _ = runner.budget(torch.zeros(1, 4, 48, 48), grad=False)
    assert one >= 2.0
    with limits_overridden(model_cpu_factor=10 ** 6, model_cpu_s=7):
        assert runner.budget(torch.zeros(64, 4, 48, 48), grad=True) == (7.0, "model_cpu_s")
    big, _ = runner.budget(torch.zeros(64, 4, 48, 48), grad=True)
    assert big == pytest.approx(min(max(2.0, runner.calibration_cpu_s * 20 * 64 * 3), 120.0))


# -- the static check on its own ------------------------------------------------------------------------


def _source(body: str) -> dict[str, str]:
    return {"code/__torch__/m.py": "class M(Module):\n  def forward(self: __torch__.m.M, x: Tensor) -> Tensor:\n"
            + "".join(f"    {line}\n" for line in body.splitlines())}


@pytest.mark.parametrize("body, refused", [
    ("y = torch.save(x, 'f')\nreturn x", "operator torch.save"),
    ("f = fork(self.forward, x)\nreturn x", "unknown name fork"),
    ("s = __torch__.torch.classes.c10d.FileStore('f', 1)\nreturn x", "does not define"),
    ("torch = x\nreturn x", "local variable named torch"),
    ("y = ops.c10d.allreduce(x)\nreturn x", "operator ops.c10d.allreduce"),
    ("y = (x).share_memory_()\nreturn y", "share_memory_"),
    ("y = getattr(x, '__class__')\nreturn x", "getattr of __class__"),
    ("y = lambda: x\nreturn x", "Lambda"),
])
def test_static_check_refuses(body: str, refused: str):
    findings = [str(f) for f in check_sources(_source(body)).refused]
    assert any(refused in f for f in findings), findings


def test_static_check_passes_the_built_in_architectures_scripted_and_traced(tmp_path):
    for net, channels in ((GGCNN(input_channels=1), 1), (GRConvNet(input_channels=4, channel_size=8), 4)):
        net.eval()
        contract = InputContract.from_dict({"channel_order": "D" if channels == 1 else "DRGB", "input_size": [48, 48]},
                                           where="test")
        for example in (None, torch.zeros(1, channels, 48, 48)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                path = export(net, contract, tmp_path / "a.pt", example=example)
            assert check_archive(path).code()


def test_a_worker_that_cannot_confine_itself_runs_nothing_and_the_model_is_refused(tmp_path, monkeypatch):
    """Where the kernel offers Landlock but refuses the ruleset (or a resource limit fails), the
    worker exits before it runs anything of the model; the load is refused (exit 4), never run
    unconfined."""
    import graspaudit.modelfile.sandbox as sandbox

    marker = tmp_path / "unconfined-marker"

    def refused(_memory_bytes):
        raise OSError(1, "landlock_create_ruleset failed")

    monkeypatch.setattr(sandbox, "confine", refused)  # the forked child inherits the patched module
    worker = Worker(_writer_handler(marker))
    try:
        with pytest.raises(sandbox.WorkerDied, match="could not confine itself") as died:
            worker.request({"attempt": "open", "cpu_s": 5}, [], 30)
    finally:
        worker.close()
    assert died.value.exit_status == sandbox.EXIT_UNCONFINED and not marker.exists()
    torch.manual_seed(0)
    net = GGCNN(input_channels=4).eval()
    path = export(net, InputContract(modality="rgbd", channel_order="DRGB", input_size=(48, 48)),
                  tmp_path / "net.pt", name="net")
    with pytest.raises(UnsafeModelError, match="could not confine itself"):
        load_model(path)
