"""The plugin hooks: typed and documented; a plugin's grasp policy and hand segmenter are listed
and selected by name as a scenario selects the built-ins; misspelt hooks and a missing named
plugin are one line and exit 6."""

import inspect
import json
import os
import subprocess
import sys
import textwrap
import types
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from graspaudit import hookspecs, plugins
from graspaudit.errors import BadInputError, PluginError
from graspaudit.exitcodes import ExitCode
from graspaudit.hookspecs import hookimpl
from graspaudit.observation import Observation
from graspaudit.qfaap import policies, segment
from graspaudit.qfaap.policies import GraspPolicy, dsz_weights, zone_policy
from graspaudit.qfaap.segment import HandSegmenter
from graspaudit.testing import plugin_registered, run_cli, synthetic_frame

DOC = Path(__file__).resolve().parent.parent / "docs" / "plugins.md"
HOOKS = {"register_models", "register_scene_sources", "register_checks", "register_reporters",
         "register_grasp_policies", "register_segmenters", "register_commands"}


@pytest.fixture(scope="module")
def model():
    from graspaudit.modelfile import load_model

    return load_model(resources.files("graspaudit").joinpath("data/demo-ggcnn-rgbd.pt"))


def test_every_hook_is_exported_typed_and_has_a_one_line_docstring():
    specs = {n for n in dir(hookspecs) if n.startswith("register_")}
    assert specs == HOOKS and HOOKS <= set(hookspecs.__all__)
    for name in HOOKS:
        fn = getattr(hookspecs, name)
        assert len(fn.__doc__.strip().splitlines()) == 1, name
        sig = inspect.signature(fn)
        assert sig.return_annotation == "None", name
        assert all(p.annotation is not inspect.Parameter.empty for p in sig.parameters.values()), name
    assert set(plugins.pm.hook.__dict__) >= HOOKS  # every spec is known to the plugin manager


def test_the_builtin_policies_and_segmenters_come_through_the_hooks():
    infos = {p.name: p for p in plugins.plugin_infos()}
    assert infos["graspaudit.default_plugins.builtin_policies"].registers == {
        "grasp_policies": ["original", "original_decay", "original_dsz", "original_sz", "qfaap"]}
    assert infos["graspaudit.default_plugins.builtin_segmenters"].registers == {"segmenters": ["sim-unet", "skin"]}
    assert sorted(policies.POLICIES) == ["original", "original_decay", "original_dsz", "original_sz", "qfaap"]
    assert policies.POLICIES["original"] is policies.original and segment.SEGMENTERS["skin"] is segment.skin_segmenter
    with pytest.raises(TypeError):
        policies.POLICIES["mine"] = policies.original  # a view: registering is the hooks' job


def _third_party(side: dict):
    """A plugin module as a third party writes one: a policy that keeps 40 px off the hand, and
    a segmenter that calls the half of the frame named in ``side`` the hand."""
    plugin = types.ModuleType("graspaudit_test_hooks")
    seen: list[np.ndarray] = []
    keep_away = zone_policy("keep_away", dsz_weights(40))

    def plan(model, observation, hand_mask):
        seen.append(hand_mask)
        return keep_away(model, observation, hand_mask)

    def half_hand(observation):
        mask = np.zeros(observation.rgb.shape[:2], bool)
        half = mask.shape[1] // 2
        if side["left"]:
            mask[:, :half] = True
        else:
            mask[:, half:] = True
        return mask

    @hookimpl
    def register_grasp_policies(register):
        register(GraspPolicy("keep_away", "the top grasp at least 40 px from the hand", plan))

    @hookimpl
    def register_segmenters(register):
        register(HandSegmenter("half_hand", "half of the frame (test)", half_hand))

    plugin.register_grasp_policies = register_grasp_policies
    plugin.register_segmenters = register_segmenters
    return plugin, seen


def test_a_plugins_policy_and_segmenter_are_listed_and_run_by_name_in_a_scenario(model):
    from graspaudit.scenarios.runner import decide, policies_for
    from graspaudit.scenarios.spec import scenario_from_dict

    obs = synthetic_frame(3)
    first = policies.original(model, obs, None).grasp
    assert first is not None
    side = {"left": first.col < obs.rgb.shape[1] / 2}  # the "hand" covers the model's own choice
    plugin, seen = _third_party(side)
    with plugin_registered(plugin, "graspaudit_test_hooks"):
        listed = run_cli(["plugins", "--json"])
        assert listed.exit_code == 0, listed.output
        info = {p["name"]: p for p in json.loads(listed.stdout)["plugins"]}["graspaudit_test_hooks"]
        assert info["registers"] == {"grasp_policies": ["keep_away"], "segmenters": ["half_hand"]}
        assert set(info["hooks"]) == {"register_grasp_policies", "register_segmenters"}
        assert plugins.get_registry().grasp_policies["keep_away"].plugin == "graspaudit_test_hooks"

        scenario = scenario_from_dict({"name": "plugin", "scenes": 1, "policies": ["original", "keep_away"],
                                       "hand_mask": "half_hand"}, where="test")
        chosen = policies_for(scenario, None)
        result = decide(obs, chosen, model, scenario.hand_mask, scenario.adjacent_m, "all", 3, "test")
        assert len(seen) == 1 and np.array_equal(seen[0], segment.hand_mask(obs, "half_hand"))
        mine, theirs = result.decisions["keep_away"].grasp, result.decisions["original"].grasp
        assert (theirs.row, theirs.col) == (first.row, first.col)
        assert mine is not None and (mine.col < obs.rgb.shape[1] / 2) != side["left"]  # off the "hand"
    with pytest.raises(BadInputError, match="no grasp policy named 'keep_away'") as gone:
        policies.get_policy("keep_away")
    assert "original_decay" in gone.value.one_line()
    with pytest.raises(BadInputError, match="keep_away"):
        scenario_from_dict({"name": "plugin", "policies": ["keep_away"]}, where="test")
    with pytest.raises(BadInputError, match="half_hand"):
        segment.hand_mask(obs, "half_hand")


def test_register_policy_and_segmenter_from_a_script_go_through_the_plugin_manager(model):
    obs = synthetic_frame(1)

    def centre(model, observation, hand_mask):
        return policies.original(model, observation, hand_mask)

    names = ("runtime:grasp_policies:centre", "runtime:segmenters:nothing")
    try:
        assert policies.register_policy("centre", centre) is centre
        assert policies.get_policy("centre") is centre and policies.POLICIES["centre"] is centre
        with pytest.raises(ValueError, match="already registered"):
            policies.register_policy("centre", centre)
        policies.register_policy("centre", policies.original, replace=True)  # its own name: replaced
        assert policies.get_policy("centre") is policies.original
        with pytest.raises(ValueError, match=r"builtin_policies\); pick another name"):
            policies.register_policy("original", centre, replace=True)  # never a plugin's
        segment.register_segmenter("nothing", lambda o: np.zeros(o.rgb.shape[:2], bool))
        assert not segment.hand_mask(obs, source="nothing").any()
        listed = {p.name: p.registers for p in plugins.plugin_infos()}
        assert listed[names[0]] == {"grasp_policies": ["centre"]} and listed[names[1]] == {"segmenters": ["nothing"]}
    finally:
        for name in names:
            if plugins.pm.get_plugin(name) is not None:
                plugins.pm.unregister(name=name)
        plugins.get_registry(refresh=True)
    assert "centre" not in policies.POLICIES and "nothing" not in segment.SEGMENTERS
    for reserved in ("sim", "auto", "segmenter", "mcap"):
        with pytest.raises(ValueError, match="names a mask source"):
            HandSegmenter(reserved, "", lambda o: None)


def test_a_registration_of_the_wrong_kind_is_reported_and_skipped():
    wrong = types.ModuleType("wrong_kind")

    @hookimpl
    def register_grasp_policies(register):
        register(policies.original)  # the bare callable, not a GraspPolicy

    wrong.register_grasp_policies = register_grasp_policies
    try:
        with plugin_registered(wrong, "wrong_kind") as registry:
            assert "original" in registry.grasp_policies  # the built-in, untouched
            failure = [f for f in plugins.failures if f.name == "wrong_kind"]
            assert len(failure) == 1 and "GraspPolicy(name, description, plan)" in failure[0].error
    finally:
        plugins.failures.clear()


def _two_typos():
    bad = types.ModuleType("typo_plugin")

    @hookimpl
    def register_modles(register):  # noqa: ARG001 - the typos are the point
        pass

    @hookimpl
    def register_chekcs(register):  # noqa: ARG001
        pass

    @hookimpl
    def register_reporters(register):  # a real hook beside them
        pass

    bad.register_modles, bad.register_chekcs, bad.register_reporters = register_modles, register_chekcs, \
        register_reporters
    return bad


def test_every_misspelt_hook_is_named_in_one_error():
    with pytest.raises(PluginError) as raised:
        with plugin_registered(_two_typos(), "typo_plugin"):
            pass
    line = raised.value.one_line()
    assert "\n" not in line and raised.value.exit_code == ExitCode.PLUGIN_ERROR
    assert "plugin 'typo_plugin' implements hooks graspaudit does not have: register_chekcs, register_modles" in line
    assert "register_reporters" not in line.split(".")[0]  # the real hook is not called misspelt
    assert plugins.pm.get_plugin("typo_plugin") is None  # unregistered again


def _site(tmp_path, name: str, source: str) -> dict:
    """An installed plugin as pip leaves one (dist-info with an entry point) and the env to find it."""
    site = tmp_path / f"site-{name}"
    dist = site / f"graspaudit_{name}-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: graspaudit-{name}\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[graspaudit]\n{name} = graspaudit_{name}\n")
    (site / f"graspaudit_{name}.py").write_text(textwrap.dedent(source))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    env.pop("GRASPAUDIT_LOAD_PLUGINS", None)
    return env


def _graspaudit(args, env):
    return subprocess.run([sys.executable, "-m", "graspaudit", *args], env=env, capture_output=True, text=True,
                          timeout=300)


def _one_error_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("graspaudit: error: ") and "Traceback" not in result.stderr, \
        result.stderr
    return lines[0]


def test_an_installed_plugin_with_two_misspelt_hooks_is_exit_6_naming_both(tmp_path):
    env = _site(tmp_path, "typos", """
        from graspaudit.hookspecs import hookimpl

        @hookimpl
        def register_modles(register):
            pass

        @hookimpl
        def register_scene_source(register):
            pass
        """)
    result = _graspaudit(["models"], env)
    assert result.returncode == ExitCode.PLUGIN_ERROR and result.stdout == ""
    line = _one_error_line(result)
    assert "plugin 'typos' implements hooks graspaudit does not have: register_modles, register_scene_source" in line
    assert "GRASPAUDIT_LOAD_PLUGINS" in line  # how to get going without it


def test_a_named_plugin_that_is_missing_or_broken_is_exit_6(tmp_path):
    env = _site(tmp_path, "broken", "raise ImportError('needs libfoo')\n")
    missing = _graspaudit(["plugins"], {**env, "GRASPAUDIT_LOAD_PLUGINS": "nosuch"})
    assert missing.returncode == ExitCode.PLUGIN_ERROR
    line = _one_error_line(missing)
    assert "GRASPAUDIT_LOAD_PLUGINS names plugin 'nosuch', which is not installed" in line
    assert "installed: broken" in line
    named = _graspaudit(["plugins"], {**env, "GRASPAUDIT_LOAD_PLUGINS": "broken"})
    assert named.returncode == ExitCode.PLUGIN_ERROR
    assert "broken (ImportError: needs libfoo)" in _one_error_line(named)
    # not named: every installed plugin loads, and a broken one is reported and skipped
    unnamed = _graspaudit(["plugins", "--json"], env)
    assert unnamed.returncode == 0, unnamed.stderr
    assert [f["name"] for f in json.loads(unnamed.stdout)["failed"]] == ["broken"]
    builtin = _graspaudit(["plugins", "--json"], {**env, "GRASPAUDIT_LOAD_PLUGINS": "graspaudit.default_plugins."
                                                                                   "builtin_policies"})
    assert builtin.returncode == 0, builtin.stderr  # a built-in is always there


def test_a_missing_named_plugin_is_refused_in_process_too(monkeypatch):
    monkeypatch.setenv("GRASPAUDIT_LOAD_PLUGINS", "nosuch, alsonot")
    plugins.reset_for_tests()
    try:
        for _ in range(2):  # and again on the next call: nothing goes on half-loaded
            with pytest.raises(PluginError, match="names plugins 'alsonot', 'nosuch', which are not installed"):
                plugins.get_registry()
    finally:
        monkeypatch.setenv("GRASPAUDIT_LOAD_PLUGINS", "")
        plugins.reset_for_tests()
    assert "original" in plugins.get_registry().grasp_policies


def _doc_plugins() -> dict:
    """The example plugins of docs/plugins.md (python blocks opening ``# plugin: NAME``), as modules."""
    import re

    text = DOC.read_text()
    out = {}
    for block in re.findall(r"```python\n(# plugin: (\S+)\n.*?)```", text, flags=re.S):
        source, name = block
        module = types.ModuleType(f"doc_plugin_{name}")
        exec(compile(source, f"docs/plugins.md ({name})", "exec"), module.__dict__)
        out[name] = module
    return out


def test_every_hook_has_a_working_example_in_the_docs(model, tmp_path):
    import io

    import torch

    from graspaudit.modelfile import load_model
    from graspaudit.models.registry import LoadOptions
    from graspaudit.results import Report, Status, run_check

    examples = _doc_plugins()
    for hook in HOOKS:
        assert f"### `{hook}(" in DOC.read_text(), hook  # a section of its own
    used = {h for m in examples.values() for h in HOOKS if hasattr(m, h)}
    assert used == HOOKS  # one example, at least, for every hook
    obs = synthetic_frame(2)

    with plugin_registered(examples["tinynet"], "tinynet") as registry:
        net = registry.architecture("tinynet").build(input_channels=4)
        torch.save(net.state_dict(), tmp_path / "tiny.pt")
        tiny = load_model(tmp_path / "tiny.pt", LoadOptions(architecture="tinynet"))
        assert tiny.contract.output_layout == "stacked" and tiny.predict(obs.rgb, obs.depth_m).maps.quality.shape \
            == (224, 224)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(2):
        np.save(frames / f"{i}.npy", obs.depth_m + i)
    with plugin_registered(examples["npy_depth"], "npy_depth") as registry:
        read = list(registry.scene_sources["npy-depth"].open({"dir": frames}))
        assert len(read) == 2 and np.allclose(read[1].depth_m, obs.depth_m + 1, equal_nan=True)
    with plugin_registered(examples["parameter_budget"], "parameter_budget") as registry:
        check = registry.checks["parameter_budget"]
        assert run_check(check, {"model": model}).status == Status.PASS
        assert run_check(check, {"model": model, "limits": {"max_parameters": 10}}).status == Status.FAIL
        report = Report("gate", checks=[run_check(check, {"model": model, "limits": {"max_parameters": 10}})])
    with plugin_registered(examples["verdict_line"], "verdict_line") as registry:
        out = io.StringIO()
        registry.reporters["verdict-line"].write(report, out)
        assert out.getvalue() == "FAIL parameter_budget=FAIL\n"
    with plugin_registered(examples["keep_away"], "keep_away"), \
            plugin_registered(examples["dark_hands"], "dark_hands"):
        hand = np.zeros(obs.rgb.shape[:2], bool)
        first = policies.original(model, obs, None).grasp
        r, c = int(round(first.row)), int(round(first.col))
        hand[max(0, r - 30):r + 30, max(0, c - 30):c + 30] = True
        gloved = Observation(np.where(hand[..., None], np.uint8(10), obs.rgb), obs.depth_m, obs.intrinsics)
        mask = segment.hand_mask(gloved, source="dark-gloves")
        assert mask[hand].mean() > 0.95 and mask[~hand].mean() < 0.05
        moved = policies.get_policy("keep_away")(model, gloved, mask).grasp
        assert moved is not None and not mask[int(round(moved.row)), int(round(moved.col))]
    with plugin_registered(examples["hello"], "hello"):
        said = run_cli(["hello", "plugins"])
        assert said.exit_code == 0 and said.stdout == "hello plugins\n"
