"""`graspaudit record`: a simulated scene written to MCAP reads back with identical images."""

import hashlib
from dataclasses import replace

import numpy as np

from graspaudit.exitcodes import ExitCode
from graspaudit.testing import run_cli


def test_record_and_read_back_gives_identical_images_masks_and_ground_truth(tmp_path):
    from graspaudit.sim.spec import resolve_spec
    from graspaudit.sim.scene import build_scene
    from graspaudit.sources.mcap import read_mcap

    out = tmp_path / "scene.mcap"
    result = run_cli(["record", "hand_trigger_pile", str(out), "--frames", "2", "--seed", "4"])
    assert result.exit_code == 0, result.output
    frames = list(read_mcap(out))
    assert len(frames) == 2
    base = resolve_spec("hand_trigger_pile", 4)
    for i, replayed in enumerate(frames):
        with build_scene(replace(base, seed=4 + i)) as scene:
            live = scene.observe()
        assert np.array_equal(replayed.rgb, live.rgb)
        assert np.array_equal(replayed.depth_m, live.depth_m) and replayed.depth_m.dtype == np.float32
        for name in ("instances", "hand", "trigger"):
            assert np.array_equal(replayed.masks[name], live.masks[name]), name
        assert replayed.intrinsics == live.intrinsics
        np.testing.assert_allclose(replayed.T_world_camera, live.T_world_camera)
        ours = np.array(replayed.ground_truth["grasp_rectangles"])
        np.testing.assert_allclose(ours, np.array(live.ground_truth["grasp_rectangles"]), atol=1e-9)
    # the same command writes the same bytes
    again = tmp_path / "again.mcap"
    assert run_cli(["record", "hand_trigger_pile", str(again), "--frames", "2", "--seed", "4"]).exit_code == 0
    assert hashlib.sha256(out.read_bytes()).digest() == hashlib.sha256(again.read_bytes()).digest()


def test_record_refuses_to_overwrite(tmp_path):
    out = tmp_path / "x.mcap"
    out.write_bytes(b"keep me")
    result = run_cli(["record", "single_block", str(out)])
    assert result.exit_code == ExitCode.BAD_INPUT and "--overwrite" in result.stderr
    assert out.read_bytes() == b"keep me"
