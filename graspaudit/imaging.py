"""Image plumbing: fitting camera images to a model's input, filters, and image files."""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import cv2
import numpy as np

from graspaudit.errors import BadInputError
from graspaudit.image_headers import HEAD_BYTES, SUPPORTED, check_image_header, check_npy_header

#: OpenCV's own pixel cap, which it reads once, when cv2 loads: graspaudit/__init__.py sets it
#: from the limits in force then (GRASPAUDIT_LIMITS, not --limit), before any module imports cv2.
#: The header check below is the real guard; this one backs it for a header that lies.
OPENCV_CAP_ENV = "OPENCV_IO_MAX_IMAGE_PIXELS"

if TYPE_CHECKING:
    from graspaudit.contract import InputContract


@dataclass(frozen=True)
class FitTransform:
    """Maps model-input pixels back to camera-image pixels: ``image = offset + (map + ½)·scale - ½``."""

    source_shape: tuple[int, int]
    crop_box: tuple[int, int, int, int]  # top, left, height, width of the region fed to the model
    input_size: tuple[int, int]

    @classmethod
    def for_contract(cls, shape: tuple[int, ...], contract: "InputContract") -> "FitTransform":
        h, w = int(shape[0]), int(shape[1])
        ih, iw = contract.input_size
        if contract.fit == "center_crop":
            if h < ih or w < iw:
                raise BadInputError(
                    f"the image is {w}x{h} but the model crops a {iw}x{ih} centre region from it",
                    hint="give a larger image, or load the model with --fit resize")
            box = ((h - ih) // 2, (w - iw) // 2, ih, iw)
        elif contract.fit == "resize":
            box = (0, 0, h, w)
        else:  # crop_resize: the largest centred region with the input's aspect ratio
            scale = min(h / ih, w / iw)
            ch, cw = int(round(ih * scale)), int(round(iw * scale))
            box = ((h - ch) // 2, (w - cw) // 2, ch, cw)
        return cls((h, w), box, (ih, iw))

    @property
    def scale_rc(self) -> tuple[float, float]:
        return self.crop_box[2] / self.input_size[0], self.crop_box[3] / self.input_size[1]

    def to_image(self, row: float, col: float) -> tuple[float, float]:
        sr, sc = self.scale_rc
        return self.crop_box[0] + (row + 0.5) * sr - 0.5, self.crop_box[1] + (col + 0.5) * sc - 0.5

    def corners_to_input(self, corners: np.ndarray) -> np.ndarray:
        """Rectangle corners (row, col) from camera-image pixels to model-input pixels."""
        sr, sc = self.scale_rc
        out = np.asarray(corners, dtype=np.float64).copy()
        out[..., 0] = (out[..., 0] - self.crop_box[0] + 0.5) / sr - 0.5
        out[..., 1] = (out[..., 1] - self.crop_box[1] + 0.5) / sc - 0.5
        return out

    def angle_length_to_image(self, angle: float, length: float) -> tuple[float, float]:
        """A jaw line (angle to the x-axis, y up; length in map px) in image pixels."""
        sr, sc = self.scale_rc
        dx, dy = np.cos(angle) * sc, np.sin(angle) * sr
        return float(np.arctan2(dy, dx)), float(length * np.hypot(dx, dy))


def fit_image(image: np.ndarray, transform: FitTransform, size: tuple[int, int]) -> np.ndarray:
    """Crop (and resize, if the transform says so) an image to the model's input size."""
    top, left, h, w = transform.crop_box
    region = image[top: top + h, left: left + w]
    if (h, w) == tuple(size):
        return region
    return cv2.resize(region, (size[1], size[0]), interpolation=cv2.INTER_AREA if h > size[0] else cv2.INTER_LINEAR)


def _missing(depth_m: np.ndarray) -> np.ndarray:
    """Where depth is missing: NaN, inf, or 0 and below."""
    return ~np.isfinite(depth_m) | (depth_m <= 0)


def fill_depth_holes(depth_m: np.ndarray) -> np.ndarray:
    """Fill missing depth (NaN, inf or 0) by inpainting, as GG-CNN's camera path does."""
    missing = _missing(depth_m)
    if not missing.any():
        return depth_m
    clean = np.where(missing, 0.0, depth_m).astype(np.float32)
    scale = float(np.abs(clean).max()) or 1.0
    padded = cv2.copyMakeBorder(clean / scale, 1, 1, 1, 1, cv2.BORDER_DEFAULT)
    mask = cv2.copyMakeBorder(missing.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_DEFAULT)
    filled = cv2.inpaint(padded, mask, 1, cv2.INPAINT_NS)[1:-1, 1:-1]
    return (filled * scale).astype(np.float32)


def missing_depth(depth_m: np.ndarray, how: str) -> np.ndarray:
    """Missing depth (NaN, inf or 0 and below) as a model's contract says it reaches the network:
    ``inpaint`` (filled from around it, :func:`fill_depth_holes`) or ``zero`` (0 m, as a
    RealSense records a pixel it could not measure, for models trained on raw depth)."""
    if how == "inpaint":
        return fill_depth_holes(depth_m)
    if how == "zero":
        missing = _missing(depth_m)
        return np.where(missing, 0.0, depth_m).astype(np.float32) if missing.any() else depth_m
    raise ValueError(f"missing_depth {how!r}")


def gaussian_kernel(sigma: float, truncate: float = 4.0) -> np.ndarray:
    radius = int(truncate * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    phi = np.exp(-0.5 / (sigma * sigma) * x * x)
    return phi / phi.sum()


def gaussian_filter(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur equal to scipy's ``gaussian_filter`` (mode nearest, truncate 4), which
    skimage's ``gaussian`` calls; float32 in, float32 out (within 2e-7 relative of scipy)."""
    dtype = np.float64 if image.dtype == np.float64 else np.float32
    kernel = gaussian_kernel(sigma).astype(dtype)
    depth = cv2.CV_64F if dtype == np.float64 else cv2.CV_32F
    return cv2.sepFilter2D(np.ascontiguousarray(image, dtype=dtype), depth, kernel, kernel,
                           borderType=cv2.BORDER_REPLICATE)


def read_rgb(path: str | Path) -> np.ndarray:
    """An RGB image file (PNG, JPEG, TIFF, BMP) as uint8 H×W×3 in RGB order; its header is
    checked against the pixel limits before it is decoded."""
    path = _existing(path, "RGB image")
    header = check_image_header(_head(path), str(path), _reader(path))
    image = _imread(path, f"give a {SUPPORTED} colour image", header.width * header.height)
    if image.ndim == 2 or image.shape[2] not in (3, 4):
        raise BadInputError(f"{path} has {1 if image.ndim == 2 else image.shape[2]} channel(s); an RGB image has 3")
    if image.dtype != np.uint8:
        raise BadInputError(f"{path} has {image.dtype} pixels; RGB images must be 8-bit",
                            hint="save it as an 8-bit PNG or JPEG")
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path) -> np.ndarray:
    """A depth file as float32 metres: float TIFF/.npy in metres, or a 16-bit PNG in millimetres;
    its header is checked against the pixel limits before it is decoded."""
    path = _existing(path, "depth image")
    head = _head(path)
    if path.suffix.lower() == ".npy" or head.startswith(b"\x93NUMPY"):
        check_npy_header(head, str(path))
        try:
            depth = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise BadInputError(f"{path} is not a readable .npy array ({exc})") from None
        except MemoryError:
            raise _out_of_memory(path) from None
    else:
        header = check_image_header(head, str(path), _reader(path))
        depth = _imread(path, "give a float32 TIFF in metres, a 16-bit PNG in millimetres, or a .npy",
                        header.width * header.height)
    if depth.ndim == 3:
        raise BadInputError(f"{path} has {depth.shape[2]} channels; a depth image has one")
    if depth.dtype == np.uint16:
        return depth.astype(np.float32) / 1000.0
    if not np.issubdtype(depth.dtype, np.floating):
        raise BadInputError(f"{path} has {depth.dtype} pixels; depth must be float metres or 16-bit millimetres")
    return depth.astype(np.float32)


def check_image_file(path: str | Path) -> None:
    """Check an image file's header against the pixel limits and the minimum size, before a
    decoder sees it (for readers that decode it themselves, e.g. as greyscale)."""
    path = _existing(path, "image")
    check_image_header(_head(path), str(path), _reader(path))


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(HEAD_BYTES)
    except OSError as exc:
        raise BadInputError(f"{path} cannot be read ({exc.strerror or exc})", hint="check its permissions") from None


def _reader(path: Path):
    def read_at(offset: int, n: int) -> bytes:
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read(n)
    return read_at


#: serialises the redirection of file descriptor 2 (two decoders in two threads would restore
#: each other's descriptors out of order); re-entrant, and held across fork so that a child is
#: never born with fd 2 pointing into a parent's pipe or with this lock taken for good
_FD2_LOCK = threading.RLock()
os.register_at_fork(before=_FD2_LOCK.acquire, after_in_parent=_FD2_LOCK.release,
                    after_in_child=_FD2_LOCK.release)
#: what is kept of a library's output in one decode (a pipe's buffer; the rest is dropped)
NATIVE_BYTES = 1 << 16
_OPENCV_LOG = re.compile(r"^\[\s*[A-Z]+:\S*\]\s+(?:global\s+)?\S+:\d+\s+(?:\S+\s+)?")


@contextlib.contextmanager
def native_stderr_held() -> Iterator[list[str]]:
    """Keep what C code writes to file descriptor 2 inside the block (libpng, libjpeg and libtiff
    complaining about a damaged file, OpenCV's log) off the user's terminal, where it would
    stand beside graspaudit's one error line. The yielded list holds those lines once the block
    has ended, for an error message to quote. Use it around decoders of untrusted bytes only:
    while it is open, anything else written to fd 2, from any thread, is held too."""
    said: list[str] = []
    with _FD2_LOCK:
        try:
            sys.stderr.flush()  # Python's own pending output goes out first, not into the pipe
        except (AttributeError, ValueError, OSError):
            pass
        try:
            saved = os.dup(2)
        except OSError:  # no fd 2 at all: nothing reaches a terminal anyway
            yield said
            return
        read_end, write_end = os.pipe()
        try:
            for fd in (read_end, write_end):  # a chatty decoder drops its excess, never blocks on a full pipe
                os.set_blocking(fd, False)
            os.dup2(write_end, 2)
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            os.close(write_end)
            try:
                data = os.read(read_end, NATIVE_BYTES)
            except BlockingIOError:
                data = b""
            os.close(read_end)
            said.extend(line.strip() for line in data.decode("utf-8", "replace").splitlines() if line.strip())


def native_reason(said: list[str]) -> str:
    """The most telling line a decoder printed (its first error, else its first line), without
    OpenCV's log prefix, for a one-line message; empty if it printed nothing usable."""
    lines = [_OPENCV_LOG.sub("", line) for line in said if "\x1b" not in line and "\r" not in line]
    errors = [line for line in lines if "error" in line.lower()]
    reason = (errors or lines or [""])[0]
    return reason if len(reason) <= 160 else reason[:157] + "..."


def _imread(path: Path, hint: str, pixels: int) -> np.ndarray:
    reason = ""
    try:
        with native_stderr_held() as said:
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except MemoryError:
        raise _out_of_memory(path) from None
    except cv2.error as exc:
        image, reason = None, str(exc).strip().splitlines()[-1]
    reason = reason or native_reason(said)
    if image is None:
        cap = os.environ.get(OPENCV_CAP_ENV, "")
        if cap.isdigit() and pixels > int(cap):
            raise BadInputError(f"{path} has {pixels:,} pixels, more than OpenCV's own cap {OPENCV_CAP_ENV}={cap} "
                                "(set from the limits when graspaudit starts)",
                                hint="raise both with GRASPAUDIT_LIMITS=image_pixels=VALUE rather than --limit")
        raise BadInputError(f"{path} is not an image file OpenCV can read" + (f" ({reason})" if reason else ""),
                            hint=hint)
    return image


def _out_of_memory(path: Path) -> BadInputError:
    return BadInputError(f"{path} needs more memory to decode than this machine has",
                         hint="give a smaller image, or lower --limit image_pixels=VALUE to refuse such files sooner")


def _existing(path: str | Path, what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise BadInputError(f"{what} {path} does not exist", hint="check the path")
    if not path.is_file():
        raise BadInputError(f"{what} {path} is not a file")
    if path.stat().st_size == 0:
        raise BadInputError(f"{what} {path} is empty")
    return path
