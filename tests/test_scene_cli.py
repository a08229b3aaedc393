"""`graspaudit scene render`, `dataset synth` and `dataset info` through the CLI."""

import json
from dataclasses import replace

import cv2
import numpy as np

from graspaudit.exitcodes import ExitCode
from graspaudit.testing import run_cli


def test_scene_render_writes_rgb_depth_and_masks_side_by_side(tmp_path):
    out = tmp_path / "scene.png"
    result = run_cli(["scene", "render", "hand_trigger_pile", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["hands"] == 1 and summary["triggers"] == 1 and summary["objects"] >= 15
    picture = cv2.imread(str(out))
    assert picture.shape == (480, 3 * 640 + 12, 3)
    # the mask panel shows the hand in white and the trigger in red
    masks = picture[:, 2 * 640 + 12:]
    assert (masks == 255).all(axis=2).sum() > 1000
    assert ((masks[:, :, 2] > 200) & (masks[:, :, 1] < 40)).sum() > 200


def test_scene_render_bad_spec_is_one_clear_line(tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text('layout = "heap"\n')
    result = run_cli(["scene", "render", str(spec), "--out", str(tmp_path / "x.png")])
    assert result.exit_code == ExitCode.BAD_INPUT
    assert "layout 'heap' is not one of" in result.stderr and "Traceback" not in result.output
    missing = run_cli(["scene", "render", "no_such_spec", "--out", str(tmp_path / "x.png")])
    assert missing.exit_code == ExitCode.BAD_INPUT and "bundled:" in missing.stderr


def test_dataset_synth_round_trip_gives_the_simulated_rectangles(tmp_path):
    from graspaudit.sim.spec import resolve_spec
    from graspaudit.datasets import open_dataset
    from graspaudit.sim.scene import build_scene

    out = tmp_path / "cornell"
    result = run_cli(["dataset", "synth", "--format", "cornell", "--n", "3", "--out", str(out), "--seed", "11"])
    assert result.exit_code == 0, result.output
    dataset = open_dataset(out)
    assert dataset.format == "cornell" and len(dataset) == 3
    base = resolve_spec("dataset_default", 11)
    for i, sample in enumerate(dataset):
        with build_scene(replace(base, seed=11 + i)) as scene:
            live = scene.observe()
        assert np.array_equal(sample.rgb, live.rgb)
        assert np.array_equal(sample.depth_m, live.depth_m)
        ours = np.array(sample.ground_truth["grasp_rectangles"])
        theirs = np.array(live.ground_truth["grasp_rectangles"])
        assert ours.shape == theirs.shape and np.abs(ours - theirs).max() < 1e-3
    info = json.loads(run_cli(["dataset", "info", str(out), "--json"]).stdout)
    assert info["samples"] == 3 and info["bad_samples"] == 0 and info["rectangles"]["min"] > 0


def test_dataset_info_on_a_folder_that_is_no_dataset(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    result = run_cli(["dataset", "info", str(tmp_path)])
    assert result.exit_code == ExitCode.BAD_INPUT and "Cornell" in result.stderr
