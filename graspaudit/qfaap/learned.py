"""A learned hand segmenter for simulated scenes: a small U-Net on colour and height.

The thesis segments hands with a learned network (DeepLab); a colour box alone (the built-in
``skin`` segmenter) takes every skin-coloured object for a hand. ``sim-unet`` is a network of
~30k weights trained by ``scripts/make_hand_segmenter.py`` on simulated scenes, where the
simulator's hand masks are the labels and object colours are uniform at random (so many are
skin-like): it learns the hand's shape, not only its colour. It knows the simulator's hand
proxy and nothing else, so it is for simulated and recorded-simulated scenes; register a
segmenter trained on real hands for real frames.

The weights are a plain state dict (``graspaudit/data/hand-segmenter.pt``) read with
``torch.load(weights_only=True)``: no code from the file runs.
"""

from __future__ import annotations

import pickle
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from graspaudit.errors import BadInputError
from graspaudit.observation import Observation
from graspaudit.qfaap.segment import drop_small_blobs, height_above_table

WEIGHTS = "hand-segmenter.pt"
HEIGHT_SCALE_M = 0.1  #: height above the table is fed as height / 10 cm, clipped to [0, 1]
THRESHOLD = 0.5
MIN_AREA_FRACTION = 0.0005  #: blobs smaller than this share of the image are dropped (as ``skin``)


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class HandNet(nn.Module):
    """A three-level U-Net: 4 channels in (RGB in [0,1], height), one hand logit per pixel out.
    Any input whose sides are multiples of 4."""

    def __init__(self, width: int = 8):
        super().__init__()
        w = width
        self.enc1, self.enc2, self.enc3 = _block(4, w), _block(w, 2 * w), _block(2 * w, 4 * w)
        self.dec2, self.dec1 = _block(6 * w, 2 * w), _block(3 * w, w)
        self.head = nn.Conv2d(w, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e1 = self.enc1(x)
        e2 = self.enc2(F.max_pool2d(e1, 2))
        e3 = self.enc3(F.max_pool2d(e2, 2))
        d2 = self.dec2(torch.cat([F.interpolate(e3, scale_factor=2.0), e2], 1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, scale_factor=2.0), e1], 1))
        return self.head(d1)


def features(rgb: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """The network's input for a frame at half resolution (sides rounded to multiples of 4):
    a 4×h×w float32 array of RGB in [0,1] and the height above the fitted table plane."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise BadInputError("the sim-unet hand segmenter needs an RGB uint8 H×W×3 image")
    if depth_m is None:
        raise BadInputError("the sim-unet hand segmenter needs depth (RGB-D frames)",
                            hint="use the colour-only skin segmenter for RGB frames")
    h, w = rgb.shape[:2]
    size = (max(4, (w // 2) // 4 * 4), max(4, (h // 2) // 4 * 4))
    height = np.clip(height_above_table(depth_m) / HEIGHT_SCALE_M, 0.0, 1.0)
    small_rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    small_h = cv2.resize(height.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    return np.concatenate([small_rgb.transpose(2, 0, 1), small_h[None]], 0).astype(np.float32)


def _bundled_path():
    return resources.files("graspaudit").joinpath(f"data/{WEIGHTS}")


def load_net(path: str | Path | None = None) -> HandNet:
    """The network with the bundled weights (or those at ``path``), in eval mode."""
    if path is None and not _bundled_path().is_file():
        raise BadInputError("the sim-unet hand segmenter's weights are missing (graspaudit/data/hand-segmenter.pt)",
                            hint="rebuild them: python scripts/make_hand_segmenter.py")
    source = Path(path) if path is not None else _bundled_path()
    try:
        with open(source, "rb") as fh:
            payload = torch.load(fh, map_location="cpu", weights_only=True)  # tensors and plain data only
        net = HandNet(int(payload["width"]))
        net.load_state_dict(payload["state_dict"])
    except (OSError, RuntimeError, KeyError, TypeError, ValueError, pickle.UnpicklingError) as exc:
        raise BadInputError(f"{source} is not a sim-unet weights file ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0][:160] if str(exc) else 'unreadable'})",
                            hint="rebuild it: python scripts/make_hand_segmenter.py") from None
    return net.eval()


def weights_record() -> dict:
    """What a report records of the bundled weights: name, path and SHA-256."""
    import hashlib

    source = _bundled_path()
    digest = hashlib.sha256(source.read_bytes()).hexdigest() if source.is_file() else None
    return {"name": "sim-unet", "path": str(source), "sha256": digest}


@lru_cache(maxsize=1)
def _bundled() -> HandNet:
    return load_net()


def segment(rgb: np.ndarray, depth_m: np.ndarray, net: HandNet | None = None, threshold: float = THRESHOLD
            ) -> np.ndarray:
    """A bool H×W hand mask: the network's probability above ``threshold``, upsampled to the
    frame, blobs under 0.05 % of the image dropped."""
    net = net or _bundled()
    x = torch.from_numpy(features(rgb, depth_m))[None]
    with torch.no_grad():
        prob = torch.sigmoid(net(x))[0, 0].numpy()
    h, w = np.asarray(rgb).shape[:2]
    return drop_small_blobs(cv2.resize(prob, (w, h), interpolation=cv2.INTER_LINEAR) > threshold, MIN_AREA_FRACTION)


def sim_unet_segmenter(observation: Observation) -> np.ndarray:
    """``sim-unet`` as a :data:`~graspaudit.qfaap.segment.Segmenter`."""
    if observation.rgb is None:
        raise BadInputError("the sim-unet hand segmenter needs an RGB image; this frame has none")
    return segment(observation.rgb, observation.depth_m)
