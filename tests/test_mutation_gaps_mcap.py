"""Which compressed images an MCAP reader decodes: png and jpeg (however the format names them),
never ROS's compressedDepth, whose PNG sits behind a header of its own (docs/mutation.md, group mcap)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from graspaudit.errors import BadInputError
from graspaudit.sources.ros_msgs import ImageMsg, color_pixels, depth_pixels


def _encoded(ext: str, image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(ext, image)
    assert ok
    return data.tobytes()


@pytest.mark.parametrize("fmt", ["png", "jpeg", "jpg", "bgr8; jpeg compressed bgr8", "rgb8; png compressed bgr8"])
def test_png_and_jpeg_colour_frames_decode_whatever_the_format_calls_them(fmt):
    bgr = np.zeros((8, 12, 3), np.uint8)
    bgr[..., 2] = 200  # red
    ext = ".png" if "png" in fmt else ".jpg"
    rgb = color_pixels(ImageMsg(0, 0, "", 0, _encoded(ext, bgr), format=fmt), "frame 1")
    assert rgb.shape == (8, 12, 3) and abs(int(rgb[..., 0].mean()) - 200) <= 2 and int(rgb[..., 2].max()) <= 2


@pytest.mark.parametrize("fmt", ["16uc1; compresseddepth png", "compresseddepth", "tiff", "webp", ""])
def test_other_compressions_are_refused_by_name(fmt):
    data = _encoded(".png", np.full((4, 4), 500, np.uint16))
    with pytest.raises(BadInputError) as info:
        depth_pixels(ImageMsg(0, 0, "", 0, data, format=fmt), "frame 2 of /camera/depth")
    assert info.value.message == (f"frame 2 of /camera/depth is compressed as {fmt!r}, which graspaudit cannot read "
                                  "(it reads png and jpeg)")
    assert info.value.hint == "record raw images, or png/jpeg compressed ones"


def test_a_16_bit_png_depth_frame_is_millimetres():
    depth = depth_pixels(ImageMsg(0, 0, "", 0, _encoded(".png", np.full((8, 10), 1250, np.uint16)), format="png"),
                         "frame 3")
    assert depth.dtype == np.float32 and depth.shape == (8, 10) and np.allclose(depth, 1.25)
