"""Model files as users have them, recognised by content whatever their names."""

import json
import shutil

import numpy as np
import pytest
import torch
from torch import nn

from graspaudit.contract import InputContract
from graspaudit.errors import BadInputError
from graspaudit.modelfile import load_model
from graspaudit.modelfile.pickled import save_native
from graspaudit.modelfile.torchscript import export
from graspaudit.models.adapter import GraspModel
from graspaudit.models.architectures.ggcnn import GGCNN
from graspaudit.models.architectures.ggcnn2 import GGCNN2
from graspaudit.models.architectures.grconvnet import GRConvNet
from graspaudit.models.registry import LoadOptions
from graspaudit.testing import check_grasp_model, synthetic_frame


class UnknownNet(nn.Module):
    """An architecture graspaudit has never seen: returns one stacked N×4×H×W tensor."""

    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 4, 3, padding=1))

    def forward(self, x):
        return self.body(x)


def _same_outputs(a: GraspModel, b: GraspModel, frame) -> None:
    pa = a.predict(frame.rgb, frame.depth_m, top_k=3)
    pb = b.predict(frame.rgb, frame.depth_m, top_k=3)
    np.testing.assert_allclose(pa.maps.quality, pb.maps.quality, atol=1e-5)
    assert [(g.row, g.col) for g in pa.grasps] == [(g.row, g.col) for g in pb.grasps]


@pytest.fixture(scope="module")
def frame():
    return synthetic_frame(3)


def test_torchscript_of_unknown_architecture_with_metadata(tmp_path, frame):
    torch.manual_seed(0)
    contract = InputContract(modality="rgb", channel_order="RGB", input_size=(96, 128), fit="resize",
                             output_layout="stacked", quality_activation="sigmoid")
    path = export(UnknownNet(), contract, tmp_path / "weird-name.bin", name="unknown-net")
    model = load_model(path)
    assert model.source.format == "torchscript" and model.name == "unknown-net"
    assert model.contract == contract
    check_grasp_model(model, frame)
    prediction = model.predict(frame.rgb, None, top_k=1)
    assert prediction.maps.quality.shape == (96, 128)
    assert 0.0 <= prediction.maps.quality.min() and prediction.maps.quality.max() <= 1.0


@pytest.mark.parametrize("arch,cls,kwargs,size", [
    ("grconvnet", GRConvNet, {"input_channels": 4, "channel_size": 8}, (96, 96)),
    ("ggcnn", GGCNN, {"input_channels": 1}, (96, 96)),
    ("ggcnn2", GGCNN2, {"input_channels": 3}, (96, 96)),
])
def test_state_dict_native_and_legacy_containers_give_the_same_model(tmp_path, frame, arch, cls, kwargs, size):
    torch.manual_seed(1)
    module = cls(**kwargs)
    order = {1: "D", 3: "RGB", 4: "DRGB"}[kwargs["input_channels"]]
    contract = InputContract(modality={"D": "depth", "RGB": "rgb", "DRGB": "rgbd"}[order], channel_order=order,
                             input_size=size, fit="crop_resize")
    reference = GraspModel(module, contract, name="ref", architecture=arch, arch_kwargs=kwargs)
    check_grasp_model(reference, frame)

    native = save_native(reference, tmp_path / "model.native")
    _same_outputs(reference, load_model(native), frame)

    state = tmp_path / "weights.pth"
    torch.save(module.state_dict(), state)
    options = LoadOptions(architecture=arch, contract={"input_size": list(size), "fit": "crop_resize"})
    _same_outputs(reference, load_model(state, options), frame)

    legacy = tmp_path / "weights_legacy"
    torch.save({"epoch": 3, "state_dict": module.state_dict()}, legacy, _use_new_zipfile_serialization=False)
    sidecar = tmp_path / "weights_legacy.json"
    sidecar.write_text(json.dumps({"architecture": arch, "contract": {"input_size": list(size), "fit": "crop_resize"}}))
    loaded = load_model(legacy)  # the sidecar beside it is found by name
    assert loaded.source.format == "torch-pickle (legacy)" and loaded.source.kind == "state_dict"
    _same_outputs(reference, loaded, frame)


def test_whole_model_pickle_of_ggcnn_maps_onto_builtin(tmp_path, frame):
    """A dougsm/ggcnn-style torch.save(net): the class lives in a module named models.ggcnn."""
    import sys
    import types

    fake = types.ModuleType("models.ggcnn")
    pkg = types.ModuleType("models")

    class GGCNNPeer(GGCNN):
        pass

    GGCNNPeer.__name__ = GGCNNPeer.__qualname__ = "GGCNN"
    GGCNNPeer.__module__ = "models.ggcnn"
    fake.GGCNN = GGCNNPeer
    sys.modules["models"], sys.modules["models.ggcnn"] = pkg, fake
    try:
        torch.manual_seed(2)
        net = GGCNNPeer(input_channels=1)
        path = tmp_path / "epoch_50_iou_0.80"
        torch.save(net, path)
    finally:
        del sys.modules["models"], sys.modules["models.ggcnn"]
    model = load_model(path, LoadOptions(contract={"input_size": [96, 96], "fit": "crop_resize"}))
    assert model.architecture == "ggcnn" and model.source.kind == "whole-model"
    assert model.contract.channel_order == "D"
    reference = GraspModel(net, model.contract, name="ref")
    _same_outputs(reference, model, frame)


def test_model_file_format_is_by_content_not_extension(tmp_path, peer_model):
    from tests.conftest import PEER_MODEL

    renamed = tmp_path / "looks_like.onnx"
    shutil.copy(PEER_MODEL, renamed)
    model = load_model(renamed)
    assert model.architecture == "grconvnet" and model.source.sha256 == peer_model.source.sha256


def test_differentiable_forward_reaches_pixels(peer_model, frame):
    check_grasp_model(peer_model, frame)


def test_wrong_architecture_for_weights_is_a_clear_error(tmp_path):
    path = tmp_path / "w.pt"
    torch.save(GGCNN(1).state_dict(), path)
    with pytest.raises(BadInputError, match="do not fit architecture grconvnet|grconvnet"):
        load_model(path, LoadOptions(architecture="grconvnet"))
