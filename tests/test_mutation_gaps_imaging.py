"""Where a grasp found on the model's input lands in the camera image, for each way an image is
fitted to the input, and the hints of two refusals (docs/mutation.md, group imaging)."""

from __future__ import annotations

import numpy as np
import pytest

from graspaudit.errors import BadInputError
from graspaudit.image_headers import read_header
from graspaudit.imaging import FitTransform, read_depth


def test_a_centre_crop_maps_each_input_pixel_onto_the_image_pixel_it_was_cut_from():
    t = FitTransform((480, 640), (128, 208, 224, 224), (224, 224))  # GR-ConvNet's 224 px centre crop
    assert t.scale_rc == (1.0, 1.0)
    assert t.to_image(0, 0) == (128.0, 208.0)
    assert t.to_image(10, 20) == (138.0, 228.0)
    assert t.to_image(223, 223) == (351.0, 431.0)


def test_a_resize_maps_pixel_centres_to_pixel_centres():
    # a 200x300 image resized to 100x100: one input pixel covers 2 rows and 3 columns
    t = FitTransform((200, 300), (0, 0, 200, 300), (100, 100))
    assert t.scale_rc == (2.0, 3.0)
    assert t.to_image(0, 0) == (0.5, 1.0)  # the centre of the first 2x3 block
    assert t.to_image(99, 99) == (198.5, 298.0)
    assert t.to_image(-0.5, -0.5) == (-0.5, -0.5)  # the input's outer edge is the image's
    assert t.to_image(99.5, 99.5) == (199.5, 299.5)
    # and corners go back the other way
    corners = np.array([[[0.5, 1.0], [198.5, 298.0]]])
    assert np.allclose(t.corners_to_input(corners), [[[0.0, 0.0], [99.0, 99.0]]])


def test_a_crop_resize_offsets_and_scales_both_axes():
    t = FitTransform((100, 300), (0, 50, 100, 200), (50, 100))  # the centred 100x200 region, halved
    assert t.scale_rc == (2.0, 2.0)
    assert t.to_image(0, 0) == (0.5, 50.5)
    assert t.to_image(10, 30) == (20.5, 110.5)
    row, col = t.to_image(3.25, 7.75)
    assert np.allclose(t.corners_to_input(np.array([[row, col]])), [[3.25, 7.75]])


def test_a_truncated_png_header_says_to_re_save_the_image():
    with pytest.raises(BadInputError) as info:
        read_header(b"\x89PNG\r\n\x1a\n" + b"\x00" * 8, "x.png")
    assert info.value.message == "x.png is a truncated or damaged PNG file (its header is incomplete)"
    assert info.value.hint == "re-save the image"


def test_a_depth_array_too_big_for_memory_says_how_to_refuse_it_sooner(tmp_path, monkeypatch):
    path = tmp_path / "depth.npy"
    np.save(path, np.ones((8, 8), np.float32))

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(np, "load", no_memory)
    with pytest.raises(BadInputError) as info:
        read_depth(path)
    assert info.value.message == f"{path} needs more memory to decode than this machine has"
    assert info.value.hint == "give a smaller image, or lower --limit image_pixels=VALUE to refuse such files sooner"
