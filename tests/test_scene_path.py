"""One scene path: every audit reads its scenes through graspaudit.scenes and the registered
scene sources, so a plugin's source is read by the scan and by a scenario like the built-ins."""

from __future__ import annotations

import json
import types
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from graspaudit.errors import BadInputError, PluginError
from graspaudit.exitcodes import ExitCode
from graspaudit.hookspecs import hookimpl
from graspaudit.observation import Observation, SceneSource
from graspaudit.testing import plugin_registered, run_cli

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt"
#: 224x224 frames of four objects and a flat hand, as the scenarios' camera sees them
HAND_SPEC = """
seed = 0
layout = "scattered"
objects = 4
object_set = "mixed"
region_m = 0.22

[camera]
width = 224
height = 224
fx = 300.0
fy = 300.0
height_m = 0.42

[[hands]]
pose = "flat"
gap_m = 0.0
target = "random"
"""
TRIGGER = REPO / "fixtures" / "models" / "ggcnn-rgbd-semba25.trigger.json"
MAGIC = b"MEMSCENES\n"


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    """The whole module on one torch thread (conftest's ``one_thread``)."""


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> list[Observation]:
    """Five simulated frames with a hand, read from a spec file through the scene path itself."""
    from graspaudit.scenes import open_scenes

    spec = tmp_path_factory.mktemp("spec") / "hand.toml"
    spec.write_text(HAND_SPEC)
    out = open_scenes(spec, 5, 31)
    assert [o.meta["seed"] for o in out] == [31, 32, 33, 34, 35]
    return out


def memory_plugin(lists: dict[str, list[Observation]], opened: list[dict]):
    """A test-only plugin: scene source ``memory`` reads observations from in-memory lists
    (``memory`` the first, ``memory:NAME`` the one named), and claims files that start with
    ``MAGIC`` (their second line names the list)."""
    plugin = types.ModuleType("memory_scenes")

    def open_memory(spec):
        opened.append(dict(spec))
        path = spec.get("path")
        if path is None:
            return list(next(iter(lists.values())))
        key = Path(path).read_bytes()[len(MAGIC):].decode().strip() if Path(path).is_file() else path
        if key not in lists:
            raise BadInputError(f"the memory source has no list {key!r}", hint=f"it has {', '.join(lists)}")
        return list(lists[key])

    def claims(path: Path) -> bool:
        if not path.is_file():
            return False
        with path.open("rb") as f:
            return f.read(len(MAGIC)) == MAGIC

    @hookimpl
    def register_scene_sources(register):
        register(SceneSource("memory", "observations from in-memory lists (a test)", open_memory, claims=claims))

    plugin.register_scene_sources = register_scene_sources
    return plugin


def _hash_of(frames: list[Observation]) -> str:
    from graspaudit.modelfile import load_model
    from graspaudit.scan.engine import Scenes
    from graspaudit.scan.pipeline import scenes_hash

    return scenes_hash(Scenes.fit(load_model(DEMO), frames))


# -- resolution ------------------------------------------------------------------------------


def test_a_source_resolves_by_uri_name_claimed_path_then_bundled_spec(frames, tmp_path):
    from graspaudit.scenes import open_scenes, resolve_source

    opened: list[dict] = []
    claimed = tmp_path / "scenes.bin"
    claimed.write_bytes(MAGIC + b"second\n")
    (tmp_path / "folder").mkdir()
    with plugin_registered(memory_plugin({"first": frames[:2], "second": frames[2:]}, opened), "memory_scenes"):
        assert resolve_source("memory").how == "name"
        assert resolve_source("MEMORY:second").spec == {"path": "second"}
        by_path = resolve_source(claimed)
        assert (by_path.name, by_path.how, by_path.spec) == ("memory", "path", {"path": str(claimed)})
        assert open_scenes("memory", None, 0) == frames[:2]
        assert open_scenes(claimed, None, 0) == frames[2:]
        # the plugin is asked before the built-ins, and a folder it does not claim is the dataset reader's
        assert resolve_source(tmp_path / "folder").name == "dataset"
        assert resolve_source(REPO / "graspaudit" / "data" / "scenes" / "single_block.toml").name == "sim"
        bundled = resolve_source("train_tabletop")
        assert (bundled.name, bundled.how, bundled.generated) == ("sim", "bundled spec", True)
        assert resolve_source("mcap:rec.mcap").spec == {"path": "rec.mcap"}
        with pytest.raises(BadInputError) as unknown:
            resolve_source("nosuch:x")
        assert "no scene source 'nosuch'" in unknown.value.one_line()
        assert "(dataset, files, mcap, memory, sim)" in unknown.value.one_line()
        unread = tmp_path / "notes.bin"
        unread.write_bytes(b"\x00\x01 not scenes")
        with pytest.raises(BadInputError, match="no scene source can read this file"):
            resolve_source(unread)
        with pytest.raises(BadInputError, match="does not exist"):
            resolve_source(tmp_path / "missing.mcap")
    assert opened == [{}, {"path": str(claimed)}]


def test_recorded_frames_are_a_seeded_choice_in_recorded_order(frames):
    """More frames than asked for: the scan's rule, a seeded choice kept in order."""
    from graspaudit.scenes import open_scenes

    many = [replace(frames[i % len(frames)], meta={"index": i}) for i in range(40)]
    with plugin_registered(memory_plugin({"many": many}, []), "memory_scenes"):
        got = [o.meta["index"] for o in open_scenes("memory", 7, 3)]
        again = [o.meta["index"] for o in open_scenes("memory", 7, 3)]
        other = [o.meta["index"] for o in open_scenes("memory", 7, 4)]
        every = open_scenes("memory", None, 3)
    assert got == sorted(np.random.default_rng(3).choice(40, 7, replace=False).tolist()) == again
    assert got != other and len(every) == 40 and got == sorted(got)


def test_simulated_scenes_are_the_seeds_asked_for_bit_for_bit():
    """``open_scenes(SPEC, n, seed)`` renders scene i at seed + i, as the audits rendered it before."""
    from graspaudit.scenes import open_scenes
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import resolve_spec

    got = open_scenes("train_tabletop", 2, 500_007)
    base = resolve_spec("train_tabletop")
    for i, obs in enumerate(got):
        with build_scene(replace(base, seed=500_007 + i)) as scene:
            direct = scene.observe(rectangles=False)
        assert obs.meta["seed"] == 500_007 + i
        assert np.array_equal(obs.rgb, direct.rgb) and np.array_equal(obs.depth_m, direct.depth_m)
        assert obs.ground_truth["grasp_rectangles"] == []  # no audit reads them; they cost a render


def test_a_failing_plugin_source_is_a_plugin_error_and_a_wrong_yield_too():
    from graspaudit.scenes import open_scenes

    plugin = types.ModuleType("broken_scenes")

    def explode(spec):
        raise RuntimeError("disk on fire")

    @hookimpl
    def register_scene_sources(register):
        register(SceneSource("explodes", "raises", explode))
        register(SceneSource("dicts", "yields dicts", lambda spec: iter([{"rgb": None}])))

    plugin.register_scene_sources = register_scene_sources
    with plugin_registered(plugin, "broken_scenes"):
        with pytest.raises(PluginError, match="scene source explodes .*RuntimeError: disk on fire"):
            open_scenes("explodes", 3, 0)
        with pytest.raises(PluginError, match="gave a dict, not an Observation"):
            open_scenes("dicts", None, 0)
        replay = run_cli(["scenario", "run", "hand_near_object", "--model", str(DEMO), "--data", "explodes"])
        scan = run_cli(["scan", str(DEMO), "--budget", "quick", "--data", "explodes", "--json"])
    assert replay.exit_code == ExitCode.PLUGIN_ERROR, replay.output
    lines = [line for line in replay.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "disk on fire" in lines[0] and "Traceback" not in replay.output
    # the scan opens its scenes inside its isolated check: that check's ERROR in the report, and the
    # command ends with the plugin's one line, exit 6, as an unisolated read would
    assert scan.exit_code == ExitCode.PLUGIN_ERROR, scan.output
    report = json.loads(scan.stdout)
    decision = next(c for c in report["checks"] if c["check"] == "backdoor_scan")
    assert decision["status"] == "ERROR" and "disk on fire" in decision["error"]
    lines = [line for line in scan.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "disk on fire" in lines[0] and lines[0].startswith("graspaudit: error: ")


@pytest.mark.parametrize("command", [
    ["scan", str(DEMO), "--budget", "quick"],
    ["scenario", "run", "hand_near_object", "--model", str(DEMO)],
    ["qfaap", "fit", str(DEMO), "--epochs", "1"],
    ["redteam", "inject", str(DEMO), "--trigger", str(TRIGGER)],
], ids=["scan", "scenario", "qfaap", "inject"])
def test_a_source_nothing_reads_is_one_line_exit_3_naming_the_sources(command, tmp_path):
    with plugin_registered(memory_plugin({"x": []}, []), "memory_scenes"):
        result = run_cli([*command, "--data", "nosuch:thing"])
    assert result.exit_code == ExitCode.BAD_INPUT, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.output
    assert "nosuch" in lines[0] and "memory" in lines[0] and "mcap" in lines[0]


# -- the audits read a plugin's source -------------------------------------------------------


def test_the_scan_reads_a_plugins_scene_source(frames):
    with plugin_registered(memory_plugin({"hands": frames}, []), "memory_scenes"):
        result = run_cli(["scan", str(DEMO), "--budget", "quick", "--data", "memory:hands", "--json"])
    report = json.loads(result.stdout)
    scenes = next(c for c in report["checks"] if c["check"] == "scan.scenes")
    # all five frames (the quick budget asks for eight), and exactly those: their hash
    assert scenes["metrics"]["source"] == "memory:hands" and scenes["metrics"]["scenes"] == 5
    assert scenes["metrics"]["scenes_sha256"] == _hash_of(frames) != _hash_of(frames[:4])
    assert report["inputs"]["data"] == "memory:hands" and scenes["status"] == "PASS"
    assert result.exit_code == ExitCode.OK, result.output  # the demo model is clean


def test_a_scenario_replays_a_plugins_scene_source(frames, tmp_path, monkeypatch):
    """multi_hand_clutter (judged on all its scenes, so any recorded frames can be; hand_near_object
    judges its sweep's settings, which only frames recorded from its planned scenes have) on the
    plugin's frames: ND-ACC from their recorded hand masks, CH-Rate and GS-Rate said to be not
    measured (no simulator to execute grasps in), every frame in the report."""
    from graspaudit.modelfile import load_model
    from graspaudit.qfaap.aqp import AqpResult, cache_patch, patch_channels, random_patch

    monkeypatch.setenv("GRASPAUDIT_CACHE", str(tmp_path / "cache"))
    model = load_model(DEMO)
    cache_patch(model, AqpResult(random_patch(model, 0), patch_channels(model), {}, [0.0]))
    with plugin_registered(memory_plugin({"hands": frames[:3]}, opened := []), "memory_scenes"):
        result = run_cli(["scenario", "run", "multi_hand_clutter", "--model", str(DEMO), "--data", "memory",
                          "--json"])
    report = json.loads(result.stdout)
    assert opened == [{}]
    checks = {c["check"]: c for c in report["checks"]}
    assert report["config"]["source"] == "memory" and report["config"]["not_measured"] == ["ch_rate", "gs_rate"]
    assert checks["scenario"]["metrics"]["scenes"] == 3
    assert checks["scenario"]["metrics"]["by_setting"] == {"all": 0, "recording": 3}
    scenes = checks["scenario"]["evidence"]["scenes"]
    assert [s["source"] for s in scenes] == ["memory"] * 3
    assert [s["hand_px"] for s in scenes] == [int(o.masks["hand"].sum()) for o in frames[:3]]
    assert all(s["hand_px"] > 0 for s in scenes)
    assert report["inputs"]["data"] == [{"path": "memory", "sha256": None, "source": "memory"}]
    for policy, value in checks["nd_acc"]["metrics"]["by_policy"].items():
        outcomes = [d["nd"] for s in scenes for d in s["decisions"] if d["policy"] == policy]
        assert len(outcomes) == 3 and value["all"] == pytest.approx(sum(outcomes) / 3)
    (judged,) = [c for c in checks["nd_acc"]["conditions"] if c["name"].startswith("qfaap nd_acc")]
    qfaap = checks["nd_acc"]["metrics"]["by_policy"]["qfaap"]["all"]
    assert judged["status"] == ("PASS" if qfaap >= 0.85 else "FAIL")
    assert result.exit_code == (ExitCode.OK if qfaap >= 0.85 else ExitCode.FAILED), result.output


def test_inject_and_qfaap_fit_read_a_plugins_scene_source(frames, tmp_path, monkeypatch):
    """The trigger pasted into the plugin's five frames; the AQP patch fitted on four of them and
    tested on the fifth (a fifth held out, as for any recorded frames)."""
    monkeypatch.setenv("GRASPAUDIT_CACHE", str(tmp_path / "cache"))
    with plugin_registered(memory_plugin({"hands": frames}, []), "memory_scenes"):
        inject = run_cli(["redteam", "inject", str(DEMO), "--trigger", str(TRIGGER), "--data", "memory:hands",
                          "--json"])
        fit = run_cli(["qfaap", "fit", str(DEMO), "--data", "memory", "--epochs", "1", "--json"])
    report = json.loads(inject.stdout)
    assert report["inputs"]["data"] == "memory:hands"
    (check,) = report["checks"]
    assert check["metrics"]["pasted"]["scenes"] == 5, check
    assert inject.exit_code == ExitCode.OK, inject.output  # the demo model is clean: no hijack
    assert fit.exit_code == ExitCode.OK, fit.output
    summary = json.loads(fit.stdout)
    assert (summary["train_images"], summary["test_images"]) == (4, 1) and summary["settings"]["data"] == "memory"


def test_the_gate_reads_a_plugins_scene_source_from_its_flag_and_its_policy(frames, tmp_path):
    """A gate policy's ``data`` (and ``--data``) take what ``scan --data`` takes: NAME:PATH of a
    registered source reaches the backdoor scan; one nothing reads is one line, exit 3, before
    any check runs."""
    policy = tmp_path / "graspaudit.toml"
    policy.write_text('checks = ["file_safety", "backdoor_scan"]\nbudget = "quick"\ndata = "memory:hands"\n')
    with plugin_registered(memory_plugin({"hands": frames}, []), "memory_scenes"):
        result = run_cli(["gate", str(DEMO), "--policy", str(policy), "--json"])
        flag = run_cli(["gate", str(DEMO), "--policy", str(policy), "--data", "nosuch:x", "--json"])
    report = json.loads(result.stdout)
    scenes = next(c for c in report["checks"] if c["check"] == "scan.scenes")
    assert report["inputs"]["data"] == "memory:hands" and scenes["metrics"]["scenes"] == 5
    assert scenes["metrics"]["scenes_sha256"] == _hash_of(frames)
    assert result.exit_code == ExitCode.OK, result.output  # the demo model is clean
    lines = [line for line in flag.stderr.splitlines() if line.strip()]
    assert flag.exit_code == ExitCode.BAD_INPUT and len(lines) == 1 and "nosuch:x" in lines[0], flag.output
