"""Writing Observations as a ROS 2 MCAP recording, on the topics a RealSense camera uses."""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer

from graspaudit.errors import BadInputError
from graspaudit.observation import Observation
from graspaudit.sources import ros_msgs as rm
from graspaudit.sources.ros_msgs import McapTopics

COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
DEPTH_ENCODINGS = ("32FC1", "16UC1")
FRAME_ID = "camera_color_optical_frame"
_MASK_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def write_mcap(observations: Iterable[Observation], path: str | Path, topics: McapTopics = McapTopics(),
               fps: float = 30.0, *, depth_encoding: str = "32FC1", compression: str = "zstd",
               start_time_ns: int | None = None, chunk_size: int = 1 << 20) -> dict[str, Any]:
    """Record Observations as ROS 2 messages: colour (rgb8), depth (32FC1 m, or 16UC1 mm),
    CameraInfo, masks and a JSON ground-truth message per frame; returns a summary.

    Frame ``i`` is stamped ``start_time_ns + i / fps`` (default start: now). The file appears
    only when complete: it is written beside ``path`` and renamed at the end.
    """
    if depth_encoding not in DEPTH_ENCODINGS:
        raise BadInputError(f"depth encoding {depth_encoding!r} is not one graspaudit writes",
                            hint=f"use one of {', '.join(DEPTH_ENCODINGS)}")
    if compression not in COMPRESSIONS:
        raise BadInputError(f"compression {compression!r} is not one MCAP has",
                            hint=f"use one of {', '.join(COMPRESSIONS)}")
    if not (isinstance(fps, (int, float)) and 0 < fps < float("inf")):
        raise BadInputError(f"fps {fps!r} is not a positive number", hint="pass frames per second, e.g. 30")
    names = {"color": topics.color or rm.REALSENSE_4X.color, "depth": topics.depth or rm.REALSENSE_4X.depth,
             "camera_info": topics.camera_info or rm.REALSENSE_4X.camera_info,
             "ground_truth": topics.ground_truth or rm.GROUND_TRUTH_TOPIC}
    out = Path(path)
    partial = out.with_name(out.name + ".partial")
    start = time.time_ns() if start_time_ns is None else int(start_time_ns)
    counts: dict[str, int] = {}
    try:
        with open(partial, "wb") as stream:
            writer = Writer(stream, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
            schemas = {"image": writer.register_msgdef("sensor_msgs/msg/Image", rm.IMAGE_MSGDEF),
                       "info": writer.register_msgdef("sensor_msgs/msg/CameraInfo", rm.CAMERA_INFO_MSGDEF),
                       "string": writer.register_msgdef(rm.STRING_SCHEMA, rm.STRING_MSGDEF)}
            frames = 0
            for i, obs in enumerate(observations):
                stamp = start + int(round(i * 1e9 / fps))
                for topic, schema, message in _frame_messages(obs, i, stamp, names, topics, depth_encoding):
                    writer.write_message(topic, schemas[schema], message, log_time=stamp, publish_time=stamp)
                    counts[topic] = counts.get(topic, 0) + 1
                frames += 1
            if frames == 0:
                raise BadInputError("there are no observations to write", hint="give at least one frame")
            writer.finish()
        os.replace(partial, out)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return {"path": str(out), "bytes": out.stat().st_size, "frames": frames, "fps": float(fps),
            "start_time_ns": start, "duration_s": (frames - 1) / fps, "depth_encoding": depth_encoding,
            "compression": compression, "messages": counts}


def _frame_messages(obs: Observation, i: int, stamp: int, names: dict[str, str], topics: McapTopics,
                    depth_encoding: str) -> list[tuple[str, str, dict[str, Any]]]:
    """The ROS 2 messages of one frame, checked before any is written."""
    header = {"stamp": {"sec": stamp // 1_000_000_000, "nanosec": stamp % 1_000_000_000}, "frame_id": FRAME_ID}
    rgb, depth = obs.rgb, obs.depth_m
    if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
        raise BadInputError(f"frame {i} has {_what(rgb)} as its RGB image; an MCAP recording needs uint8 HxWx3",
                            hint="give every frame an RGB image")
    h, w = rgb.shape[:2]
    if not (isinstance(depth, np.ndarray) and depth.dtype.kind == "f" and depth.shape == (h, w)):
        raise BadInputError(f"frame {i} has {_what(depth)} as its depth; an MCAP recording needs float metres "
                            f"of the RGB image's size ({w}x{h})", hint="give every frame a depth image in metres")
    messages = [(names["color"], "image", {"header": header, **rm.image_fields(rgb, "rgb8")}),
                (names["depth"], "image", {"header": header, **rm.image_fields(_depth(depth, i, depth_encoding),
                                                                             depth_encoding)})]
    if obs.intrinsics is not None:
        k = obs.intrinsics
        if (k.width, k.height) != (w, h):
            raise BadInputError(f"frame {i}'s intrinsics are for {k.width}x{k.height} images, but its RGB is {w}x{h}",
                                hint="give intrinsics of the image's size")
        messages.append((names["camera_info"], "info", {"header": header, **rm.camera_info_fields(k)}))
    for name, mask in sorted(obs.masks.items()):
        if not _MASK_NAME.match(name):
            raise BadInputError(f"frame {i} has a mask named {name!r}, which cannot be a ROS topic name",
                                hint="name masks with letters, digits and _")
        mask = np.asarray(mask)
        if mask.shape != (h, w):
            raise BadInputError(f"frame {i}'s mask {name!r} is {mask.shape}, not the RGB image's {h}x{w}",
                                hint="give masks of the image's size")
        topic = (topics.masks or {}).get(name, rm.MASK_PREFIX + name)
        messages.append((topic, "image", {"header": header, **_mask_fields(mask, name, i)}))
    doc = rm.ground_truth_document(obs.ground_truth, obs.T_world_camera, obs.meta, stamp, i)
    messages.append((names["ground_truth"], "string", {"data": json.dumps(doc)}))
    return messages


def _what(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {value.shape}"
    return "nothing" if value is None else f"a {type(value).__name__}"


def _depth(depth_m: np.ndarray, i: int, encoding: str) -> np.ndarray:
    if encoding == "32FC1":
        return depth_m.astype("<f4", copy=False)
    holes = ~np.isfinite(depth_m) | (depth_m <= 0)
    mm = np.rint(np.where(holes, 0.0, depth_m.astype(np.float64) * 1000.0))
    if mm.max(initial=0) > 65535:
        raise BadInputError(f"frame {i} has depth up to {mm.max() / 1000:.1f} m, beyond 16UC1's 65.535 m",
                            hint="write depth as 32FC1")
    return mm.astype("<u2")


def _mask_fields(mask: np.ndarray, name: str, i: int) -> dict[str, Any]:
    if mask.dtype == np.bool_:
        return rm.image_fields(mask.astype(np.uint8) * 255, "mono8")
    if mask.dtype.kind in "iu":
        info = np.iinfo(np.int32)
        if mask.size and (mask.min() < info.min or mask.max() > info.max):
            raise BadInputError(f"frame {i}'s mask {name!r} has values beyond int32", hint="use int32 instance ids")
        return rm.image_fields(mask.astype("<i4"), "32SC1")
    if mask.dtype.kind == "f":
        return rm.image_fields(mask.astype("<f4"), "32FC1")
    raise BadInputError(f"frame {i}'s mask {name!r} is {mask.dtype}", hint="give bool, integer or float masks")
