"""A path no file can have (longer than the system allows, or with a NUL byte in a file's key)
is the user's bad input, one line and exit 3, wherever it is given: never exit 70 (found by the
long fuzz run: a policy's data of 100,000 characters)."""

from __future__ import annotations

from pathlib import Path

import pytest

from graspaudit.errors import BadInputError, path_error
from graspaudit.exitcodes import ExitCode
from graspaudit.gate.policy import load_policy
from graspaudit.scenes import path_exists, resolve_source
from graspaudit.testing import run_cli

REPO = Path(__file__).resolve().parent.parent
DEMO = str(REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt")
TRIGGER = str(REPO / "fixtures" / "models" / "ggcnn-rgbd-semba25.trigger.json")
LONG = "x" * 5000


@pytest.mark.parametrize("args", [
    ["scan", LONG], ["scan", DEMO, "--data", LONG], ["scan", DEMO, "--calibration", LONG],
    ["scan", DEMO, "--data", f"mcap:{LONG}", "--budget", "quick"],
    ["gate", DEMO, "--policy", LONG], ["gate", DEMO, "--data", LONG], ["gate", DEMO, "--calibration", LONG],
    ["scan", "calibrate", LONG, LONG, "--out", "c.json"], ["redteam", "inject", DEMO, "--trigger", LONG],
    ["redteam", "inject", DEMO, "--trigger", TRIGGER, "--data", LONG], ["qfaap", "fit", DEMO, "--data", LONG],
    ["scenario", "run", LONG], ["scenario", "show", LONG], ["scenario", "run", "hand_near_trigger", "--data", LONG],
    ["scene", "render", LONG, "--out", "x.png"], ["inspect", LONG], ["dataset", "info", LONG],
], ids=lambda a: " ".join(x if len(x) < 40 else "LONG" for x in a[:3]))
def test_an_over_long_path_is_one_line_and_exit_3(args, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = run_cli(args)
    assert result.exit_code == ExitCode.BAD_INPUT, result.output
    assert "Traceback" not in result.output and "internal error" not in result.output
    last = [line for line in result.output.splitlines() if line.startswith("graspaudit: error:")]
    assert last and len(last[-1]) < 1000  # the name is cut, not printed whole


def test_what_the_helpers_say_about_impossible_paths(tmp_path):
    assert not path_exists(LONG) and not path_exists("a\x00b") and path_exists(tmp_path)
    bad = path_error(OSError(36, "File name too long", LONG))
    assert isinstance(bad, BadInputError) and "(5000 characters) is longer than this system allows" in bad.message
    assert "NUL byte" in path_error(ValueError("embedded null byte")).message
    assert path_error(OSError(2, "No such file")) is None and path_error(ValueError("other")) is None
    with pytest.raises(BadInputError, match=r"\(5004 characters\)"):
        resolve_source(LONG + "abcd")


def test_a_policy_whose_data_no_file_can_have_is_one_line(tmp_path):
    for text in (f'data = "{LONG}"\n', 'data = "scenes\\u0000reference"\n'):
        policy = tmp_path / "graspaudit.toml"
        policy.write_text(text)
        with pytest.raises(BadInputError) as caught:
            load_policy(policy, tmp_path)
        assert "does not exist and is no scene source graspaudit reads" in caught.value.one_line()
        assert len(caught.value.one_line()) < 1000
