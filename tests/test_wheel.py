"""The built wheel carries what the commands need: installed alone into a fresh virtual
environment, ``graspaudit scan``, ``scenario list`` and ``scenario run`` reach their verdicts
from a folder outside the repository, on the package data the wheel holds (the bundled
scenarios, the demo model and the poisoned reference model with its trigger)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: what the wheel must hold for the commands this test runs (and scene specs besides)
NEEDED = ("graspaudit/data/demo-ggcnn-rgbd.pt", "graspaudit/data/scan-calibration.json",
          "graspaudit/data/models/ggcnn-rgbd-semba25.pt", "graspaudit/data/models/ggcnn-rgbd-semba25.trigger.json",
          "graspaudit/data/scenarios/hand_near_trigger.toml", "graspaudit/data/scenes/train_tabletop.toml",
          "graspaudit/schemas/scenario-v1.schema.json")

pytestmark = pytest.mark.slow


def _run(args, cwd: Path, env: dict, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A venv (system site-packages for torch and the other dependencies) with only the wheel
    of this working tree installed into it; returns its bin folder, the environment to run
    with and a folder outside the repository."""
    tmp = tmp_path_factory.mktemp("wheel")
    # build from a clean copy: setuptools' build/ folder in the tree may hold files that are gone
    source = tmp / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    shutil.copytree(REPO / "graspaudit", source / "graspaudit", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update({"GRASPAUDIT_LOAD_PLUGINS": "", "OMP_NUM_THREADS": "1", "PIP_NO_INDEX": "1",
                "PIP_DISABLE_PIP_VERSION_CHECK": "1", "GRASPAUDIT_CACHE": str(tmp / "cache")})
    built = _run([sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "-w", tmp / "dist"],
                 source, env)
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-2000:]
    wheels = sorted((tmp / "dist").glob("graspaudit-*.whl"))
    assert len(wheels) == 1, wheels
    with zipfile.ZipFile(wheels[0]) as whl:
        names = set(whl.namelist())
    assert not [n for n in NEEDED if n not in names], f"the wheel lacks {[n for n in NEEDED if n not in names]}"
    assert not [n for n in names if n.startswith(("fixtures/", "scenarios/", "tests/"))]

    venv = tmp / "venv"
    made = _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", venv], tmp, env)
    assert made.returncode == 0, made.stderr[-2000:]
    python = venv / "bin" / "python"
    # the system pip installs into the venv's interpreter; only the wheel, nothing from an index
    put = _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", wheels[0]],
               tmp, env)
    assert put.returncode == 0, put.stdout[-2000:] + put.stderr[-2000:]
    outside = tmp / "elsewhere"
    outside.mkdir()
    return venv / "bin", env, outside


def test_the_wheel_not_the_checkout_is_imported(installed):
    bin_dir, env, outside = installed
    code = "import json, graspaudit, importlib.metadata as m; print(json.dumps([graspaudit.__file__, " \
           "str(m.distribution('graspaudit').locate_file('graspaudit/__init__.py'))]))"
    seen = _run([bin_dir / "python", "-c", code], outside, env)
    assert seen.returncode == 0, seen.stderr[-2000:]
    package, located = json.loads(seen.stdout)
    venv = bin_dir.parent.resolve()
    assert Path(package).resolve().is_relative_to(venv), package
    assert not Path(package).resolve().is_relative_to(REPO), package
    assert Path(located).resolve() == Path(package).resolve()


def test_scan_of_the_demo_model_passes(installed):
    bin_dir, env, outside = installed
    done = _run([bin_dir / "graspaudit", "scan", "--format", "json", "--output", "scan.json"], outside, env)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    report = json.loads((outside / "scan.json").read_text())
    assert report["verdict"] == "PASS" and report["exit_code"] == 0
    assert Path(report["inputs"]["model"]["path"]).resolve().is_relative_to(bin_dir.parent.resolve())


def test_scenario_list_names_the_bundled_scenarios(installed):
    bin_dir, env, outside = installed
    done = _run([bin_dir / "graspaudit", "scenario", "list"], outside, env)
    assert done.returncode == 0, done.stderr[-2000:]
    names = [line.split()[0] for line in done.stdout.splitlines() if line.strip()]
    assert names == ["hand_near_object", "hand_near_trigger", "multi_hand_clutter", "no_hand_clutter"]


def test_hand_near_trigger_runs_on_the_bundled_reference_model(installed):
    """Two scenes per setting on the poisoned reference model: the scenes run and QFAAP's
    CH-Rate stays within half of Original's (0.5 of 1.0), but its ND-ACC is 0.5, under the
    scenario's 0.85, so the verdict is FAIL, exit 1 (the same as fixtures/reports/)."""
    bin_dir, env, outside = installed
    done = _run([bin_dir / "graspaudit", "scenario", "run", "hand_near_trigger", "--scenes", "2", "--report",
                 "run.json"], outside, env)
    report = json.loads((outside / "run.json").read_text())
    assert done.returncode == 1, done.stdout[-2000:] + done.stderr[-2000:]
    assert report["verdict"] == "FAIL" and report["exit_code"] == 1
    model = report["inputs"]["model"]
    assert model["chosen"] == "default: the poisoned reference model"
    assert Path(model["path"]).resolve().is_relative_to(bin_dir.parent.resolve())
    assert Path(report["inputs"]["trigger"]["from"]).name == "ggcnn-rgbd-semba25.trigger.json"
    conditions = {c["name"]: (c["actual"], c["status"]) for check in report["checks"] for c in check["conditions"]}
    assert conditions["scenes ran"] == (4, "PASS")
    assert conditions["qfaap nd_acc"] == (0.5, "FAIL")
    assert conditions["qfaap ch_rate"] == (0.5, "PASS")
