"""Bad input gives one clear error line, exit code BAD_INPUT, and no traceback.

Model files that are missing, damaged, truncated or do not fit their contract, and camera
images of the wrong size, depth, channel count or unit: each through ``graspaudit
inspect`` and ``graspaudit predict`` (where the command reads that input), and the
library-level checks of ``GraspModel.prepare``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from graspaudit.cli import build_app
from graspaudit.contract import InputContract
from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.modelfile import load_model
from graspaudit.modelfile.torchscript import export

#: the real peer model (legacy torch pickle of skumra/robotic-grasping GR-ConvNet, RGB-D, 224x224 crop)
PEER = Path(__file__).resolve().parents[2] / "shared" / "peer" / "skumra-grconvnet3-rgbd-ch16" / "epoch_30_iou_0.97"
needs_peer = pytest.mark.skipif(not PEER.is_file(), reason=f"peer model {PEER} is not available")
ERROR_PREFIX = "graspaudit: error:"
pytestmark = pytest.mark.filterwarnings(r"ignore:`torch\.jit\.\w+` is deprecated:DeprecationWarning")


# ---------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def app():
    return build_app()


def _write_rgb(path: Path, h: int, w: int, seed: int = 0, dtype=np.uint8) -> Path:
    rng = np.random.default_rng(seed)
    top = 256 if dtype == np.uint8 else 65536
    assert cv2.imwrite(str(path), rng.integers(0, top, (h, w, 3), dtype=dtype))
    return path


def _write_depth(path: Path, h: int, w: int, seed: int = 1, scale: float = 1.0, channels: int = 1) -> Path:
    rng = np.random.default_rng(seed)
    shape = (h, w) if channels == 1 else (h, w, channels)
    assert cv2.imwrite(str(path), ((0.6 + 0.05 * rng.random(shape)) * scale).astype(np.float32))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Every bad (and the good) input file, written once for the module."""
    d = tmp_path_factory.mktemp("bad_input")
    f: dict[str, Path] = {}
    f["rgb"] = _write_rgb(d / "rgb.png", 224, 224)
    f["depth"] = _write_depth(d / "depth.tiff", 224, 224)
    f["small_rgb"] = _write_rgb(d / "small_rgb.png", 100, 120)
    f["small_depth"] = _write_depth(d / "small_depth.tiff", 100, 120)
    f["big_depth"] = _write_depth(d / "big_depth.tiff", 240, 256)
    f["rgb16"] = _write_rgb(d / "rgb16.png", 224, 224, dtype=np.uint16)
    f["depth3"] = _write_depth(d / "depth3.tiff", 224, 224, channels=3)
    f["depth_mm"] = _write_depth(d / "depth_mm.tiff", 224, 224, scale=1000.0)
    assert cv2.imread(str(f["rgb16"]), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    assert cv2.imread(str(f["depth3"]), cv2.IMREAD_UNCHANGED).shape == (224, 224, 3)
    assert cv2.imread(str(f["depth_mm"]), cv2.IMREAD_UNCHANGED).min() > 20.0

    f["missing"] = d / "no_such_model.pt"
    f["directory"] = d / "a_directory.pt"
    f["directory"].mkdir()
    f["empty"] = d / "empty.pt"
    f["empty"].write_bytes(b"")
    if PEER.is_file():
        data = PEER.read_bytes()
        for name, cut in (("trunc_100", 100), ("trunc_half", len(data) // 2), ("trunc_minus10", len(data) - 10)):
            f[name] = d / f"peer_{name}.pth"
            f[name].write_bytes(data[:cut])
    state = {"conv1.weight": torch.randn(8, 4, 3, 3), "conv1.bias": torch.zeros(8)}
    torch.save(state, d / "state.pt")
    zdata = (d / "state.pt").read_bytes()
    assert zdata.startswith(b"PK\x03\x04")
    f["zip_half"] = d / "zip_half.pt"
    f["zip_half"].write_bytes(zdata[: len(zdata) // 2])
    f["zip_minus10"] = d / "zip_minus10.pt"
    f["zip_minus10"].write_bytes(zdata[:-10])
    f["random"] = d / "random.pt"
    f["random"].write_bytes(np.random.default_rng(20240611).integers(0, 256, 8192, dtype=np.uint8).tobytes())
    f["bare_state_dict"] = d / "bare_state_dict.pt"
    torch.save(state, f["bare_state_dict"])

    class Tiny(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 4, 1)

        def forward(self, x):
            return self.conv(x)

    class TinyGrasp(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 4, 1)  # takes 3 channels; its contract will say DRGB

        def forward(self, x):
            y = self.conv(x)
            return y[:, 0:1], y[:, 1:2], y[:, 2:3], y[:, 3:4]

    f["ts_no_meta"] = d / "no_metadata.ts"
    torch.jit.save(torch.jit.script(Tiny()), str(f["ts_no_meta"]))
    f["ts_wrong_channels"] = d / "wrong_channels.ts"
    export(TinyGrasp(), InputContract.from_dict({"channel_order": "DRGB", "input_size": [224, 224]}, where="test"),
           f["ts_wrong_channels"])  # no name: the model is called by its file name
    return f


def invoke(app, args: list[str]):
    return CliRunner(env={"GRASPAUDIT_DEBUG": None}).invoke(app, [str(a) for a in args])


def assert_bad_input(result, *needles: str) -> str:
    """Exit BAD_INPUT, one ``graspaudit: error:`` line (on stderr) holding every needle, no traceback."""
    assert result.exit_code == ExitCode.BAD_INPUT, (result.exit_code, result.output)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.startswith(ERROR_PREFIX)]
    assert len(lines) == 1, result.output
    assert [line for line in result.stderr.splitlines() if line.startswith(ERROR_PREFIX)] == lines
    for needle in needles:
        assert needle.lower() in lines[0].lower(), f"{needle!r} not in {lines[0]!r}"
    return lines[0]


def _commands(model: Path, files: dict[str, Path]) -> dict[str, list]:
    return {"inspect": ["inspect", model],
            "predict": ["predict", model, "--rgb", files["rgb"], "--depth", files["depth"]]}


# ---------------------------------------------------------------- broken model files

MODEL_CASES = [
    pytest.param("missing", ("does not exist",), id="missing-file"),
    pytest.param("directory", ("is not a file",), id="directory"),
    pytest.param("empty", ("is empty",), id="empty-file"),
    pytest.param("trunc_100", ("truncated",), id="peer-truncated-100-bytes", marks=needs_peer),
    pytest.param("trunc_half", ("truncated",), id="peer-truncated-half", marks=needs_peer),
    pytest.param("trunc_minus10", ("truncated",), id="peer-truncated-minus-10-bytes", marks=needs_peer),
    pytest.param("zip_half", ("damaged", "zip"), id="zip-truncated-half"),
    pytest.param("zip_minus10", ("damaged", "zip"), id="zip-truncated-minus-10-bytes"),
    pytest.param("random", ("not a model file",), id="random-bytes"),
    pytest.param("ts_no_meta", ("torchscript", "metadata"), id="torchscript-without-metadata"),
    pytest.param("ts_wrong_channels", ("1x4x224x224", "DRGB"), id="torchscript-wrong-channels"),
    pytest.param("bare_state_dict", ("bare state dict", "--arch"), id="state-dict-without-arch"),
]


@pytest.mark.parametrize("command", ["inspect", "predict"])
@pytest.mark.parametrize("key, needles", MODEL_CASES)
def test_cli_broken_model_file(app, files, key: str, needles: tuple[str, ...], command: str):
    result = invoke(app, _commands(files[key], files)[command])
    line = assert_bad_input(result, *needles)
    assert files[key].name in line, "the error line should name the file"


@pytest.mark.parametrize("key, needles", MODEL_CASES)
def test_load_model_broken_file_raises_bad_input(files, key: str, needles: tuple[str, ...]):
    with pytest.raises(BadInputError) as info:
        load_model(files[key])
    assert info.value.exit_code == ExitCode.BAD_INPUT
    line = info.value.one_line()
    assert "\n" not in line
    for needle in needles:
        assert needle.lower() in line.lower(), line


def test_torchscript_wrong_channels_says_what_the_model_takes(files):
    with pytest.raises(BadInputError) as info:
        load_model(files["ts_wrong_channels"])
    assert "3 channels" in info.value.one_line()


@needs_peer
@pytest.mark.parametrize("command", ["inspect", "predict"])
def test_cli_peer_model_with_wrong_modality(app, files, command: str):
    """The peer model takes 4 channels (DRGB); --modality rgb feeds it 3."""
    args = {"inspect": ["inspect", PEER, "--modality", "rgb"],
            "predict": ["predict", PEER, "--modality", "rgb", "--rgb", files["rgb"]]}[command]
    assert_bad_input(invoke(app, args), "1x3x224x224", "4 channels")


# ---------------------------------------------------------------- bad camera images (predict)

IMAGE_CASES = [
    pytest.param("small_rgb", "small_depth", ("120x100", "224x224"), id="image-smaller-than-crop"),
    pytest.param("rgb", "big_depth", ("224x224", "256x240", "depth"), id="rgb-and-depth-sizes-differ"),
    pytest.param("rgb16", "depth", ("rgb16.png", "uint16", "8-bit"), id="rgb-16-bit"),
    pytest.param("rgb", "depth3", ("depth3.tiff", "3 channels"), id="depth-3-channel"),
    pytest.param("rgb", "depth_mm", ("20 m", "metres"), id="depth-in-millimetres-as-float"),
    pytest.param("no_such_rgb", "depth", ("no_such_rgb.png", "does not exist"), id="missing-rgb-file"),
]


@needs_peer
@pytest.mark.parametrize("rgb_key, depth_key, needles", IMAGE_CASES)
def test_cli_predict_bad_images(app, files, rgb_key: str, depth_key: str, needles: tuple[str, ...]):
    rgb = files.get(rgb_key, files["rgb"].with_name(f"{rgb_key}.png"))
    assert rgb.exists() == (rgb_key != "no_such_rgb")
    result = invoke(app, ["predict", PEER, "--rgb", rgb, "--depth", files[depth_key]])
    assert_bad_input(result, *needles)


def test_exit_code_is_documented(app):
    result = invoke(app, ["exit-codes"])
    assert result.exit_code == 0
    line = next(line for line in result.output.splitlines() if "BAD_INPUT" in line)
    assert line.split()[0] == str(int(ExitCode.BAD_INPUT)) == "3"
    assert "missing" in line and "corrupt" in line


# ---------------------------------------------------------------- library: GraspModel.prepare


@pytest.fixture(scope="module")
def peer_grasp_model():
    if not PEER.is_file():
        pytest.skip(f"peer model {PEER} is not available")
    return load_model(PEER)


def _depth(h: int = 224, w: int = 224) -> np.ndarray:
    return np.full((h, w), 0.6, dtype=np.float32)


def test_prepare_accepts_good_images(peer_grasp_model):
    """The control: the same call with valid images works, so the failures below are the checks."""
    rgb = np.random.default_rng(3).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    rgb_t, depth_t, _ = peer_grasp_model.prepare(rgb, _depth())
    assert tuple(rgb_t.shape) == (1, 3, 224, 224) and tuple(depth_t.shape) == (1, 1, 224, 224)


def test_prepare_rejects_float64_rgb(peer_grasp_model):
    rgb = np.random.default_rng(3).random((224, 224, 3))
    assert rgb.dtype == np.float64
    with pytest.raises(BadInputError, match="float64"):
        peer_grasp_model.prepare(rgb, _depth())


def test_prepare_rejects_rgba(peer_grasp_model):
    rgba = np.zeros((224, 224, 4), dtype=np.uint8)
    with pytest.raises(BadInputError, match=r"H×W×3"):
        peer_grasp_model.prepare(rgba, _depth())


SIDECARS = {  # found by the long fuzz run: arch_kwargs -> inf exited 70
    "arch-kwargs-a-number": ('{"architecture": "ggcnn", "arch_kwargs": Infinity}', "arch_kwargs must be a JSON object"),
    "not-an-object": ("[1, 2]", "is not a JSON object"),
    "architecture-a-number": ('{"architecture": 7}', "architecture must be a name"),
    "contract-a-number": ('{"architecture": "ggcnn", "contract": 5}', "the contract must be a JSON object"),
    "kwarg-a-table": ('{"architecture": "ggcnn", "arch_kwargs": {"input_channels": {"a": 1}}}',
                      "arch_kwargs.input_channels must be"),
    "kwarg-nan": ('{"architecture": "ggcnn", "arch_kwargs": {"input_channels": NaN}}', "arch_kwargs.input_channels"),
}


@pytest.mark.parametrize("name", list(SIDECARS))
def test_a_sidecar_of_the_wrong_shape_is_one_line_exit_3(tmp_path, name):
    torch.manual_seed(0)
    from graspaudit.models.architectures.ggcnn import GGCNN

    weights = tmp_path / "w.pth"
    torch.save(GGCNN(input_channels=4).state_dict(), weights)
    text, says = SIDECARS[name]
    sidecar = tmp_path / "w.json"
    sidecar.write_text(text)
    for command in (["inspect", str(weights), "--sidecar", str(sidecar)],
                    ["predict", str(weights), "--sidecar", str(sidecar)]):
        result = CliRunner().invoke(build_app(), command)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert result.exit_code == ExitCode.BAD_INPUT, (command, result.output)
        assert len(lines) == 1 and says in lines[0] and "Traceback" not in result.output, lines


def test_a_sidecar_with_every_kind_of_plain_value_still_loads(tmp_path):
    from graspaudit.models.architectures.grconvnet import GRConvNet

    torch.manual_seed(0)
    weights = tmp_path / "g.pth"
    torch.save(GRConvNet(input_channels=4, channel_size=8).state_dict(), weights)
    sidecar = tmp_path / "g.json"
    sidecar.write_text('{"architecture": "grconvnet", "arch_kwargs": {"channel_size": 8, "dropout": false, '
                       '"prob": 0.0}, "contract": {"input_size": [48, 48]}}')
    result = CliRunner().invoke(build_app(), ["inspect", str(weights), "--sidecar", str(sidecar), "--json"])
    assert result.exit_code == ExitCode.OK, result.output
    from graspaudit.models.registry import LoadOptions

    model = load_model(weights, LoadOptions(sidecar=sidecar))
    assert model.architecture == "grconvnet" and model.arch_kwargs["dropout"] is False
