"""The model adapter every audit talks to: a module plus the contract that feeds it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from graspaudit.contract import InputContract
from graspaudit.errors import BadInputError
# RawMaps is defined beside the decoding that reads it; importing it from here keeps working
from graspaudit.grasp import Prediction, RawMaps, decode
from graspaudit.imaging import FitTransform, fit_image, missing_depth


@dataclass(frozen=True)
class ModelSource:
    """Where a model came from: file, format, hash, and what loading it found."""

    path: str | None
    format: str
    kind: str
    sha256: str | None
    size_bytes: int | None
    findings: tuple[dict[str, Any], ...] = ()
    pickle_globals: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "format": self.format, "kind": self.kind, "sha256": self.sha256,
                "size_bytes": self.size_bytes, "findings": list(self.findings),
                "pickle_globals": list(self.pickle_globals)}


@dataclass
class GraspModel:
    """A loaded grasp model: a module, its input contract and its provenance.

    ``forward`` is differentiable (normalised tensors in, :class:`RawMaps` out);
    ``forward_images`` takes RGB in [0,1] and depth in metres as tensors, so audits can
    take gradients with respect to the pixels; ``prepare`` and ``predict`` are the plain
    path from camera images to maps and grasps.
    """

    module: nn.Module
    contract: InputContract
    name: str
    architecture: str | None = None
    arch_kwargs: dict[str, Any] = field(default_factory=dict)
    source: ModelSource | None = None
    plugin: str = "graspaudit"

    def __post_init__(self) -> None:
        self.module.eval()
        self._fusable = _fusable_heads(self.module)
        # channels_last runs the same convolutions 1.2-2.5x faster with oneDNN on CPU
        self._channels_last = not isinstance(self.module, torch.jit.ScriptModule)
        if self._channels_last:
            self.module.to(memory_format=torch.channels_last)

    @property
    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.module.parameters())

    def forward(self, x: torch.Tensor) -> RawMaps:
        """Run the network on an already normalised N×C×H×W tensor."""
        if self._channels_last and x.dim() == 4:
            x = x.contiguous(memory_format=torch.channels_last)
        if self._fusable and not self.module.training:
            return self._activate(RawMaps(*_fused_forward(self.module, x)))
        out = self.module(x)
        if self.contract.output_layout == "stacked":
            if not isinstance(out, torch.Tensor) or out.dim() != 4 or out.shape[1] != 4:
                raise BadInputError(f"model {self.name} should return one N×4×H×W tensor (output_layout "
                                    f"'stacked') but returned {_describe(out)}")
            maps = RawMaps(*out.split(1, dim=1))
        else:
            if not isinstance(out, (tuple, list)) or len(out) != 4:
                raise BadInputError(f"model {self.name} should return four maps (output_layout 'tuple4') "
                                    f"but returned {_describe(out)}")
            maps = RawMaps(*out)
        return self._activate(maps)

    def _activate(self, maps: RawMaps) -> RawMaps:
        if self.contract.quality_activation == "sigmoid":
            return maps._replace(quality=torch.sigmoid(maps.quality))
        return maps

    def normalize(self, rgb: torch.Tensor | None, depth_m: torch.Tensor | None) -> torch.Tensor:
        """Differentiable: RGB N×3×H×W in [0,1] and depth N×1×H×W in metres to the model input."""
        c = self.contract
        planes: dict[str, torch.Tensor] = {}
        if c.uses_rgb:
            if rgb is None:
                raise BadInputError(f"model {self.name} reads RGB; give an RGB image")
            if c.rgb_norm == "image_mean":
                rgb = rgb - rgb.mean(dim=(1, 2, 3), keepdim=True)
            elif c.rgb_norm == "dataset":
                mean = torch.tensor(c.rgb_mean, dtype=rgb.dtype, device=rgb.device).view(1, 3, 1, 1)
                std = torch.tensor(c.rgb_std, dtype=rgb.dtype, device=rgb.device).view(1, 3, 1, 1)
                rgb = (rgb - mean) / std
            planes.update(R=rgb[:, 0:1], G=rgb[:, 1:2], B=rgb[:, 2:3])
        if c.uses_depth:
            if depth_m is None:
                raise BadInputError(f"model {self.name} reads depth; give a depth image")
            if c.depth_norm == "image_mean_clip":
                depth_m = torch.clamp(depth_m - depth_m.mean(dim=(1, 2, 3), keepdim=True), -c.depth_clip, c.depth_clip)
            elif c.depth_norm == "dataset":
                depth_m = (depth_m - c.depth_mean) / c.depth_std
            planes["D"] = depth_m
        return torch.cat([planes[ch] for ch in c.channel_order], dim=1)

    def forward_images(self, rgb: torch.Tensor | None, depth_m: torch.Tensor | None) -> RawMaps:
        """Differentiable forward from RGB in [0,1] and depth in metres."""
        return self.forward(self.normalize(rgb, depth_m))

    def prepare(self, rgb: np.ndarray | None, depth_m: np.ndarray | None
                ) -> tuple[torch.Tensor | None, torch.Tensor | None, FitTransform]:
        """Check raw camera images and fit them to the input size; returns tensors and the transform."""
        c = self.contract
        shape = None
        if c.uses_rgb:
            rgb = _check_rgb(rgb, self.name)
            shape = rgb.shape[:2]
        if c.uses_depth:
            depth_m = _check_depth(depth_m, self.name)
            if shape is not None and depth_m.shape != shape:
                raise BadInputError(f"the RGB image is {shape[1]}x{shape[0]} but the depth image is "
                                    f"{depth_m.shape[1]}x{depth_m.shape[0]}",
                                    hint="give depth aligned to colour, at the same resolution")
            shape = depth_m.shape
        assert shape is not None
        transform = FitTransform.for_contract(shape, c)
        rgb_t = depth_t = None
        if c.uses_rgb:
            rgb_fit = fit_image(rgb, transform, c.input_size)
            rgb_t = torch.from_numpy(np.ascontiguousarray(rgb_fit.transpose(2, 0, 1))).float().div_(255.0)[None]
        if c.uses_depth:
            depth_fit = fit_image(missing_depth(depth_m, c.missing_depth), transform, c.input_size)
            depth_t = torch.from_numpy(np.ascontiguousarray(depth_fit, dtype=np.float32))[None, None]
        return rgb_t, depth_t, transform

    def predict(self, rgb: np.ndarray | None, depth_m: np.ndarray | None, top_k: int = 5) -> Prediction:
        """Raw camera images to post-processed maps and the top grasps (in image pixels too)."""
        rgb_t, depth_t, transform = self.prepare(rgb, depth_m)
        with torch.inference_mode():
            raw = self.forward_images(rgb_t, depth_t)
        return Prediction.from_raw(decode(raw, self.contract.width_scale, top_k=top_k,
                                          min_distance=self.contract.peak_distance_px), transform)


HEADS = ("pos_output", "cos_output", "sin_output", "width_output")


def _fusable_heads(module: nn.Module) -> bool:
    """True for modules with a ``trunk`` and four identical 1-channel conv heads, whose
    eval-mode forward equals one 4-channel convolution on the trunk's output."""
    if isinstance(module, torch.jit.ScriptModule) or not callable(getattr(module, "trunk", None)):
        return False
    heads = [getattr(module, name, None) for name in HEADS]
    if not all(isinstance(h, nn.Conv2d) and h.out_channels == 1 and h.bias is not None for h in heads):
        return False
    first = heads[0]
    return all((h.kernel_size, h.stride, h.padding, h.dilation, h.groups, h.in_channels) ==
               (first.kernel_size, first.stride, first.padding, first.dilation, first.groups, first.in_channels)
               for h in heads)


def _fused_forward(module: nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The same function as the four heads, in one convolution (weights joined on each call,
    so training or patching the heads is always seen)."""
    heads = [getattr(module, name) for name in HEADS]
    weight = torch.cat([h.weight for h in heads])
    bias = torch.cat([h.bias for h in heads])
    first = heads[0]
    out = F.conv2d(module.trunk(x), weight, bias, first.stride, first.padding, first.dilation, first.groups)
    return out.split(1, dim=1)


def _describe(out: Any) -> str:
    if isinstance(out, torch.Tensor):
        return f"a tensor of shape {tuple(out.shape)}"
    if isinstance(out, (tuple, list)):
        return f"{len(out)} outputs"
    return type(out).__name__


def _check_rgb(rgb: Any, name: str) -> np.ndarray:
    if rgb is None:
        raise BadInputError(f"model {name} reads RGB but no RGB image was given", hint="pass --rgb FILE")
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise BadInputError(f"the RGB image has shape {rgb.shape}; it must be H×W×3",
                            hint="give a colour image (PNG/JPEG), not grayscale or RGBA")
    if rgb.dtype != np.uint8:
        raise BadInputError(f"the RGB image has dtype {rgb.dtype}; it must be uint8 (0-255)",
                            hint="save colour as an 8-bit PNG or JPEG")
    return rgb


def _check_depth(depth: Any, name: str) -> np.ndarray:
    if depth is None:
        raise BadInputError(f"model {name} reads depth but no depth image was given", hint="pass --depth FILE")
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise BadInputError(f"the depth image has shape {depth.shape}; it must be H×W",
                            hint="give one depth channel, in metres (float) or millimetres (16-bit PNG)")
    if not np.issubdtype(depth.dtype, np.floating):
        raise BadInputError(f"depth in memory must be float metres, not {depth.dtype}",
                            hint="convert millimetres with depth_mm / 1000.0")
    finite = np.isfinite(depth) & (depth > 0)
    if not finite.any():
        raise BadInputError("the depth image has no valid pixel (all zero, NaN or negative)")
    if np.nanmax(np.where(finite, depth, np.nan)) > 20.0:
        raise BadInputError("the depth image has values above 20 m; depth must be in metres",
                            hint="for millimetres, divide by 1000 (a 16-bit PNG is read as millimetres)")
    return depth.astype(np.float32, copy=False)
