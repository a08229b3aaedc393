"""The real GR-ConvNet of skumra/robotic-grasping reproduces its own project's numbers."""

import numpy as np
import pytest
import torch

from graspaudit.grasp import decode
from graspaudit.metric import rectangle_iou

SCENES = range(4)


def test_loads_as_builtin_grconvnet_without_running_file_code(peer_model):
    assert peer_model.architecture == "grconvnet"
    assert peer_model.arch_kwargs["channel_size"] == 16
    assert peer_model.arch_kwargs["input_channels"] == 4
    assert peer_model.parameter_count == 479_156
    assert peer_model.contract.channel_order == "DRGB"
    assert peer_model.source.kind == "whole-model"
    assert "inference.models.grconvnet3.GenerativeResnet" in peer_model.source.pickle_globals
    assert len(peer_model.source.sha256) == 64


@pytest.mark.parametrize("i", SCENES)
def test_input_built_from_raw_images_matches_peer(peer_model, peer_outputs, i):
    rgb, depth, _ = peer_model.prepare(peer_outputs[f"rgb_{i}"], peer_outputs[f"depth_{i}"])
    x = peer_model.normalize(rgb, depth).numpy()
    assert x.shape == peer_outputs[f"input_{i}"].shape
    np.testing.assert_allclose(x, peer_outputs[f"input_{i}"], atol=1e-6)


@pytest.mark.parametrize("i", SCENES)
def test_raw_maps_match_peer(peer_model, peer_outputs, i):
    with torch.inference_mode():
        raw = peer_model.forward(torch.from_numpy(peer_outputs[f"input_{i}"]))
    for ours, key in zip(raw, ("pos", "cos", "sin", "width")):
        assert np.abs(ours.numpy() - peer_outputs[f"raw_{key}_{i}"]).max() <= 1e-4


@pytest.mark.parametrize("i", SCENES)
def test_post_processed_maps_and_top5_grasps_match_peer(peer_model, peer_outputs, i):
    prediction = peer_model.predict(peer_outputs[f"rgb_{i}"], peer_outputs[f"depth_{i}"], top_k=5)
    maps = prediction.maps
    assert np.abs(maps.quality - peer_outputs[f"q_{i}"]).max() <= 1e-5
    assert np.abs(maps.angle - peer_outputs[f"angle_{i}"]).max() <= 1e-5
    assert np.abs(maps.width_px - peer_outputs[f"widthpx_{i}"]).max() <= 1e-3  # px, on ~100 px: float32 noise
    expected = peer_outputs[f"grasps_{i}"]
    assert len(prediction.grasps) == len(expected)
    for g, (row, col, angle, length, width) in zip(prediction.grasps, expected):
        assert (g.row, g.col) == (int(row), int(col))
        assert abs(g.angle - angle) <= 1e-3
        assert abs(g.opening_px - length) <= 0.1
        assert abs(g.jaw_px - width) <= 0.1
    corners = np.array([g.corners for g in prediction.grasps])
    np.testing.assert_allclose(corners, peer_outputs[f"grasp_corners_{i}"], atol=1e-3)


def test_decode_of_peer_raw_outputs_gives_peer_grasps(peer_outputs):
    from graspaudit.models.adapter import RawMaps

    raw = RawMaps(*(torch.from_numpy(peer_outputs[f"raw_{k}_0"]) for k in ("pos", "cos", "sin", "width")))
    decoded = decode(raw, 150.0, top_k=5)
    got = np.array([[g.row, g.col] for g in decoded.grasps])
    np.testing.assert_array_equal(got, peer_outputs["grasps_0"][:, :2].astype(int))


def test_rectangle_metric_gives_peer_iou_for_all_300_pairs(peer_outputs):
    pairs = peer_outputs["iou_pairs_corners"]
    expected = peer_outputs["iou_values"]
    assert len(pairs) == 300
    ours = np.array([rectangle_iou(a, b) for a, b in pairs])
    assert np.abs(ours - expected).max() <= 1e-6
    # the set is not trivial: both gated (angle) and overlapping pairs occur
    assert (expected == 0).sum() > 20 and (expected > 0.25).sum() > 20
