"""The CLI on the bundled defaults, JSON output, reports and exit codes."""

import json
import re
from pathlib import Path

import cv2
import numpy as np

from graspaudit.exitcodes import ExitCode
from graspaudit.testing import run_cli

REPO = Path(__file__).resolve().parent.parent


def test_predict_on_bundled_defaults(tmp_path):
    out = tmp_path / "grasps.png"
    result = run_cli(["predict", "--json", "--out", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["model"]["name"] == "demo-ggcnn-rgbd" and len(data["model"]["sha256"]) == 64
    assert 1 <= len(data["grasps"]) <= 5
    assert data["grasps"][0]["quality"] >= data["grasps"][-1]["quality"]
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape[1] == 2 * picture.shape[0]
    # the demo model is trained: its best grasp lies on one of the bundled scene's objects
    from graspaudit.cli.model_commands import BUNDLED_DEPTH, bundled
    from graspaudit.imaging import read_depth

    depth = read_depth(bundled(BUNDLED_DEPTH))
    best = data["image_grasps"][0]
    table = np.median(depth)
    assert depth[int(round(best["row"])), int(round(best["col"]))] < table - 0.01


def test_predict_table_output_and_same_result_twice():
    first = run_cli(["predict"])
    assert first.exit_code == 0 and "top grasps of demo-ggcnn-rgbd" in first.stdout
    second = run_cli(["predict"])
    assert first.stdout == second.stdout


def test_predict_on_peer_model_with_files(tmp_path, peer_outputs):
    rgb, depth = tmp_path / "rgb.png", tmp_path / "depth.tiff"
    cv2.imwrite(str(rgb), cv2.cvtColor(peer_outputs["rgb_0"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(depth), peer_outputs["depth_0"])
    from tests.conftest import PEER_MODEL

    result = run_cli(["predict", str(PEER_MODEL), "--rgb", str(rgb), "--depth", str(depth), "--json"])
    assert result.exit_code == 0, result.output
    grasps = json.loads(result.stdout)["grasps"]
    assert [[g["row"], g["col"]] for g in grasps] == peer_outputs["grasps_0"][:, :2].astype(int).tolist()


def test_inspect_json_lists_contract_and_globals():
    from tests.conftest import PEER_MODEL

    result = run_cli(["inspect", str(PEER_MODEL), "--json"])
    assert result.exit_code == 0
    info = json.loads(result.stdout)
    assert info["parameters"] == 479_156 and info["contract"]["channel_order"] == "DRGB"
    assert "torch._utils._rebuild_tensor_v2" in info["pickle_globals"]


def test_models_lists_architectures_and_formats():
    data = json.loads(run_cli(["models", "--json"]).stdout)
    assert {a["name"] for a in data["architectures"]} >= {"grconvnet", "ggcnn", "ggcnn2"}
    assert [f["name"] for f in data["formats"]][:2] == ["torchscript", "torch-pickle"]


def test_exit_codes_are_documented_in_the_readme():
    readme = (REPO / "README.md").read_text()
    for code in ExitCode:
        assert re.search(rf"\|\s*{int(code)}\s*\|\s*`{code.name}`", readme), f"{code.name} missing from README"


def test_readme_quick_start_commands_are_the_ones_ci_runs():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", readme.split("## Quick start")[1].split("\n## ")[0], re.S)
    commands = [line for block in blocks for line in block.splitlines() if line and not line.startswith("#")]
    assert len(commands) == 2, commands
    assert commands[1] in ci


def test_usage_error_has_documented_code():
    result = run_cli(["predict", "--top", "0"])
    assert result.exit_code == ExitCode.USAGE
