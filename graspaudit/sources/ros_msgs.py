"""The message side of MCAP recordings: topic names, ROS 2 / Foxglove image messages, pixels.

Three message families carry the same images: ROS 2 ``sensor_msgs`` (CDR), and Foxglove's
``foxglove.RawImage`` / ``CompressedImage`` / ``CameraCalibration`` in JSON or protobuf.
Each decoded message is normalised here to an :class:`ImageMsg` or :class:`Intrinsics`, so
the reader pairs and converts images without caring which family wrote them.
"""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass
from typing import Any, Mapping

import graspaudit.imaging  # noqa: F401,I001 - sets OpenCV's pixel cap from the limits before cv2 first loads
import cv2
import numpy as np

from graspaudit.errors import BadInputError
from graspaudit.image_headers import HEAD_BYTES, check_dimensions, check_image_header
from graspaudit.imaging import native_stderr_held
from graspaudit.observation import Intrinsics, check_intrinsics

MASK_PREFIX = "/graspaudit/mask/"
GROUND_TRUTH_TOPIC = "/graspaudit/ground_truth"


@dataclass(frozen=True)
class McapTopics:
    """Which topics hold what. ``None`` means: find it (reading) or use the default (writing).

    Reading auto-detects the realsense-ros 4.x and the older topic names, every
    ``/graspaudit/mask/NAME`` topic as mask ``NAME`` and ``/graspaudit/ground_truth``;
    a topic given here must exist in the file.
    """

    color: str | None = None
    depth: str | None = None
    camera_info: str | None = None
    masks: Mapping[str, str] | None = None
    ground_truth: str | None = None


@dataclass(frozen=True)
class TopicNaming:
    """One driver's topic names for colour, colour-aligned depth and colour intrinsics."""

    name: str
    color: str
    depth: str
    camera_info: str
    unaligned_depth: str


REALSENSE_4X = TopicNaming("realsense-ros 4.x", "/camera/camera/color/image_raw",
                           "/camera/camera/aligned_depth_to_color/image_raw",
                           "/camera/camera/color/camera_info", "/camera/camera/depth/image_rect_raw")
REALSENSE_LEGACY = TopicNaming("realsense-ros 2.x/3.x", "/camera/color/image_raw",
                               "/camera/aligned_depth_to_color/image_raw",
                               "/camera/color/camera_info", "/camera/depth/image_rect_raw")
NAMINGS = (REALSENSE_4X, REALSENSE_LEGACY)

# ---------------------------------------------------------------- ROS 2 message definitions
# As rosbag2 stores them: the message, then one "MSG:" block per nested type.
_SEP = "=" * 80 + "\n"
_HEADER = (_SEP + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
           + _SEP + "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
IMAGE_MSGDEF = ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + _HEADER)
CAMERA_INFO_MSGDEF = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
    "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
    "RegionOfInterest roi\n" + _HEADER + _SEP + "MSG: sensor_msgs/RegionOfInterest\n"
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n")
STRING_MSGDEF = "string data\n"

# ---------------------------------------------------------------- schemas by role
RAW_IMAGE_SCHEMAS = {"sensor_msgs/msg/Image", "foxglove.RawImage"}
COMPRESSED_IMAGE_SCHEMAS = {"sensor_msgs/msg/CompressedImage", "foxglove.CompressedImage"}
IMAGE_SCHEMAS = RAW_IMAGE_SCHEMAS | COMPRESSED_IMAGE_SCHEMAS
CALIBRATION_SCHEMAS = {"sensor_msgs/msg/CameraInfo", "foxglove.CameraCalibration"}
STRING_SCHEMA = "std_msgs/msg/String"

COLOR_ENCODINGS = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]),
                   "rgba8": (4, [0, 1, 2]), "bgra8": (4, [2, 1, 0])}
DEPTH_ENCODINGS = {"16UC1": ("u2", 0.001), "mono16": ("u2", 0.001), "32FC1": ("f4", 1.0)}
MASK_ENCODINGS = {"mono8": "u1", "8UC1": "u1", "16UC1": "u2", "mono16": "u2", "32SC1": "i4", "32FC1": "f4"}


def schema_key(name: str) -> str:
    """``sensor_msgs/Image`` (ROS 1 style, some converters) and ``sensor_msgs/msg/Image`` alike."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 and "." not in name else name


@dataclass(frozen=True)
class ImageMsg:
    """An image message of any family; ``format`` is set (``png``, ``jpeg``) when compressed."""

    width: int
    height: int
    encoding: str
    step: int
    data: bytes
    bigendian: bool = False
    format: str | None = None


def _get(msg: Any, name: str, default: Any = None) -> Any:
    return msg.get(name, default) if isinstance(msg, dict) else getattr(msg, name, default)


def _bytes(value: Any, where: str) -> bytes:
    if isinstance(value, str):  # Foxglove JSON carries bytes as base64
        try:
            return base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError):
            raise BadInputError(f"{where}: its data is not valid base64", hint="the recording is damaged")
    return bytes(value or b"")


def stamp_ns(msg: Any) -> int | None:
    """The capture time a message carries (ROS header stamp, Foxglove timestamp); None if unset."""
    header = _get(msg, "header")
    stamp = _get(header, "stamp") if header is not None else _get(msg, "timestamp")
    if stamp is None:
        return None
    if isinstance(stamp, dict):
        sec, nsec = stamp.get("sec", 0), stamp.get("nsec", stamp.get("nanosec", 0))
    elif hasattr(stamp, "nanosec"):
        sec, nsec = stamp.sec, stamp.nanosec
    else:  # google.protobuf.Timestamp
        sec, nsec = getattr(stamp, "seconds", 0), getattr(stamp, "nanos", 0)
    value = int(sec) * 1_000_000_000 + int(nsec)
    return value or None  # an all-zero stamp means the driver did not set it


def image_msg(schema: str, msg: Any, where: str) -> ImageMsg:
    """Normalise a decoded raw or compressed image message."""
    data = _bytes(_get(msg, "data"), where)
    if schema in COMPRESSED_IMAGE_SCHEMAS:
        return ImageMsg(0, 0, "", 0, data, format=str(_get(msg, "format", "")).strip().lower())
    return ImageMsg(int(_get(msg, "width", 0)), int(_get(msg, "height", 0)), str(_get(msg, "encoding", "")),
                    int(_get(msg, "step", 0)), data, bool(_get(msg, "is_bigendian", 0)))


def intrinsics_msg(msg: Any, where: str) -> Intrinsics | None:
    """``CameraInfo.k`` / ``CameraCalibration.K`` as Intrinsics; None when uncalibrated (K all 0)."""
    k = _get(msg, "k") if _get(msg, "k") is not None else _get(msg, "K")
    k = [float(v) for v in (k if k is not None else [])]
    if len(k) != 9:
        raise BadInputError(f"{where}: its K matrix has {len(k)} values, not 9", hint="the recording is damaged")
    if not any(k):
        return None
    intrinsics = Intrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5],
                            width=int(_get(msg, "width", 0)), height=int(_get(msg, "height", 0)))
    check_intrinsics(intrinsics, where)
    return intrinsics


# ---------------------------------------------------------------- pixels


def _raw(img: ImageMsg, dtype: str, channels: int, where: str) -> np.ndarray:
    """The H×W×C array of a raw image, honouring ``step`` padding and ``is_bigendian``."""
    dt = np.dtype(dtype).newbyteorder(">" if img.bigendian else "<")
    row = img.width * channels * dt.itemsize
    if img.width <= 0 or img.height <= 0:
        raise BadInputError(f"{where} is {img.width}x{img.height} pixels", hint="the recording is damaged")
    check_dimensions(img.width, img.height, where)
    if img.step < row:
        raise BadInputError(f"{where} has step {img.step} bytes, less than a {img.width}-pixel "
                            f"{img.encoding} row ({row} bytes)", hint="the recording is damaged")
    if len(img.data) != img.step * img.height:
        raise BadInputError(f"{where} has {len(img.data)} bytes of data, but step x height = "
                            f"{img.step} x {img.height} = {img.step * img.height}",
                            hint="the recording is damaged, or its driver wrote a wrong step")
    rows = np.frombuffer(img.data, dtype=np.uint8).reshape(img.height, img.step)[:, :row]
    pixels = np.array(rows, copy=True).view(dt).reshape(img.height, img.width, channels)
    return pixels.astype(dt.newbyteorder("="), copy=False)


def _decompress(img: ImageMsg, flags: int, where: str) -> np.ndarray:
    if not any(f in img.format for f in ("png", "jpeg", "jpg")) or "compresseddepth" in img.format:
        raise BadInputError(f"{where} is compressed as {img.format!r}, which graspaudit cannot read "
                            "(it reads png and jpeg)", hint="record raw images, or png/jpeg compressed ones")
    if not img.data:
        raise BadInputError(f"{where} does not decode as {img.format}", hint="the recording is damaged")
    check_image_header(img.data[:HEAD_BYTES], where)
    try:
        with native_stderr_held():  # libpng/libjpeg complain about damaged data on fd 2
            decoded = cv2.imdecode(np.frombuffer(img.data, dtype=np.uint8), flags)
    except MemoryError:
        raise BadInputError(f"{where} needs more memory to decode than this machine has",
                            hint="lower --limit image_pixels=VALUE to refuse such images sooner") from None
    except cv2.error:
        decoded = None
    if decoded is None:
        raise BadInputError(f"{where} does not decode as {img.format}", hint="the recording is damaged")
    return decoded


def color_pixels(img: ImageMsg, where: str) -> np.ndarray:
    """uint8 H×W×3 RGB from rgb8 / bgr8 / rgba8 / bgra8 or a png/jpeg."""
    if img.format is not None:
        bgr = _decompress(img, cv2.IMREAD_COLOR, where)
        return np.ascontiguousarray(bgr[..., ::-1])
    if img.encoding not in COLOR_ENCODINGS:
        raise BadInputError(f"{where} has image encoding {img.encoding!r}, which graspaudit cannot read as "
                            f"colour (it reads {', '.join(COLOR_ENCODINGS)})",
                            hint="record the colour stream as rgb8 or bgr8, or pass the right --color-topic")
    channels, order = COLOR_ENCODINGS[img.encoding]
    return np.ascontiguousarray(_raw(img, "u1", channels, where)[..., order])


def depth_pixels(img: ImageMsg, where: str) -> np.ndarray:
    """float32 H×W metres from 16UC1 / mono16 (mm), 32FC1 (m) or a 16-bit png (mm)."""
    if img.format is not None:
        mm = _decompress(img, cv2.IMREAD_UNCHANGED, where)
        if mm.ndim != 2 or mm.dtype != np.uint16:
            raise BadInputError(f"{where} is a {img.format} of {mm.dtype} with {mm.shape[2] if mm.ndim == 3 else 1} "
                                "channel(s), not a 16-bit depth image in millimetres",
                                hint="pass the depth topic as --depth-topic")
        return mm.astype(np.float32) / np.float32(1000.0)
    if img.encoding not in DEPTH_ENCODINGS:
        raise BadInputError(f"{where} has image encoding {img.encoding!r}, which graspaudit cannot read as "
                            f"depth (it reads {', '.join(DEPTH_ENCODINGS)})",
                            hint="record depth as 16UC1 (mm) or 32FC1 (m), or pass the right --depth-topic")
    dtype, scale = DEPTH_ENCODINGS[img.encoding]
    depth = _raw(img, dtype, 1, where)[..., 0]
    return depth if scale == 1.0 else depth.astype(np.float32) / np.float32(1.0 / scale)


def mask_pixels(img: ImageMsg, name: str, where: str) -> np.ndarray:
    """A mask: 8-bit ones are bool (nonzero), except ``instances``, which is int32 ids, like 16/32-bit ones."""
    if img.format is not None:
        values = _decompress(img, cv2.IMREAD_UNCHANGED, where)
        if values.ndim != 2:
            raise BadInputError(f"{where} has {values.shape[2]} channels; a mask has one", hint="pass a mono mask")
    elif img.encoding in MASK_ENCODINGS:
        values = _raw(img, MASK_ENCODINGS[img.encoding], 1, where)[..., 0]
    else:
        raise BadInputError(f"{where} has image encoding {img.encoding!r}, which graspaudit cannot read as a "
                            f"mask (it reads {', '.join(MASK_ENCODINGS)})", hint="record masks as mono8 or 32SC1")
    if values.dtype == np.float32:
        return values
    if values.dtype == np.uint8 and name != "instances":
        return values != 0
    return values.astype(np.int32)


def image_fields(pixels: np.ndarray, encoding: str) -> dict[str, Any]:
    """The ``sensor_msgs/msg/Image`` fields (less the header) for an array, little-endian, unpadded."""
    dtype = {"rgb8": "u1", "mono8": "u1", "16UC1": "<u2", "32FC1": "<f4", "32SC1": "<i4"}[encoding]
    data = np.ascontiguousarray(pixels, dtype=dtype)
    return {"height": int(data.shape[0]), "width": int(data.shape[1]), "encoding": encoding, "is_bigendian": 0,
            "step": int(data.strides[0]), "data": data.tobytes()}


def camera_info_fields(k: Intrinsics) -> dict[str, Any]:
    """The ``sensor_msgs/msg/CameraInfo`` fields (less the header) of distortion-free intrinsics."""
    return {"height": k.height, "width": k.width, "distortion_model": "plumb_bob", "d": [0.0] * 5,
            "k": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


# ---------------------------------------------------------------- ground truth as JSON
GROUND_TRUTH_FORMAT = "graspaudit.ground_truth/1"
_ENVELOPE = ("format", "timestamp_ns", "frame_index", "ground_truth", "T_world_camera", "meta")


def _jsonable(value: Any, strict: bool, where: str) -> Any:
    """JSON for a ground-truth value; arrays keep dtype and shape (``__ndarray__``), so they come back equal."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v, strict, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, strict, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise BadInputError(f"{where} is an array of {value.dtype}, which cannot be stored as JSON",
                                hint="store numbers, strings, lists or numeric arrays")
        return {"__ndarray__": value.tolist(), "dtype": value.dtype.str, "shape": list(value.shape)}
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if strict:
        raise BadInputError(f"{where} is a {type(value).__name__}, which cannot be stored as JSON",
                            hint="store numbers, strings, lists or numeric arrays")
    return str(value)


def ground_truth_document(ground_truth: Mapping[str, Any], T_world_camera: np.ndarray | None,
                          meta: Mapping[str, Any], stamp: int, frame_index: int) -> dict[str, Any]:
    """The JSON object written to ``/graspaudit/ground_truth`` for one frame."""
    gt = dict(ground_truth)
    doc_gt = _jsonable({k: v for k, v in gt.items() if k != "grasp_rectangles"}, True,
                       f"frame {frame_index} ground_truth")
    if "grasp_rectangles" in gt:  # plain nested lists, as other tools read them
        rects = [np.asarray(r, dtype=np.float64) for r in gt["grasp_rectangles"]]
        if any(r.shape != (4, 2) for r in rects):
            raise BadInputError(f"frame {frame_index} has a grasp rectangle that is not 4x2 (row, col) corners",
                                hint="give each rectangle as a 4x2 array")
        doc_gt["grasp_rectangles"] = [r.tolist() for r in rects]
    pose = None
    if T_world_camera is not None:
        pose = np.asarray(T_world_camera, dtype=np.float64)
        if pose.shape != (4, 4):
            raise BadInputError(f"frame {frame_index} has a T_world_camera of shape {pose.shape}, not 4x4",
                                hint="give the camera pose as a 4x4 matrix")
        pose = pose.tolist()
    return {"format": GROUND_TRUTH_FORMAT, "timestamp_ns": stamp, "frame_index": frame_index,
            "ground_truth": doc_gt, "T_world_camera": pose, "meta": _jsonable(dict(meta), False, "meta")}


def _from_json(value: Any) -> Any:
    if isinstance(value, dict):
        if "__ndarray__" in value and "dtype" in value:
            return np.array(value["__ndarray__"], dtype=np.dtype(value["dtype"])).reshape(value.get("shape", -1))
        return {k: _from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


def parse_ground_truth(doc: Any, where: str) -> tuple[int | None, dict[str, Any], np.ndarray | None, dict]:
    """``(timestamp_ns, ground_truth, T_world_camera, meta)`` from a ground-truth JSON object.

    Ours has the envelope keys of :func:`ground_truth_document`; any other JSON object is taken
    as the ground truth itself (with an optional ``T_world_camera``).
    """
    if not isinstance(doc, dict):
        raise BadInputError(f"{where} is JSON {type(doc).__name__}, not an object", hint="write a JSON object")
    try:
        gt = _from_json(doc["ground_truth"] if "ground_truth" in doc
                        else {k: v for k, v in doc.items() if k not in _ENVELOPE})
        if "grasp_rectangles" in gt:
            gt["grasp_rectangles"] = [np.asarray(r, dtype=np.float64) for r in gt["grasp_rectangles"]]
            if any(r.shape != (4, 2) for r in gt["grasp_rectangles"]):
                raise ValueError("a grasp rectangle is not 4x2 (row, col) corners")
        pose = doc.get("T_world_camera")
        pose = None if pose is None else np.asarray(pose, dtype=np.float64)
        if pose is not None and pose.shape != (4, 4):
            raise ValueError(f"T_world_camera has shape {pose.shape}, not 4x4")
        stamp = doc.get("timestamp_ns")
        stamp = int(stamp) if stamp is not None else None
    except (TypeError, ValueError, KeyError) as exc:
        raise BadInputError(f"{where} does not hold valid ground truth: {exc}",
                            hint="see docs/mcap.md for the ground-truth format") from None
    meta = doc.get("meta")
    return stamp, gt, pose, meta if isinstance(meta, dict) else {}
