"""MCAP recordings: ROS 2 and Foxglove (JSON, protobuf) camera topics in, a bit-exact round trip
out, and every damaged or unfit file a one-line BadInputError that says how much was readable."""

from __future__ import annotations

import base64
import importlib.util
import io
import json
import re
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import pytest
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.observation import Intrinsics, Observation
from graspaudit.sources import ros_msgs as rm
from graspaudit.sources.mcap import McapTopics, Pairer, Item, mcap_info, read_mcap, write_mcap

REPO = Path(__file__).resolve().parent.parent
RS4, LEGACY = rm.REALSENSE_4X, rm.REALSENSE_LEGACY
H, W = 48, 64
T0 = 1_700_000_000_000_000_000
MS = 1_000_000


# ---------------------------------------------------------------- helpers


def observations(n: int, h: int = H, w: int = W, seed: int = 0) -> list[Observation]:
    """Random frames (worst case for compression and for a bit-exact check) with every field set."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        depth = (0.4 + rng.random((h, w))).astype(np.float32)
        depth[rng.random((h, w)) < 0.05] = np.nan
        depth[0, :3] = 0.0
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(size=3)
        out.append(Observation(
            rng.integers(0, 256, (h, w, 3), dtype=np.uint8), depth,
            Intrinsics(float(w) * 0.9, float(w) * 0.91, w / 2 - 0.5, h / 2 - 0.5, w, h), pose,
            masks={"hand": rng.random((h, w)) < 0.3, "instances": rng.integers(0, 7, (h, w)).astype(np.int32)},
            ground_truth={"grasp_rectangles": [rng.random((4, 2)) * h for _ in range(2)],
                          "quality": rng.random((3, 2)).astype(np.float32), "object": "mug", "index": i},
            meta={"source": "synthetic", "seed": 0}))
    return out


def drain(frames: Iterator[Observation]) -> list[Observation]:
    return list(frames)


def fails(path: Path, *needles: str, info: bool = False, **kwargs: Any) -> str:
    """Reading ``path`` raises BadInputError (nothing else), exit code 3, one line holding ``needles``."""
    with pytest.raises(BadInputError) as caught:
        if info:
            mcap_info(path, **kwargs)
        else:
            drain(read_mcap(path, **kwargs))
    err = caught.value
    assert err.exit_code == ExitCode.BAD_INPUT
    line = err.one_line()
    assert "\n" not in line and "Traceback" not in line
    for needle in needles:
        assert needle in line, line
    return line


def stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


class RosBag:
    """Hand-made ROS 2 messages, for what write_mcap never writes (other encodings, bad data)."""

    def __init__(self, path: Path, compression: CompressionType = CompressionType.ZSTD,
                 mcap_writer: McapWriter | None = None):
        if mcap_writer is None:
            self.writer = Ros2Writer(str(path), compression=compression)
        else:  # a writer with other options than mcap_ros2 offers
            self.writer = Ros2Writer(io.BytesIO())
            self.writer._writer = mcap_writer
            mcap_writer.start(profile="ros2", library="test")
        self.image_schema = self.writer.register_msgdef("sensor_msgs/msg/Image", rm.IMAGE_MSGDEF)
        self.info_schema = self.writer.register_msgdef("sensor_msgs/msg/CameraInfo", rm.CAMERA_INFO_MSGDEF)
        self.string_schema = self.writer.register_msgdef(rm.STRING_SCHEMA, rm.STRING_MSGDEF)

    def image(self, topic: str, t: int, pixels: np.ndarray | None = None, encoding: str = "rgb8", *,
              data: bytes | None = None, step: int | None = None, big: bool = False, log_time: int | None = None,
              size: tuple[int, int] | None = None) -> None:
        h, w = size or pixels.shape[:2]
        if data is None:
            row = np.ascontiguousarray(pixels).reshape(h, -1).view(np.uint8)
            if big:
                row = np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder(">"))).reshape(h, -1).view(np.uint8)
            pad = (step or row.shape[1]) - row.shape[1]
            data = np.concatenate([row, np.full((h, pad), 0xAB, np.uint8)], axis=1).tobytes()
            step = step or row.shape[1]
        msg = {"header": {"stamp": stamp(t), "frame_id": "cam"}, "height": h, "width": w, "encoding": encoding,
               "is_bigendian": int(big), "step": step if step is not None else len(data) // h, "data": data}
        self.writer.write_message(topic, self.image_schema, msg, log_time=t if log_time is None else log_time)

    def camera_info(self, topic: str, t: int, k: Intrinsics) -> None:
        self.writer.write_message(topic, self.info_schema, {"header": {"stamp": stamp(t), "frame_id": "cam"},
                                                            **rm.camera_info_fields(k)}, log_time=t)

    def string(self, topic: str, t: int, text: str) -> None:
        self.writer.write_message(topic, self.string_schema, {"data": text}, log_time=t)

    def close(self) -> None:
        self.writer.finish()


def rgbd(rng: np.random.Generator, h: int = H, w: int = W) -> tuple[np.ndarray, np.ndarray]:
    return (rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            rng.integers(300, 2000, (h, w), dtype=np.uint16))


def message_ends(path: Path) -> list[tuple[str, int]]:
    """(topic, byte where the chunk holding the message ends) for each message, in file order."""
    out = []
    with open(path, "rb") as f:
        for _, channel, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            out.append((channel.topic, f.tell()))
    return out


def frames_within(path: Path, byte: int) -> int:
    """Frames whose colour and depth messages both lie in chunks that end by ``byte``."""
    ends = message_ends(path)
    color = [e for t, e in ends if t == RS4.color]
    depth = [e for t, e in ends if t == RS4.depth]
    return sum(1 for c, d in zip(color, depth) if c <= byte and d <= byte)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> dict[str, Path]:
    """30 small frames, one per chunk, zstd-compressed and uncompressed."""
    d = tmp_path_factory.mktemp("mcap")
    frames = observations(30)
    out = {}
    for compression in ("zstd", "none"):
        out[compression] = d / f"small_{compression}.mcap"
        write_mcap(frames, out[compression], compression=compression, chunk_size=16 * 1024, start_time_ns=T0)
    return out


def chunks(path: Path) -> list[Any]:
    with open(path, "rb") as f:
        return SeekingReader(f).get_summary().chunk_indexes


# ---------------------------------------------------------------- round trip


def test_write_then_read_is_bit_identical_at_640x480(tmp_path):
    frames = observations(30, 480, 640, seed=3)
    path = tmp_path / "recording.mcap"
    summary = write_mcap(frames, path, start_time_ns=T0)
    assert summary["frames"] == 30 and summary["compression"] == "zstd" and summary["depth_encoding"] == "32FC1"
    assert summary["messages"][RS4.color] == 30 and summary["messages"][rm.GROUND_TRUTH_TOPIC] == 30
    got = drain(read_mcap(path))
    assert len(got) == 30
    for i, (a, b) in enumerate(zip(frames, got)):
        assert b.rgb.dtype == np.uint8 and np.array_equal(a.rgb, b.rgb)
        assert b.depth_m.dtype == np.float32 and np.array_equal(a.depth_m.view(np.uint32), b.depth_m.view(np.uint32))
        assert b.masks.keys() == {"hand", "instances"}
        assert b.masks["hand"].dtype == np.bool_ and np.array_equal(a.masks["hand"], b.masks["hand"])
        assert b.masks["instances"].dtype == np.int32 and np.array_equal(a.masks["instances"], b.masks["instances"])
        assert b.intrinsics == a.intrinsics
        assert np.array_equal(b.T_world_camera, a.T_world_camera)
        assert b.ground_truth.keys() == a.ground_truth.keys()
        for ra, rb in zip(a.ground_truth["grasp_rectangles"], b.ground_truth["grasp_rectangles"], strict=True):
            assert rb.shape == (4, 2) and np.array_equal(ra, rb)
        assert b.ground_truth["quality"].dtype == np.float32
        assert np.array_equal(a.ground_truth["quality"], b.ground_truth["quality"])
        assert (b.ground_truth["object"], b.ground_truth["index"]) == ("mug", i)
        assert b.meta == {"source": "mcap", "path": str(path), "timestamp_ns": T0 + round(i * 1e9 / 30),
                          "color_topic": RS4.color, "depth_topic": RS4.depth,
                          "recorded": {"source": "synthetic", "seed": 0}}


def test_the_writer_uses_realsense_4x_ros2_topics_and_zstd(small):
    info = mcap_info(small["zstd"])
    channels = {c["topic"]: c for c in info["channels"]}
    assert channels[RS4.color]["schema"] == "sensor_msgs/msg/Image"
    assert channels[RS4.depth]["schema"] == "sensor_msgs/msg/Image"
    assert channels[RS4.camera_info]["schema"] == "sensor_msgs/msg/CameraInfo"
    assert channels[rm.GROUND_TRUTH_TOPIC]["schema"] == rm.STRING_SCHEMA
    assert {c["message_encoding"] for c in info["channels"]} == {"cdr"}
    assert all(c["message_count"] == 30 for c in info["channels"])
    assert info["profile"] == "ros2" and info["compression"] == ["zstd"] and info["chunks"] >= 20
    assert info["naming"] == "realsense-ros 4.x"
    assert info["mask_topics"] == {"hand": "/graspaudit/mask/hand", "instances": "/graspaudit/mask/instances"}
    assert info["start_time_ns"] == T0 and info["end_time_ns"] == T0 + round(29e9 / 30)
    assert (info["frames"], info["unpaired_color"], info["unpaired_depth"]) == (30, 0, 0)
    assert mcap_info(small["none"])["compression"] == [""]


def test_16uc1_depth_is_written_in_mm_and_read_back_in_metres(tmp_path):
    frames = observations(3)
    write_mcap(frames, tmp_path / "mm.mcap", depth_encoding="16UC1", start_time_ns=T0)
    got = drain(read_mcap(tmp_path / "mm.mcap"))
    for a, b in zip(frames, got):
        holes = ~np.isfinite(a.depth_m) | (a.depth_m <= 0)
        assert np.all(b.depth_m[holes] == 0)
        assert np.abs(b.depth_m[~holes] - a.depth_m[~holes]).max() <= 0.0005 + 1e-6
        assert np.array_equal(a.rgb, b.rgb)


def test_golden_fixture_still_reads():
    spec = importlib.util.spec_from_file_location("make_mcap_fixtures", REPO / "scripts" / "make_mcap_fixtures.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    path = REPO / "fixtures" / "mcap" / "tiny_ros2.mcap"
    assert path.stat().st_size < 200_000
    got = drain(read_mcap(path))
    want = script.tiny_observations()
    assert len(got) == len(want) == 3
    for i, (a, b) in enumerate(zip(want, got)):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m, equal_nan=True)
        assert np.array_equal(a.masks["hand"], b.masks["hand"])
        assert np.array_equal(a.masks["instances"], b.masks["instances"])
        assert np.array_equal(a.ground_truth["grasp_rectangles"][0], b.ground_truth["grasp_rectangles"][0])
        assert b.intrinsics == a.intrinsics and np.array_equal(a.T_world_camera, b.T_world_camera)
        assert b.meta["timestamp_ns"] == script.START_NS + round(i * 1e9 / 30)


# ---------------------------------------------------------------- ROS 2 encodings and topics


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_colour_encodings_become_rgb(tmp_path, encoding):
    rng = np.random.default_rng(1)
    rgb, mm = rgbd(rng)
    order = {"rgb8": [0, 1, 2], "bgr8": [2, 1, 0], "rgba8": [0, 1, 2, 3], "bgra8": [2, 1, 0, 3]}[encoding]
    four = np.concatenate([rgb, np.full((H, W, 1), 200, np.uint8)], axis=2)
    bag = RosBag(tmp_path / "c.mcap")
    bag.image(RS4.color, T0, four[..., order] if len(order) == 4 else rgb[..., order], encoding)
    bag.image(RS4.depth, T0, mm, "16UC1")
    bag.close()
    (obs,) = drain(read_mcap(tmp_path / "c.mcap"))
    assert obs.rgb.shape == (H, W, 3) and np.array_equal(obs.rgb, rgb)
    assert np.array_equal(obs.depth_m, mm.astype(np.float32) / np.float32(1000))
    assert obs.intrinsics is None and obs.masks == {} and obs.ground_truth == {}


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_depth_honours_step_padding_and_byte_order(tmp_path, encoding, big):
    rng = np.random.default_rng(2)
    rgb, mm = rgbd(rng)
    depth = mm if encoding == "16UC1" else (mm / 1000).astype(np.float32)
    bag = RosBag(tmp_path / "d.mcap")
    bag.image(RS4.color, T0, rgb, "rgb8", step=W * 3 + 4)  # padded rows
    bag.image(RS4.depth, T0, depth, encoding, step=W * depth.itemsize + 6, big=big)
    bag.close()
    (obs,) = drain(read_mcap(tmp_path / "d.mcap"))
    assert np.array_equal(obs.rgb, rgb)
    want = mm.astype(np.float32) / np.float32(1000) if encoding == "16UC1" else depth
    assert obs.depth_m.dtype == np.float32 and np.array_equal(obs.depth_m, want)


def test_older_realsense_topic_names_are_found(tmp_path):
    rng = np.random.default_rng(3)
    bag = RosBag(tmp_path / "old.mcap")
    k = Intrinsics(61.0, 62.0, 31.0, 23.0, W, H)
    for i in range(3):
        rgb, mm = rgbd(rng)
        bag.image(LEGACY.color, T0 + i * 33 * MS, rgb)
        bag.image(LEGACY.depth, T0 + i * 33 * MS, mm, "16UC1")
        bag.camera_info(LEGACY.camera_info, T0 + i * 33 * MS, k)
    bag.image("/camera/depth/image_rect_raw", T0, mm, "16UC1")  # unaligned depth: not picked
    bag.close()
    got = drain(read_mcap(tmp_path / "old.mcap"))
    assert len(got) == 3 and got[0].intrinsics == k
    assert got[0].meta["color_topic"] == LEGACY.color and got[0].meta["depth_topic"] == LEGACY.depth
    assert mcap_info(tmp_path / "old.mcap")["naming"] == "realsense-ros 2.x/3.x"


def test_topic_overrides_and_the_sibling_camera_info(tmp_path):
    rng = np.random.default_rng(4)
    k = Intrinsics(50.0, 50.0, 32.0, 24.0, W, H)
    bag = RosBag(tmp_path / "custom.mcap")
    rgb, mm = rgbd(rng)
    bag.image("/wrist/rgb/image", T0, rgb)
    bag.camera_info("/wrist/rgb/camera_info", T0, k)
    bag.image("/wrist/depth_registered/image", T0, mm, "16UC1")
    bag.image("/labels/hand", T0, (rng.random((H, W)) < 0.5).astype(np.uint8), "mono8")
    bag.close()
    fails(tmp_path / "custom.mcap", "has none of the colour/depth topics", "/wrist/rgb/image (sensor_msgs/msg/Image)",
          "pass --color-topic and --depth-topic")
    topics = McapTopics(color="/wrist/rgb/image", depth="/wrist/depth_registered/image", masks={"hand": "/labels/hand"})
    (obs,) = drain(read_mcap(tmp_path / "custom.mcap", topics))
    assert np.array_equal(obs.rgb, rgb) and obs.intrinsics == k and obs.masks["hand"].dtype == np.bool_
    fails(tmp_path / "custom.mcap", "has no topic /nope (from --depth-topic)", "/wrist/depth_registered/image",
          topics=McapTopics(color="/wrist/rgb/image", depth="/nope"))


def test_ground_truth_from_another_tool_as_plain_json(tmp_path):
    rng = np.random.default_rng(5)
    bag = RosBag(tmp_path / "gt.mcap")
    rgb, mm = rgbd(rng)
    bag.image(RS4.color, T0, rgb)
    bag.image(RS4.depth, T0, mm, "16UC1")
    rect = [[1, 2], [1, 8], [5, 8], [5, 2]]
    pose = np.diag([1.0, -1.0, -1.0, 1.0]).tolist()
    bag.string(rm.GROUND_TRUTH_TOPIC, T0 + 3 * MS, json.dumps({"grasp_rectangles": [rect], "T_world_camera": pose,
                                                              "label": "box"}))
    bag.close()
    (obs,) = drain(read_mcap(tmp_path / "gt.mcap"))
    assert set(obs.ground_truth) == {"grasp_rectangles", "label"}
    (r,) = obs.ground_truth["grasp_rectangles"]
    assert r.dtype == np.float64 and np.array_equal(r, np.array(rect, float))
    assert np.array_equal(obs.T_world_camera, np.array(pose))


@pytest.mark.parametrize("chunked", [True, False])
def test_a_recording_without_an_index(tmp_path, chunked):
    """Some recorders write no summary section (and some no chunks): one linear pass finds the channels."""
    from mcap.writer import IndexType

    path = tmp_path / "plain.mcap"
    with open(path, "wb") as f:
        bag = RosBag(path, mcap_writer=McapWriter(f, use_chunking=chunked, use_statistics=False,
                                                  repeat_channels=False, repeat_schemas=False,
                                                  index_types=IndexType.NONE, use_summary_offsets=False))
        rng = np.random.default_rng(16)
        want = []
        for i in range(3):
            rgb, mm = rgbd(rng)
            want.append(rgb)
            bag.image(RS4.color, T0 + i * 33 * MS, rgb)
            bag.image(RS4.depth, T0 + i * 33 * MS, mm, "16UC1")
        bag.close()
    got = drain(read_mcap(path))
    assert len(got) == 3 and all(np.array_equal(a, b.rgb) for a, b in zip(want, got))
    info = mcap_info(path)
    assert (info["indexed"], info["message_count"], info["frames"]) == (False, 6, 3)


# ---------------------------------------------------------------- Foxglove JSON and protobuf


def _png(pixels: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", pixels)
    assert ok
    return buf.tobytes()


def test_foxglove_json_raw_compressed_and_calibration(tmp_path):
    rng = np.random.default_rng(6)
    rgb, mm = rgbd(rng)
    path = tmp_path / "fox.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="test")
        ids = {}
        for topic, schema in ((RS4.color, "foxglove.RawImage"), (RS4.depth, "foxglove.CompressedImage"),
                              (RS4.camera_info, "foxglove.CameraCalibration"), (rm.GROUND_TRUTH_TOPIC, "graspaudit.GT")):
            sid = w.register_schema(schema, "jsonschema", b'{"type": "object"}')
            ids[topic] = w.register_channel(topic, "json", sid)
        ts = {"sec": T0 // 10**9, "nsec": 5}
        docs = {RS4.color: {"timestamp": ts, "frame_id": "c", "width": W, "height": H, "encoding": "bgr8",
                            "step": W * 3, "data": base64.b64encode(rgb[..., ::-1].tobytes()).decode()},
                RS4.depth: {"timestamp": ts, "frame_id": "c", "format": "png",
                            "data": base64.b64encode(_png(mm)).decode()},
                RS4.camera_info: {"timestamp": ts, "frame_id": "c", "width": W, "height": H,
                                  "distortion_model": "", "D": [], "K": [40, 0, 30, 0, 41, 20, 0, 0, 1],
                                  "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "P": [0] * 12},
                rm.GROUND_TRUTH_TOPIC: {"grasp_rectangles": [[[0, 0], [0, 4], [4, 4], [4, 0]]]}}
        for topic, doc in docs.items():
            w.add_message(ids[topic], log_time=T0 + 7 * MS, publish_time=T0, data=json.dumps(doc).encode())
        w.finish()
    (obs,) = drain(read_mcap(path))
    assert np.array_equal(obs.rgb, rgb)
    assert np.array_equal(obs.depth_m, mm.astype(np.float32) / np.float32(1000))
    assert obs.intrinsics == Intrinsics(40.0, 41.0, 30.0, 20.0, W, H)
    assert obs.ground_truth["grasp_rectangles"][0].shape == (4, 2)
    assert obs.meta["timestamp_ns"] == T0 + 5  # the message's own timestamp, not its log time


def test_foxglove_protobuf_raw_compressed_and_calibration(tmp_path):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer as ProtobufWriter

    rng = np.random.default_rng(7)
    path = tmp_path / "proto.mcap"
    want = []
    with open(path, "wb") as f, ProtobufWriter(f) as w:
        for i in range(4):
            rgb, mm = rgbd(rng)
            want.append((rgb, mm))
            t = T0 + i * 33 * MS
            ts = Timestamp(seconds=t // 10**9, nanos=t % 10**9)
            w.write_message(RS4.color, CompressedImage(timestamp=ts, format="png", data=_png(rgb[..., ::-1])),
                            log_time=t, publish_time=t)
            depth = (mm / 1000).astype("<f4")
            w.write_message(RS4.depth, RawImage(timestamp=ts, width=W, height=H, encoding="32FC1", step=W * 4,
                                                data=depth.tobytes()), log_time=t, publish_time=t)
            w.write_message(RS4.camera_info, CameraCalibration(timestamp=ts, width=W, height=H,
                                                               K=[45, 0, 31, 0, 46, 22, 0, 0, 1]),
                            log_time=t, publish_time=t)
    got = drain(read_mcap(path))
    assert len(got) == 4
    for (rgb, mm), obs in zip(want, got):
        assert np.array_equal(obs.rgb, rgb)
        assert np.array_equal(obs.depth_m, (mm / 1000).astype(np.float32))
        assert obs.intrinsics == Intrinsics(45.0, 46.0, 31.0, 22.0, W, H)
    assert {c["message_encoding"] for c in mcap_info(path)["channels"]} == {"protobuf"}


# ---------------------------------------------------------------- pairing and streaming


def test_pairing_by_header_stamp_within_the_tolerance(tmp_path):
    rng = np.random.default_rng(8)
    bag = RosBag(tmp_path / "sync.mcap")
    offsets = [3, -4, 15, 35, None, 1]  # depth offset from colour in ms; None: no depth for that frame
    for i, off in enumerate(offsets):
        t = T0 + i * 100 * MS
        rgb, mm = rgbd(rng)
        # log times deliberately out of step with the stamps: pairing must use the header stamps
        bag.image(RS4.color, t, rgb, log_time=T0 + i * 100 * MS + 40 * MS)
        if off is not None:
            bag.image(RS4.depth, t + off * MS, mm, "16UC1", log_time=T0 + i * 100 * MS)
    bag.close()
    frames = read_mcap(tmp_path / "sync.mcap")
    got = drain(frames)
    assert [o.meta["timestamp_ns"] for o in got] == [T0 + i * 100 * MS for i in (0, 1, 2, 5)]
    assert frames.stats == {"frames": 4, "color_messages": 6, "depth_messages": 5, "unpaired_color": 2,
                            "unpaired_depth": 1}
    info = mcap_info(tmp_path / "sync.mcap")
    assert (info["frames"], info["unpaired_color"], info["unpaired_depth"]) == (4, 2, 1)
    assert mcap_info(tmp_path / "sync.mcap", tolerance_ms=40)["frames"] == 5
    assert mcap_info(tmp_path / "sync.mcap", tolerance_ms=2)["frames"] == 1
    fails(tmp_path / "sync.mcap", "none of its 6 colour frames", "within 0.5 ms", "nearest were 1.0 ms apart",
          "--sync-tolerance-ms", tolerance_ms=0.5)
    fails(tmp_path / "sync.mcap", "tolerance", tolerance_ms=-1)


def test_pairer_takes_the_nearest_unused_depth_and_keeps_memory_bounded():
    pairer = Pairer({"depth": False}, tolerance_ns=20)
    pairs = []
    for s, role in [(100, "color"), (95, "depth"), (104, "depth"), (133, "color"), (131, "depth"),
                    (500, "depth"), (600, "depth")]:
        pairs += pairer.push(role, Item(s, 0, s, ""))
    pairs += pairer.finish()
    assert [(c.stamp, m["depth"].stamp) for c, m in pairs] == [(100, 104), (133, 131)]
    assert (pairer.unpaired_color, pairer.unpaired_depth) == (0, 3)
    # depth alone, far longer than the horizon: only the last horizon stays buffered
    lonely = Pairer({"depth": False}, tolerance_ns=20 * MS)
    for i in range(300):
        lonely.push("depth", Item(i * 33 * MS, 0, None, ""))
    assert len(lonely.streams["depth"].items) <= 32


def test_reading_is_lazy_and_stops_at_damage_with_the_frames_before_it(small, tmp_path):
    data = bytearray(small["none"].read_bytes())
    last = chunks(small["none"])[-3]
    data[last.chunk_start_offset + last.chunk_length // 2] ^= 0x20
    path = tmp_path / "late_damage.mcap"
    path.write_bytes(bytes(data))
    frames = read_mcap(path)
    first = next(frames)  # available before the damaged chunk is reached
    assert first.rgb.shape == (H, W, 3)
    seen = 1
    with pytest.raises(BadInputError) as caught:
        for _ in frames:
            seen += 1
    m = re.search(r"(\d+) of 30 frames were readable before byte (\d+)", caught.value.message)
    assert m and int(m.group(2)) == last.chunk_start_offset
    readable = int(m.group(1))
    # frames yielded, plus the complete ones still waiting for the next mask/ground-truth stamps
    assert seen <= readable <= seen + 2 and readable == frames_within(small["none"], last.chunk_start_offset)


def test_scene_source_plugin(small):
    from graspaudit.default_plugins import builtin_mcap

    registered = []
    builtin_mcap.register_scene_sources(registered.append)
    (source,) = registered
    assert source.name == "mcap"
    got = list(source.open({"path": str(small["zstd"]), "tolerance_ms": 10}))
    assert len(got) == 30 and got[0].meta["source"] == "mcap"
    with pytest.raises(BadInputError, match="no option 'colour_topic'"):
        source.open({"path": str(small["zstd"]), "colour_topic": "/x"})
    with pytest.raises(BadInputError, match="needs a path"):
        source.open({})


# ---------------------------------------------------------------- damaged files


@pytest.mark.parametrize("where", ["header_only", "mid_chunk", "no_footer"])
def test_truncated_files_say_how_much_was_readable(small, tmp_path, where):
    data = small["zstd"].read_bytes()
    cs = chunks(small["zstd"])
    cut = {"header_only": 40, "mid_chunk": cs[10].chunk_start_offset + 700, "no_footer": len(data) - 20}[where]
    path = tmp_path / "recording.mcap"
    path.write_bytes(data[:cut])
    line = fails(path, f"recording.mcap is truncated at byte {cut}", "re-copy the file", "mcap recover")
    if where == "header_only":
        assert "no messages were readable" in line
    else:
        n = int(re.search(r"(\d+) frames were readable before byte", line).group(1))
        assert n == frames_within(small["zstd"], cut)
        assert 0 < n < 30 if where == "mid_chunk" else n == 30
    fails(path, "is truncated", info=True)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_flipped_bit_inside_a_chunk(small, tmp_path, compression):
    cs = chunks(small[compression])
    assert {c.compression for c in cs} == {"zstd" if compression == "zstd" else ""}
    bad = cs[5]
    data = bytearray(small[compression].read_bytes())
    data[bad.chunk_start_offset + bad.chunk_length // 2] ^= 0x04
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(data))
    line = fails(path, "flipped.mcap is damaged", f"chunk at byte {bad.chunk_start_offset}",
                 f"{frames_within(small[compression], bad.chunk_start_offset)} of 30 frames were readable",
                 "re-copy the file")
    assert "CRC" in line or "does not decompress" in line
    fails(path, "is damaged", info=True)
    if compression == "none":  # without validation the library reads the damage silently, as documented
        assert len(drain(read_mcap(path, validate=False))) == 30


def test_a_flipped_bit_in_the_index(small, tmp_path):
    data = bytearray(small["zstd"].read_bytes())
    last = chunks(small["zstd"])[-1]
    data[last.chunk_start_offset + last.chunk_length + 400] ^= 0x01  # past the data: message/summary indexes
    path = tmp_path / "index.mcap"
    path.write_bytes(bytes(data))
    fails(path, "index.mcap is damaged", "re-copy the file")


def test_an_index_that_disagrees_with_the_data(tmp_path):
    rng = np.random.default_rng(17)
    bag = RosBag(tmp_path / "lying.mcap")
    for i in range(3):
        rgb, mm = rgbd(rng)
        bag.image(RS4.color, T0 + i * 33 * MS, rgb)
        bag.image(RS4.depth, T0 + i * 33 * MS, mm, "16UC1")
    bag.writer._writer._Writer__statistics.channel_message_counts[1] += 2  # the index claims 5 colour frames
    bag.close()
    fails(tmp_path / "lying.mcap", "lying.mcap is damaged: its index lists 5 messages on "
          f"{RS4.color}, but 3 were found", "re-copy the file")


@pytest.mark.parametrize("name,content,needles", [
    ("random.mcap", bytes(np.random.default_rng(9).integers(0, 256, 4096, dtype=np.uint8)),
     ["random.mcap is not an MCAP recording", "4096 bytes do not start with the MCAP magic"]),
    ("empty.mcap", b"", ["empty.mcap is empty (0 bytes)"]),
    ("six.mcap", b"\x89MCAP0", ["six.mcap is truncated: it is 6 bytes", "no frames were readable"]),
    ("six_random.mcap", b"abcdef", ["six_random.mcap is not an MCAP recording", "6 bytes"]),
    ("picture.mcap", _png(np.zeros((8, 8), np.uint8)), ["picture.mcap is a PNG image, not an MCAP recording"]),
    ("bag.mcap", b"SQLite format 3\x00" + b"\x00" * 100, ["SQLite", "ros2 bag record -s mcap"]),
])
def test_files_that_are_not_mcap(tmp_path, name, content, needles):
    path = tmp_path / name
    path.write_bytes(content)
    fails(path, *needles)
    fails(path, *needles, info=True)


def test_missing_file_and_folders(tmp_path, small):
    fails(tmp_path / "nope.mcap", "nope.mcap: no such file")
    fails(tmp_path, "is a folder with no .mcap file")
    bag_dir = tmp_path / "rosbag2_2024"
    bag_dir.mkdir()
    (bag_dir / "rosbag2_2024_0.mcap").write_bytes(small["zstd"].read_bytes())
    assert len(drain(read_mcap(bag_dir))) == 30  # a rosbag2 folder with one .mcap is that file


def test_a_valid_mcap_without_camera_topics(tmp_path):
    bag = RosBag(tmp_path / "imu.mcap")
    bag.string("/rosout_text", T0, "hello")
    bag.image("/thermal/image", T0, np.zeros((4, 4), np.uint8), "mono8")
    bag.close()
    line = fails(tmp_path / "imu.mcap", "has none of the colour/depth topics", RS4.color, LEGACY.color,
                 "/rosout_text (std_msgs/msg/String)", "/thermal/image (sensor_msgs/msg/Image)",
                 "pass --color-topic and --depth-topic")
    info = mcap_info(tmp_path / "imu.mcap")  # info still describes the file
    assert info["frames"] is None and info["problem"] == line and len(info["channels"]) == 2


def test_colour_without_aligned_depth_points_at_the_unaligned_topic(tmp_path):
    rng = np.random.default_rng(10)
    rgb, mm = rgbd(rng)
    bag = RosBag(tmp_path / "unaligned.mcap")
    bag.image(RS4.color, T0, rgb)
    bag.image(RS4.unaligned_depth, T0, mm, "16UC1")
    bag.close()
    fails(tmp_path / "unaligned.mcap", f"has the colour topic {RS4.color} but no colour-aligned depth topic",
          f"{RS4.unaligned_depth} is there, but that depth is not aligned", "align_depth.enable:=true")


def _one_frame(path: Path, color: dict, depth: dict, info: Intrinsics | None = None, gt: str | None = None) -> Path:
    bag = RosBag(path)
    bag.image(RS4.color, T0, **color)
    bag.image(RS4.depth, T0, **depth)
    if info is not None:
        bag.camera_info(RS4.camera_info, T0, info)
    if gt is not None:
        bag.string(rm.GROUND_TRUTH_TOPIC, T0, gt)
    bag.close()
    return path


def test_unknown_image_encoding(tmp_path):
    rng = np.random.default_rng(11)
    rgb, mm = rgbd(rng)
    path = _one_frame(tmp_path / "yuv.mcap", {"pixels": rgb[..., :2].copy(), "encoding": "yuv422"},
                      {"pixels": mm, "encoding": "16UC1"})
    fails(path, f"yuv.mcap: colour image 1 on {RS4.color} has image encoding 'yuv422'", "rgb8, bgr8",
          "record the colour stream as rgb8")
    path = _one_frame(tmp_path / "depth8.mcap", {"pixels": rgb}, {"pixels": mm.astype(np.uint8), "encoding": "mono8"})
    fails(path, "depth image 1", "'mono8'", "16UC1, mono16, 32FC1")


def test_colour_and_depth_of_different_sizes(tmp_path):
    rng = np.random.default_rng(12)
    rgb, _ = rgbd(rng)
    _, mm = rgbd(rng, 24, 32)
    path = _one_frame(tmp_path / "sizes.mcap", {"pixels": rgb}, {"pixels": mm, "encoding": "16UC1"})
    fails(path, f"colour image 1 on {RS4.color} is 64x48, but depth image 1 on {RS4.depth} is 32x24",
          "aligned_depth_to_color")


def test_depth_data_length_does_not_match_step_times_height(tmp_path):
    rng = np.random.default_rng(13)
    rgb, mm = rgbd(rng)
    path = _one_frame(tmp_path / "short.mcap", {"pixels": rgb},
                      {"data": mm.tobytes()[:-100], "encoding": "16UC1", "step": W * 2, "size": (H, W)})
    fails(path, f"depth image 1 on {RS4.depth} has {H * W * 2 - 100} bytes of data, but step x height = "
                f"{W * 2} x {H} = {W * 2 * H}")
    path = _one_frame(tmp_path / "narrow.mcap", {"pixels": rgb},
                      {"data": mm.tobytes(), "encoding": "16UC1", "step": W, "size": (H * 2, W)})
    fails(path, "has step 64 bytes, less than a 64-pixel 16UC1 row (128 bytes)")


def test_camera_info_of_another_size_and_bad_ground_truth(tmp_path):
    rng = np.random.default_rng(14)
    rgb, mm = rgbd(rng)
    path = _one_frame(tmp_path / "k.mcap", {"pixels": rgb}, {"pixels": mm, "encoding": "16UC1"},
                      info=Intrinsics(600, 600, 320, 240, 640, 480))
    fails(path, "camera info 1", "is for 640x480 images, but colour image 1", "is 64x48")
    path = _one_frame(tmp_path / "gt.mcap", {"pixels": rgb}, {"pixels": mm, "encoding": "16UC1"}, gt="{not json")
    fails(path, f"ground truth 1 on {rm.GROUND_TRUTH_TOPIC} is not valid JSON")
    path = _one_frame(tmp_path / "gt2.mcap", {"pixels": rgb}, {"pixels": mm, "encoding": "16UC1"},
                      gt=json.dumps({"grasp_rectangles": [[[0, 0], [1, 1]]]}))
    fails(path, "does not hold valid ground truth", "not 4x2")


def test_a_topic_with_the_wrong_message_type(tmp_path):
    bag = RosBag(tmp_path / "types.mcap")
    bag.string(RS4.color, T0, "not an image")
    bag.image(RS4.depth, T0, np.zeros((4, 4), np.uint16), "16UC1")
    bag.close()
    fails(tmp_path / "types.mcap", f"{RS4.color} (colour image topic) carries std_msgs/msg/String",
          "sensor_msgs/msg/Image")


def test_random_damage_never_escapes_as_anything_but_bad_input(small, tmp_path):
    rng = np.random.default_rng(15)
    data = small["zstd"].read_bytes()
    path = tmp_path / "fuzz.mcap"
    outcomes = {"ok": 0, "bad": 0}
    for k in range(60):
        blob = bytearray(data)
        if k % 3 == 0:
            blob = blob[: int(rng.integers(0, len(blob)))]
        else:
            blob[int(rng.integers(0, len(blob)))] ^= 1 << int(rng.integers(0, 8))
        path.write_bytes(bytes(blob))
        try:
            drain(read_mcap(path))
            outcomes["ok"] += 1
        except BadInputError as err:
            assert err.exit_code == ExitCode.BAD_INPUT and "\n" not in err.one_line()
            assert re.search(r"is (truncated|damaged)", err.message), err.message
            outcomes["bad"] += 1
    assert outcomes["bad"] >= 50  # nearly every byte of the file is CRC-checked chunk data


# ---------------------------------------------------------------- writing bad input


def test_write_refuses_frames_it_cannot_record(tmp_path):
    good = observations(1)[0]
    bad_rgb = Observation(good.rgb.astype(np.float32), good.depth_m)
    with pytest.raises(BadInputError, match="frame 0 has a float32 array"):
        write_mcap([bad_rgb], tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "x.mcap.partial").exists()
    with pytest.raises(BadInputError, match="no observations"):
        write_mcap([], tmp_path / "x.mcap")
    with pytest.raises(BadInputError, match="depth encoding"):
        write_mcap([good], tmp_path / "x.mcap", depth_encoding="mono8")
    odd = Observation(good.rgb, good.depth_m, masks={"left hand": good.masks["hand"]})
    with pytest.raises(BadInputError, match="cannot be a ROS topic name"):
        write_mcap([good, odd], tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


# ---------------------------------------------------------------- limits on what a message declares


def _json_frame(path: Path, color: dict, depth: dict) -> Path:
    """One Foxglove JSON frame: colour and depth documents as given, stamped T0."""
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="test")
        ts = {"sec": T0 // 10**9, "nsec": 5}
        for topic, schema, doc in ((RS4.color, "foxglove." + color.pop("schema"), color),
                                   (RS4.depth, "foxglove." + depth.pop("schema"), depth)):
            sid = w.register_schema(schema, "jsonschema", b'{"type": "object"}')
            cid = w.register_channel(topic, "json", sid)
            w.add_message(cid, log_time=T0, publish_time=T0, data=json.dumps({"timestamp": ts, **doc}).encode())
        w.finish()
    return path


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def test_compressed_images_are_sized_from_their_header_before_decoding(tmp_path):
    import hostile_inputs as hi

    rgb, mm = rgbd(np.random.default_rng(9))
    good_depth = {"schema": "CompressedImage", "format": "png", "data": _b64(_png(mm))}
    good_color = {"schema": "RawImage", "width": W, "height": H, "encoding": "rgb8", "step": W * 3,
                  "data": _b64(rgb.tobytes())}
    bombs = {"png": hi.png_bomb(100_000, 100_000), "jpeg": hi.jpeg_bomb(65_000, 65_000)}
    for fmt, data in bombs.items():
        path = _json_frame(tmp_path / f"{fmt}.mcap", {"schema": "CompressedImage", "format": fmt, "data": _b64(data)},
                           dict(good_depth))
        fails(path, "colour image 1", "image_pixels")
    path = _json_frame(tmp_path / "depth.mcap", dict(good_color),
                       {"schema": "CompressedImage", "format": "png", "data": _b64(bombs["png"])})
    fails(path, "depth image 1", "image_pixels")
    # a raw image that declares a gigapixel frame is refused on its declared size, not its data length
    path = _json_frame(tmp_path / "raw.mcap", {**good_color, "width": 50_000, "height": 50_000, "step": 150_000},
                       dict(good_depth))
    fails(path, "50000x50000", "image_pixels")
    (obs,) = drain(read_mcap(_json_frame(tmp_path / "good.mcap", dict(good_color), dict(good_depth))))
    assert np.array_equal(obs.rgb, rgb)


def test_camera_info_with_impossible_focal_length_is_refused(tmp_path):
    rng = np.random.default_rng(10)
    for fx, needle in ((0.0, "fx = 0.0"), (float("nan"), "fx = nan"), (-300.0, "fx = -300.0")):
        path = tmp_path / f"fx{fx}.mcap"
        bag = RosBag(path)
        rgb, mm = rgbd(rng)
        bag.image(RS4.color, T0, rgb)
        bag.image(RS4.depth, T0, mm, "16UC1")
        bag.camera_info(RS4.camera_info, T0, Intrinsics(fx, 40.0, 30.0, 20.0, W, H))
        bag.close()
        fails(path, "camera info 1", needle, "finite positive")
