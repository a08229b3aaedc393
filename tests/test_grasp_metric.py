"""Grasp decoding conventions and the rectangle metric on hand-made cases."""

import numpy as np
import pytest

from graspaudit.grasp import peak_local_max, rectangle_corners
from graspaudit.imaging import gaussian_filter
from graspaudit.metric import grasp_correct, rectangle_angle, rectangle_iou

scipy_ndimage = pytest.importorskip("scipy.ndimage")


@pytest.mark.parametrize("sigma", [1.0, 2.0])
def test_gaussian_matches_scipy_nearest(sigma):
    image = np.random.default_rng(0).random((64, 80)).astype(np.float32)
    ours = gaussian_filter(image, sigma)
    theirs = scipy_ndimage.gaussian_filter(image, sigma, mode="nearest", truncate=4.0)
    assert ours.dtype == np.float32
    assert np.abs(ours - theirs).max() < 1e-6


def test_peaks_respect_spacing_border_and_threshold():
    q = np.zeros((100, 100), np.float32)
    q[50, 50], q[50, 60], q[75, 20], q[5, 50], q[30, 30], q[85, 50] = 0.9, 0.8, 0.7, 0.95, 0.1, 0.99
    peaks = peak_local_max(q, min_distance=20, threshold_abs=0.2)
    # (50,60) is within 20 px of the stronger (50,50); (5,50) and (85,50) lie in the 20 px border
    # (rows 0-19 and 80-99); (30,30) is below 0.2
    assert peaks.tolist() == [[50, 50], [75, 20]]
    assert peak_local_max(np.ones((50, 50), np.float32)).shape == (0, 2)


def test_angle_and_iou_conventions():
    a = rectangle_corners(50, 50, 0.3, 40, 20)
    assert rectangle_angle(a) == pytest.approx(0.3)
    assert rectangle_iou(a, a) == pytest.approx(1.0)
    # angles are compared modulo pi: a rectangle turned by pi is the same grasp
    assert rectangle_iou(a, rectangle_corners(50, 50, 0.3 + np.pi, 40, 20)) == pytest.approx(1.0)
    # beyond 30 degrees the IoU is zero however much they overlap
    assert rectangle_iou(a, rectangle_corners(50, 50, 0.3 + np.radians(31), 40, 20)) == 0.0
    assert rectangle_iou(a, rectangle_corners(50, 50, 0.3 + np.radians(29), 40, 20)) > 0.5
    # a shift of half the length gives IoU near 1/3
    shifted = rectangle_corners(50 - 20 * np.sin(0.3), 50 + 20 * np.cos(0.3), 0.3, 40, 20)
    assert rectangle_iou(a, shifted) == pytest.approx(1 / 3, abs=0.05)


def test_rectangle_metric_threshold():
    gt = [rectangle_corners(40, 40, 0.0, 30, 15)]
    assert grasp_correct(rectangle_corners(41, 41, 0.1, 30, 15), gt)
    assert not grasp_correct(rectangle_corners(80, 80, 0.0, 30, 15), gt)
