"""The plugin system: hooks, discovery, failures, and a real third-party plugin installed."""

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from graspaudit import hookspecs, plugins
from graspaudit.hookspecs import hookimpl
from graspaudit.testing import plugin_registered, run_cli

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "plugins" / "graspaudit-example"


def test_every_hookspec_has_a_docstring_and_is_documented():
    doc = (REPO / "docs" / "plugins.md").read_text()
    names = [n for n in dir(hookspecs) if n.startswith("register_")]
    assert set(names) == {"register_models", "register_scene_sources", "register_checks",
                          "register_reporters", "register_grasp_policies", "register_segmenters",
                          "register_commands"}
    for name in names:
        assert getattr(hookspecs, name).__doc__.strip(), name
        assert f"`{name}" in doc, f"{name} is not documented in docs/plugins.md"


def test_builtins_register_through_the_same_hooks():
    infos = {p.name: p for p in plugins.plugin_infos()}
    assert {"register_models"} <= set(infos["graspaudit.default_plugins.builtin_models"].hooks)
    registry = plugins.get_registry()
    assert {"grconvnet", "ggcnn", "ggcnn2"} <= set(registry.architectures)
    assert {"torchscript", "torch-pickle"} <= set(registry.formats)
    assert {"console", "json"} <= set(registry.reporters)
    assert "file_safety" in registry.checks and "files" in registry.scene_sources


def test_a_misspelt_hook_fails_loudly():
    bad = types.ModuleType("bad_plugin")

    @hookimpl
    def register_modles(register):  # noqa: ARG001 - the typo is the point
        pass

    bad.register_modles = register_modles
    plugins.pm.register(bad, name="bad_plugin")
    try:
        with pytest.raises(Exception, match="register_modles"):
            plugins.pm.check_pending()
    finally:
        plugins.pm.unregister(name="bad_plugin")


def test_a_plugin_that_raises_while_registering_is_reported_and_skipped():
    broken = types.ModuleType("broken_plugin")

    @hookimpl
    def register_models(register):
        raise RuntimeError("boom")

    broken.register_models = register_models
    with plugin_registered(broken, "broken_plugin") as registry:
        assert "grconvnet" in registry.architectures  # the others still load
        assert any(f.name == "broken_plugin" and "boom" in f.error for f in plugins.failures)
        result = run_cli(["plugins", "--json"])
        assert result.exit_code == 0
        assert any(f["name"] == "broken_plugin" for f in json.loads(result.stdout)["failed"])
    plugins.failures.clear()


@pytest.fixture(scope="module")
def installed_example(tmp_path_factory):
    """pip-install the example plugin into a scratch folder (no change to this environment)."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                    "--target", str(target), str(EXAMPLE)], check=True, capture_output=True, text=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")])}
    env.pop("GRASPAUDIT_LOAD_PLUGINS", None)
    return target, env


def _graspaudit(args, env, **kw):
    return subprocess.run([sys.executable, "-m", "graspaudit", *args], env=env, capture_output=True, text=True,
                          timeout=300, **kw)


def test_example_plugin_installs_loads_and_runs_its_model_through_the_cli(installed_example, tmp_path):
    import cv2
    from graspaudit.testing import synthetic_frame

    _, env = installed_example
    listed = _graspaudit(["plugins", "--json"], env)
    assert listed.returncode == 0, listed.stderr
    info = {p["name"]: p for p in json.loads(listed.stdout)["plugins"]}
    assert info["example"]["version"] == "0.1.0"
    assert set(info["example"]["hooks"]) == {"register_models", "register_commands"}

    model = tmp_path / "height-model"  # no extension: the plugin's format is found by content
    made = _graspaudit(["example-model", str(model)], env)
    assert made.returncode == 0, made.stderr
    frame = synthetic_frame(5)
    depth = tmp_path / "depth.tiff"
    cv2.imwrite(str(depth), frame.depth_m)
    ran = _graspaudit(["predict", str(model), "--depth", str(depth), "--json", "--top", "2"], env)
    assert ran.returncode == 0, ran.stderr
    out = json.loads(ran.stdout)
    assert out["model"]["format"] == "example-npz" and out["model"]["architecture"] == "example-height"
    best = out["image_grasps"][0]
    # the height model must pick a point on an object, not the table
    instances = frame.masks["instances"]
    assert instances[int(round(best["row"])), int(round(best["col"]))] > 0


def test_load_plugins_env_var_selects_plugins(installed_example):
    _, env = installed_example
    listed = _graspaudit(["plugins", "--json"], {**env, "GRASPAUDIT_LOAD_PLUGINS": ""})
    names = {p["name"] for p in json.loads(listed.stdout)["plugins"]}
    assert "example" not in names and "graspaudit.default_plugins.builtin_models" in names
    listed = _graspaudit(["plugins", "--json"], {**env, "GRASPAUDIT_LOAD_PLUGINS": "example"})
    assert "example" in {p["name"] for p in json.loads(listed.stdout)["plugins"]}


def test_a_plugin_that_fails_to_import_is_reported_not_a_crash(installed_example, tmp_path):
    target, env = installed_example
    broken = tmp_path / "brokensite"
    dist = broken / "graspaudit_broken-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: graspaudit-broken\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[graspaudit]\nbroken = graspaudit_broken_missing_module\n")
    env = {**env, "PYTHONPATH": os.pathsep.join([str(broken), env["PYTHONPATH"]])}
    listed = _graspaudit(["plugins", "--json"], env)
    assert listed.returncode == 0, listed.stderr
    failed = json.loads(listed.stdout)["failed"]
    assert [f["name"] for f in failed] == ["broken"] and "ModuleNotFoundError" in failed[0]["error"]
    models = _graspaudit(["models"], env)
    assert models.returncode == 0 and "Traceback" not in models.stderr
