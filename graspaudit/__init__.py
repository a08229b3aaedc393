"""graspaudit: safety audits for AI grasp-detection models."""

__version__ = "0.1.0"


def _set_opencv_pixel_cap() -> None:
    """OpenCV reads its own pixel cap once, when cv2 loads, and many graspaudit modules import
    cv2: set it from the limits here, before any of them can (graspaudit.imaging says why)."""
    import os

    from graspaudit.errors import BadInputError
    from graspaudit.limits import Limits, current_limits

    try:
        cap = current_limits().image_pixels
    except BadInputError:  # a malformed GRASPAUDIT_LIMITS is reported by the command, not at import
        cap = Limits().image_pixels
    os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(cap))


_set_opencv_pixel_cap()
