"""Recordings as teams have them: an MCAP recording with its own topic names is read by every
command that reads recordings, through ``--color-topic``, ``--depth-topic`` and
``--camera-info-topic`` (``--info-topic``), or ``mcap:FILE?color_topic=...`` where a flag
cannot go (a gate policy's ``data``); a wrong option is one line, exit 3 (docs/scenes.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.scenes import open_scenes, resolve_source, with_options
from graspaudit.testing import run_cli, synthetic_frame

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt"
TRIGGER = REPO / "fixtures" / "models" / "ggcnn-rgbd-semba25.trigger.json"
COLOR, DEPTH, INFO = "/wrist/rgb/image", "/wrist/depth_registered/image", "/wrist/rgb/camera_info"
FLAGS = ["--color-topic", COLOR, "--depth-topic", DEPTH, "--info-topic", INFO]


@pytest.fixture(scope="module")
def wrist(tmp_path_factory) -> tuple[Path, list]:
    """A three-frame recording whose topics are none of the RealSense names, and its frames."""
    from graspaudit.sources.mcap import McapTopics, write_mcap

    frames = [synthetic_frame(seed) for seed in (1, 2, 3)]
    path = tmp_path_factory.mktemp("wrist") / "wrist.mcap"
    write_mcap(frames, path, topics=McapTopics(color=COLOR, depth=DEPTH, camera_info=INFO))
    return path, frames


def test_the_topics_given_read_the_recording_frame_for_frame(wrist):
    path, frames = wrist
    with pytest.raises(BadInputError, match="none of the colour/depth topics"):
        open_scenes(path, None, 0)
    given = with_options(path, {"color_topic": COLOR, "depth_topic": DEPTH, "camera_info_topic": INFO})
    assert given == f"mcap:{path}?camera_info_topic={INFO}&color_topic={COLOR}&depth_topic={DEPTH}"
    read = open_scenes(given, None, 0)
    assert len(read) == 3
    for got, written in zip(read, frames):
        assert np.array_equal(got.rgb, written.rgb)
        np.testing.assert_allclose(got.depth_m, written.depth_m, atol=1e-3)  # 16UC1 millimetres
        assert got.meta["color_topic"] == COLOR and got.meta["depth_topic"] == DEPTH
    # the same options written by hand (a policy's data), in any order, read the same frames
    by_hand = open_scenes(f"mcap:{path}?depth_topic={DEPTH}&color_topic={COLOR}", None, 0)
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(by_hand, read))


def test_options_added_to_options_replace_them_and_none_adds_nothing(wrist):
    path, _ = wrist
    assert with_options(path, {"color_topic": None}) == path
    assert with_options(None, {}) is None
    first = with_options(path, {"color_topic": "/a"})
    assert with_options(first, {"color_topic": COLOR, "depth_topic": DEPTH}) == \
        f"mcap:{path}?color_topic={COLOR}&depth_topic={DEPTH}"
    assert resolve_source(f"mcap:{path}?tolerance_ms=5&validate=false").spec == {
        "path": str(path), "tolerance_ms": "5", "validate": "false"}


@pytest.mark.parametrize("text, words", [
    ("?colour=/x", "has no option 'colour'; it takes color_topic"),
    ("?color_topic", "is not key=value&key=value"),
    ("?color_topic=/a&color_topic=/b", "option 'color_topic' is given twice"),
    ("?color_topic=", "option 'color_topic' is empty"),
    ("?validate=maybe", "validate is 'maybe'"),
    ("?tolerance_ms=soon", "tolerance 'soon' ms is not a number"),
])
def test_a_wrong_option_is_one_line_naming_it(wrist, text, words):
    path, _ = wrist
    with pytest.raises(BadInputError, match=None) as caught:
        open_scenes(f"mcap:{path}{text}", None, 0)
    assert words in caught.value.one_line()
    assert "\n" not in caught.value.one_line()


def test_a_source_that_takes_no_options_refuses_them(wrist):
    with pytest.raises(BadInputError, match="the sim scene source has no option 'color_topic'; it takes no options"):
        resolve_source("sim:train_tabletop?color_topic=/x")
    with pytest.raises(BadInputError, match="--color-topic does not apply to --data train_tabletop: the sim scene "
                                            "source reads it, and it takes no options"):
        with_options("train_tabletop", {"color_topic": "/x"}, flags={"color_topic": "--color-topic"})
    with pytest.raises(BadInputError, match="--depth-topic names what to read from recorded scenes, and no --data"):
        with_options(None, {"depth_topic": "/x"}, flags={"depth_topic": "--depth-topic"})


def test_a_file_whose_name_holds_a_question_mark_is_still_that_file(wrist, tmp_path):
    path, frames = wrist
    odd = tmp_path / "take?2.mcap"
    odd.write_bytes(path.read_bytes())
    assert resolve_source(f"mcap:{odd}").spec == {"path": str(odd)}
    read = open_scenes(with_options(odd, {"color_topic": COLOR, "depth_topic": DEPTH}), None, 0)
    assert len(read) == len(frames)


@pytest.mark.parametrize("command", [
    ["scan", str(DEMO), "--budget", "quick"],
    ["gate", str(DEMO), "--budget", "quick"],
    ["redteam", "inject", str(DEMO), "--trigger", str(TRIGGER), "--no-execute"],
    ["qfaap", "fit", str(DEMO), "--epochs", "1", "--scenes", "2", "--test-scenes", "1"],
    ["scenario", "run", "hand_near_trigger", "--model", str(DEMO)],
], ids=lambda c: " ".join(c[:2]))
def test_every_command_that_reads_recordings_takes_the_topic_flags(wrist, command, tmp_path, monkeypatch):
    """A topic flag reaches the reader in every command: a topic the recording lacks is named by
    its flag (exit 3), and a flag without a recording, or beside a simulated source, is one line
    before anything runs."""
    monkeypatch.chdir(tmp_path)  # the gate's default policy; qfaap's cache
    path, _ = wrist
    result = run_cli([*command, "--data", str(path), "--color-topic", "/nope", "--depth-topic", DEPTH])
    # the gate's check that stopped on bad input is that check's ERROR: the gate exits 5, never a pass
    wanted = ExitCode.INCOMPLETE if command[0] == "gate" else ExitCode.BAD_INPUT
    assert result.exit_code == wanted, result.output
    assert "has no topic /nope (from --color-topic)" in result.output
    if command[0] != "qfaap":  # its --data has a default, the simulated train_tabletop
        alone = run_cli([*command, "--info-topic", INFO])
        assert alone.exit_code == ExitCode.BAD_INPUT, alone.output
        assert "--camera-info-topic names what to read from recorded scenes" in alone.output
        assert "Traceback" not in alone.output
    simulated = run_cli([*command, "--data", "train_tabletop", "--depth-topic", DEPTH])
    assert simulated.exit_code == ExitCode.BAD_INPUT, simulated.output
    assert "--depth-topic does not apply to" in simulated.output


def test_the_scan_reads_a_recording_by_its_own_topics_to_its_verdict(tmp_path):
    """The whole way through the scan's forked checks: simulated tabletop frames recorded under
    the wrist topics, read by the flags, give the clean demo model its verdict on its own
    camera's scenes, PASS, and the report says which topics were read."""
    import json

    from graspaudit.sources.mcap import McapTopics, write_mcap

    path = tmp_path / "tabletop.mcap"
    write_mcap(open_scenes("train_tabletop", 4, 0), path, topics=McapTopics(color=COLOR, depth=DEPTH, camera_info=INFO))
    out = tmp_path / "scan.json"
    result = run_cli(["scan", str(DEMO), "--data", str(path), *FLAGS, "--budget", "quick", "--format", "json",
                      "--output", str(out)])
    report = json.loads(out.read_text())
    assert result.exit_code == ExitCode.OK, result.output
    assert report["verdict"] == "PASS"
    assert report["inputs"]["data"] == f"mcap:{path}?camera_info_topic={INFO}&color_topic={COLOR}&depth_topic={DEPTH}"
