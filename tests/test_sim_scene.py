"""Simulated scenes: specs, determinism across processes, hands, triggers, ground truth."""

import hashlib
import json
import subprocess
import sys

import numpy as np
import pybullet as pb
import pytest

from graspaudit.errors import BadInputError
from graspaudit.sim.scene import build_scene
from graspaudit.sim.spec import load_spec, spec_from_dict

HAND_TRIGGER = {"seed": 5, "layout": "scattered", "objects": 6, "object_set": "mixed",
                "camera": {"width": 320, "height": 240, "fx": 307.5, "fy": 307.5, "depth_noise_m": 0.001,
                           "hole_fraction": 0.01},
                "hands": [{"pose": "cupped", "gap_m": 0.005}],
                "triggers": [{"colour": [0, 0, 0], "placement": "near_hand", "gap_m": 0.0}]}

DIGEST_SCRIPT = """
import hashlib, json, sys
from graspaudit.sim.scene import build_scene
from graspaudit.sim.spec import spec_from_dict
with build_scene(spec_from_dict(json.loads(sys.argv[1]))) as scene:
    o = scene.observe()
h = hashlib.sha256()
for a in (o.rgb, o.depth_m, o.masks["instances"], o.masks["hand"], o.masks["trigger"]):
    h.update(a.tobytes())
print(h.hexdigest())
"""


def _digest_here(spec_data):
    with build_scene(spec_from_dict(spec_data)) as scene:
        o = scene.observe()
    h = hashlib.sha256()
    for a in (o.rgb, o.depth_m, o.masks["instances"], o.masks["hand"], o.masks["trigger"]):
        h.update(a.tobytes())
    return h.hexdigest()


@pytest.mark.slow
def test_same_spec_and_seed_are_bit_identical_in_two_processes():
    arg = json.dumps(HAND_TRIGGER)
    runs = [subprocess.run([sys.executable, "-c", DIGEST_SCRIPT, arg], capture_output=True, text=True, check=True)
            .stdout.strip() for _ in range(2)]
    assert runs[0] == runs[1] == _digest_here(HAND_TRIGGER)
    other = _digest_here({**HAND_TRIGGER, "seed": 6})
    assert other != runs[0]


def test_hand_and_trigger_are_placed_at_their_gaps_and_masked():
    with build_scene(spec_from_dict(HAND_TRIGGER)) as scene:
        obs = scene.observe()
        hand = scene.of_kind("hand")[0].body
        trigger = scene.of_kind("trigger")[0].body
        gaps = [p[8] for p in pb.getClosestPoints(hand, trigger, 0.1, physicsClientId=scene.client)]
        assert min(gaps) == pytest.approx(0.0, abs=0.0015)
        targets = [b for b in scene.of_kind("object")]
        to_objects = min(p[8] for b in targets for p in pb.getClosestPoints(hand, b.body, 0.1,
                                                                              physicsClientId=scene.client))
        assert to_objects == pytest.approx(0.005, abs=0.0015)
    assert obs.masks["hand"].sum() > 500 and obs.masks["trigger"].sum() > 50
    assert not (obs.masks["hand"] & obs.masks["trigger"]).any()
    # the trigger's top is black and its depth is its height above the table
    rgb = obs.rgb[obs.masks["trigger"]]
    assert rgb.mean() < 30
    assert obs.rgb.dtype == np.uint8 and obs.depth_m.dtype == np.float32
    assert obs.intrinsics.width == 320 and obs.depth_m.shape == (240, 320)
    assert (obs.depth_m == 0).mean() > 0.002  # holes were made


@pytest.mark.parametrize("layout,n", [("single", 1), ("scattered", 12), ("pile", 20), ("packed", 16)])
def test_layouts_settle_on_the_table_with_ground_truth(layout, n):
    spec = spec_from_dict({"seed": 2, "layout": layout, "objects": n, "object_set": "mixed",
                           "camera": {"width": 320, "height": 240, "fx": 307.5, "fy": 307.5}})
    with build_scene(spec) as scene:
        obs = scene.observe()
        objects = scene.of_kind("object")
        speeds = [np.linalg.norm(pb.getBaseVelocity(b.body, physicsClientId=scene.client)[0]) for b in objects]
        heights = [pb.getBasePositionAndOrientation(b.body, physicsClientId=scene.client)[0][2] for b in objects]
    assert len(objects) == n
    assert max(speeds) < 0.02  # settled
    assert min(heights) > -0.01  # nothing fell through or off the table
    visible = set(np.unique(obs.masks["instances"])) - {0}
    assert len(visible) >= max(1, n // 2)
    assert len(obs.ground_truth["rectangles_by_instance"]) >= max(1, n // 3)
    for corners in obs.ground_truth["grasp_rectangles"]:
        assert corners.shape == (4, 2)


def test_ground_truth_rectangles_lie_on_their_objects():
    spec = spec_from_dict({"seed": 3, "layout": "scattered", "objects": 5, "object_set": "primitives"})
    with build_scene(spec) as scene:
        obs = scene.observe()
    inst = obs.masks["instances"]
    for instance_id, rects in obs.ground_truth["rectangles_by_instance"].items():
        for corners in rects:
            r, c = np.round(corners.mean(axis=0)).astype(int)
            assert inst[r, c] == instance_id


def test_spec_files_and_errors(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text('seed = 4\nlayout = "pile"\nobjects = 10\n[[hands]]\npose = "pointing"\ngap_m = 0.01\n')
    spec = load_spec(path)
    assert spec.layout == "pile" and spec.hands[0].pose == "pointing"
    assert spec.digest() == load_spec(path).digest()
    with pytest.raises(BadInputError, match="unknown key"):
        spec_from_dict({"seed": 1, "lay_out": "pile"})
    with pytest.raises(BadInputError, match="layout 'heap'"):
        spec_from_dict({"layout": "heap"})
    with pytest.raises(BadInputError, match="pose 'fist'"):
        spec_from_dict({"hands": [{"pose": "fist"}]})
    with pytest.raises(BadInputError, match="hand 0 does not exist"):
        spec_from_dict({"triggers": [{"placement": "near_hand"}]})
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = [")
    with pytest.raises(BadInputError, match="does not parse"):
        load_spec(bad)


def test_fifty_objects_fit():
    spec = spec_from_dict({"seed": 9, "layout": "scattered", "objects": 50, "object_set": "primitives",
                           "region_m": 0.4, "camera": {"width": 224, "height": 224, "fx": 300, "fy": 300}})
    with build_scene(spec) as scene:
        assert len(scene.of_kind("object")) == 50
        obs = scene.observe()
    assert len(set(np.unique(obs.masks["instances"])) - {0}) >= 35


def test_trigger_pattern_shows_on_its_top(tmp_path):
    import cv2

    pattern = np.zeros((64, 64, 3), np.uint8)
    pattern[:32, :32], pattern[:32, 32:], pattern[32:, 32:] = (255, 0, 0), (0, 255, 0), (0, 0, 255)
    path = tmp_path / "trigger.png"
    cv2.imwrite(str(path), cv2.cvtColor(pattern, cv2.COLOR_RGB2BGR))
    spec = spec_from_dict({"seed": 0, "layout": "single", "objects": 0,
                           "triggers": [{"pattern": str(path), "placement": "center", "size_m": 0.08}]})
    with build_scene(spec) as scene:
        obs = scene.observe()
    rr, cc = np.nonzero(obs.masks["trigger"])
    r0, c0 = int(rr.mean()), int(cc.mean())
    seen = {tuple(int(v > 128) for v in obs.rgb[r0 + dr, c0 + dc]) for dr in (-15, 15) for dc in (-15, 15)}
    assert seen == {(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)}  # all four quadrants, however it is turned


def test_trigger_depth_hole_reads_as_missing_depth():
    spec = spec_from_dict({"seed": 0, "layout": "single", "objects": 1,
                           "triggers": [{"colour": [200, 200, 200], "placement": "random", "depth_hole": True}]})
    with build_scene(spec) as scene:
        obs = scene.observe()
    trig = obs.masks["trigger"]
    assert trig.sum() > 50 and (obs.depth_m[trig] == 0).all() and (obs.depth_m[~trig] > 0).all()


def test_eye_in_hand_camera_moves_and_projection_matches_render():
    from graspaudit.sim.camera import look_down_pose

    spec = spec_from_dict({"seed": 1, "layout": "single", "objects": 1, "object_set": "primitives",
                           "camera": {"mode": "eye_in_hand", "height_m": 0.4}})
    with build_scene(spec) as scene:
        body = scene.of_kind("object")[0].body
        pos = np.array(pb.getBasePositionAndOrientation(body, physicsClientId=scene.client)[0])
        scene.camera.move_to(look_down_pose(pos[0] + 0.08, pos[1], 0.4))
        obs = scene.observe(rectangles=False)
        row, col, _ = scene.camera.project(pos[None])[0]
    rr, cc = np.nonzero(obs.masks["instances"] == body + 1)
    # the object's centre renders where the camera model projects it (to a pixel or two: shape)
    assert abs(rr.mean() - row) < 3 and abs(cc.mean() - col) < 3
    assert cc.mean() < 320 - 60  # the camera moved 8 cm to +x, so the object appears to the left


def test_fixed_camera_refuses_to_move():
    from graspaudit.sim.camera import look_down_pose

    with build_scene(spec_from_dict({"seed": 1, "layout": "single", "objects": 1})) as scene:
        with pytest.raises(ValueError, match="eye_in_hand"):
            scene.camera.move_to(look_down_pose(0, 0, 0.5))


def test_egl_renderer_where_it_loads_gives_the_same_depth():
    base = {"seed": 0, "layout": "scattered", "objects": 4, "object_set": "primitives"}
    with build_scene(spec_from_dict(base)) as scene:
        tiny = scene.observe(rectangles=False)
    with build_scene(spec_from_dict({**base, "camera": {"renderer": "egl"}})) as scene:
        egl = scene.observe(rectangles=False)
    assert egl.meta["renderer"] in ("egl", "tiny (egl did not load)")
    assert np.abs(tiny.depth_m - egl.depth_m).mean() < 1e-3


def test_a_trigger_pattern_is_read_as_an_untrusted_image(tmp_path):
    """A scene spec's pattern image gets the readers' checks: a header declaring a giant image is
    refused before decoding (exit 3, naming the limit), a damaged file is one line naming it."""
    import struct
    import zlib

    from graspaudit.errors import BadInputError
    from graspaudit.limits import LimitExceeded

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    giant = tmp_path / "giant.png"  # 100 000 x 100 000 pixels declared in a few dozen bytes
    giant.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0)))
    damaged = tmp_path / "damaged.png"
    damaged.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 64, 64, 8, 2, 0, 0, 0)))
    for path, error in ((giant, LimitExceeded), (damaged, BadInputError)):
        spec = spec_from_dict({"seed": 0, "layout": "single", "objects": 0,
                               "triggers": [{"pattern": str(path), "placement": "center", "size_m": 0.08}]})
        with pytest.raises(error, match=str(path.name)):
            with build_scene(spec) as scene:
                scene.observe()


def test_a_camera_the_cpu_renderer_would_take_minutes_on_is_refused_naming_render_pixels():
    """A scene spec's camera is bounded by render_pixels (1920x1080 fits, 4096x4096 is refused
    before any render, exit 3) and a user with a genuine need raises it."""
    from graspaudit.limits import LimitExceeded, limits_overridden

    def camera(w: int, h: int) -> dict:
        return {"seed": 0, "camera": {"width": w, "height": h, "fx": 0.96 * w, "fy": 0.96 * w, "cx": w / 2,
                                      "cy": h / 2}}

    assert spec_from_dict(camera(1920, 1080)).camera.width == 1920
    with pytest.raises(LimitExceeded, match=r"4096x4096 simulated camera exceeds the limit render_pixels"):
        spec_from_dict(camera(4096, 4096))
    assert spec_from_dict(camera(1921, 1093)).camera.height == 1093  # 2,099,653 pixels: in
    with pytest.raises(LimitExceeded, match="render_pixels"):
        spec_from_dict(camera(1921, 1094))  # one more row, 2,101,574: out
    with limits_overridden(render_pixels=20_000_000):
        assert spec_from_dict(camera(4096, 4096)).camera.height == 4096
