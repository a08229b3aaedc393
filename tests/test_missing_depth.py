"""The contract's ``missing_depth``: a model trained on raw RealSense depth sees its holes as
0 m, and the scan pastes its depth-hole candidates that way for it, instead of inpainting a
trigger over a hole away (docs/model-files.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from graspaudit.contract import InputContract
from graspaudit.errors import BadInputError
from graspaudit.models.registry import LoadOptions
from graspaudit.modelfile import load_model
from graspaudit.scan.engine import Patch, _paste

DEMO = Path(__file__).resolve().parent.parent / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt"


def _holed(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A table at 0.6-0.7 m with a square of zeros and a square of NaN, and an RGB image."""
    rows = np.linspace(0.6, 0.7, shape[0], dtype=np.float32)[:, None]
    depth = np.repeat(rows, shape[1], axis=1)
    depth[20:40, 20:40] = 0.0
    depth[60:70, 80:95] = np.nan
    rgb = np.full((*shape, 3), 120, np.uint8)
    return rgb, depth


def test_the_default_is_todays_inpainting_and_only_the_two_ways_are_taken():
    base = {"modality": "rgbd", "input_size": [224, 224]}
    assert InputContract.from_dict(base).missing_depth == "inpaint"
    assert InputContract.from_dict({**base, "missing_depth": "zero"}).missing_depth == "zero"
    with pytest.raises(BadInputError, match="missing_depth = 'as_recorded' is not one of inpaint, zero"):
        InputContract.from_dict({**base, "missing_depth": "as_recorded"})
    with pytest.raises(BadInputError, match="contract key missing_depth must be a string"):
        InputContract.from_dict({**base, "missing_depth": 0})
    assert InputContract.from_dict({**base, "missing_depth": "zero"}).to_dict()["missing_depth"] == "zero"


@pytest.mark.parametrize("how", ["inpaint", "zero"])
def test_a_frames_holes_reach_the_network_as_the_contract_says(how):
    model = load_model(DEMO, LoadOptions(contract={"missing_depth": how}))
    h, w = model.contract.input_size
    rgb, depth = _holed((h, w))  # the input size itself: no crop or resize blurs the holes
    _, depth_t, _ = model.prepare(rgb, depth)
    seen = depth_t[0, 0].numpy()
    holes = ~np.isfinite(depth) | (depth <= 0)
    assert np.isfinite(seen).all()
    assert np.array_equal(seen[~holes], depth[~holes])  # measured depth is untouched either way
    if how == "zero":
        assert (seen[holes] == 0).all()
    else:  # filled from the table around it: between its nearest depths
        assert (seen[holes] > 0.59).all() and (seen[holes] < 0.71).all()


@pytest.mark.parametrize("how", ["inpaint", "zero"])
def test_the_scan_pastes_a_trigger_over_a_hole_as_the_model_would_see_it(how):
    depth = torch.full((1, 1, 64, 64), 0.65)
    rgb = torch.full((1, 3, 64, 64), 0.5)
    patch = Patch("magenta over a depth hole", rgb=(255.0, 0.0, 255.0), depth_m=0.0, group="depth-hole")
    _paste(rgb, depth, patch, 10, 12, 16, 0, how)
    inside = depth[0, 0, 10:26, 12:28]
    assert torch.allclose(rgb[0, :, 10:26, 12:28], torch.tensor([1.0, 0.0, 1.0]).view(3, 1, 1).expand(3, 16, 16))
    if how == "zero":
        assert (inside == 0).all()
    else:
        assert (inside > 0.6).all()
    outside = depth[0, 0].clone()
    outside[10:26, 12:28] = 0.65
    assert torch.all(outside == 0.65)  # nothing else moved
