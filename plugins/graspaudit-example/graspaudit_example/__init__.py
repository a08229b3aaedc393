"""An example graspaudit plugin: a height-ranking grasp model and its .npz file format."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import torch
import typer
from torch import nn

from graspaudit.contract import InputContract
from graspaudit.errors import ModelFormatError
from graspaudit.hookspecs import hookimpl
from graspaudit.models.adapter import GraspModel, ModelSource
from graspaudit.models.registry import Architecture, ModelFormat

__version__ = "0.1.0"
META_KEY = "example_meta"


class HeightNet(nn.Module):
    """Quality rises with height above the mean depth; grasps along x with a fixed opening."""

    def __init__(self, input_channels: int = 1, smooth: int = 7):
        super().__init__()
        self.smooth = nn.Conv2d(input_channels, 1, smooth, padding=smooth // 2, bias=False)
        self.quality = nn.Conv2d(1, 1, 1)
        self.heads = nn.Conv2d(1, 3, 1)

    def forward(self, x: torch.Tensor):
        h = self.smooth(x)
        angles_width = self.heads(torch.zeros_like(h))  # constant: cos 2θ, sin 2θ, width
        return self.quality(h), angles_width[:, 0:1], angles_width[:, 1:2], angles_width[:, 2:3]


def default_weights(smooth: int = 7) -> dict[str, np.ndarray]:
    """Hand-set weights: a box blur of depth, quality = sigmoid(-60·(d - mean)), opening 45 px."""
    return {
        "smooth.weight": np.full((1, 1, smooth, smooth), 1.0 / smooth**2, np.float32),
        "quality.weight": np.full((1, 1, 1, 1), -60.0, np.float32),
        "quality.bias": np.array([-1.0], np.float32),
        "heads.weight": np.zeros((3, 1, 1, 1), np.float32),
        "heads.bias": np.array([1.0, 0.0, 0.3], np.float32),
    }


CONTRACT = {"modality": "depth", "channel_order": "D", "input_size": [240, 240], "fit": "crop_resize",
            "quality_activation": "sigmoid"}


def write_model(path: str | Path) -> Path:
    """Write an example-npz model file with the default weights."""
    meta = {"format": "example-npz", "version": 1, "architecture": "example-height", "contract": CONTRACT}
    path = Path(path)
    with open(path, "wb") as fh:
        np.savez(fh, **default_weights(), **{META_KEY: np.array(json.dumps(meta))})
    return path


def _sniff(path: Path, head: bytes) -> bool:
    if not head.startswith(b"PK\x03\x04"):
        return False
    try:
        with zipfile.ZipFile(path) as zf:
            return f"{META_KEY}.npy" in zf.namelist()
    except zipfile.BadZipFile:
        return False


def _load(path: Path, options, registry) -> GraspModel:
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data[META_KEY]))
            weights = {k: torch.from_numpy(data[k].copy()) for k in data.files if k != META_KEY}
    except (ValueError, OSError, KeyError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{path} is a damaged example-npz model ({exc})") from None
    arch = registry.architecture(meta["architecture"])
    module = arch.build(**arch.infer_kwargs(weights, None))
    module.load_state_dict(weights)
    contract = InputContract.from_dict({**meta["contract"], **options.contract}, where=str(path))
    source = ModelSource(str(path), "example-npz", "weights", None, None)
    return GraspModel(module, contract, name=path.name, architecture=arch.name, source=source,
                      plugin="graspaudit-example")


ARCHITECTURE = Architecture(
    name="example-height", build=HeightNet, description="example plugin: ranks pixels by height (hand-set)",
    default_input_size=(240, 240), size_multiple=1,
    infer_kwargs=lambda state, record: {"input_channels": int(state["smooth.weight"].shape[1]),
                                        "smooth": int(state["smooth.weight"].shape[-1])},
    default_contract_fields={"quality_activation": "sigmoid"}, plugin="graspaudit-example",
)
FORMAT = ModelFormat(name="example-npz", description="example plugin: NumPy .npz weights with example_meta",
                     sniff=_sniff, load=_load, priority=5, plugin="graspaudit-example")


@hookimpl
def register_models(register):
    register(ARCHITECTURE)
    register(FORMAT)


@hookimpl
def register_commands(cli):
    @cli.command("example-model")
    def example_model(out: Path = typer.Argument(..., help="Where to write the .npz model.")) -> None:
        """(example plugin) Write a height-ranking model in the example-npz format."""
        typer.echo(str(write_model(out)))
