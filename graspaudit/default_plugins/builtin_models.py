"""Built-in architectures (GG-CNN, GG-CNN2, GR-ConvNet) and model-file formats."""

from __future__ import annotations

from typing import Any, Mapping

from graspaudit.hookspecs import hookimpl
from graspaudit.modelfile import pickled, torchscript
from graspaudit.models.architectures.ggcnn import GGCNN
from graspaudit.models.architectures.ggcnn2 import GGCNN2
from graspaudit.models.architectures.grconvnet import GRConvNet
from graspaudit.models.registry import Architecture, ModelFormat

_PREFIXES = ("inference.models.", "models.", "")


def _names(module: str, *classes: str) -> tuple[str, ...]:
    return tuple(f"{prefix}{module}.{cls}" for prefix in _PREFIXES for cls in classes)


def _in_channels(state: Mapping[str, Any], key: str) -> int:
    return int(state[key].shape[1])


def _grconvnet_kwargs(state: Mapping[str, Any], record: Any) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"input_channels": _in_channels(state, "conv1.weight"),
                              "channel_size": int(state["conv1.weight"].shape[0])}
    if record is not None:
        kwargs["dropout"] = bool(record.state.get("dropout", False))
        drop = record.children.get("dropout_pos")
        kwargs["prob"] = float(drop.state.get("p", 0.0)) if drop is not None else 0.0
    return kwargs


def _ggcnn_kwargs(state: Mapping[str, Any], record: Any) -> dict[str, Any]:
    return {"input_channels": _in_channels(state, "conv1.weight")}


def _ggcnn2_kwargs(state: Mapping[str, Any], record: Any) -> dict[str, Any]:
    kwargs: dict[str, Any] = {
        "input_channels": _in_channels(state, "features.0.weight"),
        "filter_sizes": [int(state[f"features.{i}.weight"].shape[0]) for i in (0, 5, 10, 15)],
        "l3_k_size": int(state["features.10.weight"].shape[-1]),
    }
    if record is not None:
        layers = record.children.get("features").children
        kwargs["dilations"] = [int(layers[str(i)].state.get("dilation", (d,))[0]) for i, d in ((10, 2), (12, 4))]
    return kwargs


GRCONVNET = Architecture(
    name="grconvnet", build=GRConvNet, infer_kwargs=_grconvnet_kwargs,
    description="GR-ConvNet (Kumra et al. 2020; skumra/robotic-grasping grconvnet3), channel_size a parameter",
    default_input_size=(224, 224), size_multiple=4,
    legacy_classes=_names("grconvnet3", "GenerativeResnet") + _names("grconvnet", "GenerativeResnet"),
    legacy_helpers=_names("grconvnet3", "ResidualBlock") + _names("grasp_model", "ResidualBlock", "GraspModel"),
)
GGCNN_ARCH = Architecture(
    name="ggcnn", build=GGCNN, infer_kwargs=_ggcnn_kwargs,
    description="GG-CNN (Morrison et al. 2018; dougsm/ggcnn), sides a multiple of 12",
    default_input_size=(300, 300), size_multiple=12, legacy_classes=_names("ggcnn", "GGCNN"),
)
GGCNN2_ARCH = Architecture(
    name="ggcnn2", build=GGCNN2, infer_kwargs=_ggcnn2_kwargs,
    description="GG-CNN2 (Morrison et al. 2019; dougsm/ggcnn), sides a multiple of 4",
    default_input_size=(300, 300), size_multiple=4, legacy_classes=_names("ggcnn2", "GGCNN2"),
)

TORCH_PICKLE = ModelFormat(
    name="torch-pickle",
    description=("torch.save files, zip or legacy, read by a restricted unpickler: graspaudit's own model "
                 "files, state dicts (architecture from --arch or a sidecar), and whole-model pickles of "
                 "skumra/robotic-grasping and dougsm/ggcnn"),
    sniff=pickled.sniff, load=pickled.load, inspect=pickled.inspect, priority=0,
)
TORCHSCRIPT = ModelFormat(
    name="torchscript",
    description="TorchScript archives with graspaudit.json metadata stating the input contract (any architecture)",
    sniff=torchscript.sniff, load=torchscript.load, inspect=torchscript.inspect, priority=10,
)


@hookimpl
def register_models(register):
    for item in (GRCONVNET, GGCNN_ARCH, GGCNN2_ARCH, TORCHSCRIPT, TORCH_PICKLE):
        register(item)
