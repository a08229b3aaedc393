"""scripts/mutation_test.py's groups name modules and tests that exist: a module that moves must
not drop out of the mutation run unnoticed (docs/mutation.md)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("mutation_test", REPO / "scripts" / "mutation_test.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_group_names_modules_and_tests_of_the_tree(tmp_path):
    mt = _script()
    assert mt.problems() == []
    # and a moved module or test is named
    (tmp_path / "graspaudit").mkdir()
    (tmp_path / "graspaudit" / "limits.py").write_text("")
    (tmp_path / "tests").mkdir()
    missing = mt.problems(tmp_path)
    assert "limits: no module matches graspaudit/limits.py" not in missing
    assert "limits: no test file tests/test_limits.py" in missing
    assert "results: no module matches graspaudit/results.py" in missing


def test_the_safety_modules_of_issue_27_are_each_in_a_group():
    mt = _script()
    mutated = {m for modules, _ in mt.GROUPS.values() for m in modules}
    for module in ("graspaudit/results.py", "graspaudit/imaging.py", "graspaudit/contract.py",
                   "graspaudit/scan/decision.py", "graspaudit/sources/mcap_read.py"):
        assert module in mutated, module
    for path in sorted((REPO / "graspaudit" / "modelfile").glob("*.py")):
        assert str(path.relative_to(REPO)) in mutated, path.name
    assert "graspaudit/gate/*" in mutated
    assert mt.ALIASES["modelfile"] == ["modelfile-pickle", "modelfile-torchscript"]
    assert "tests/test_mutation_gaps_scan.py" in mt.group_tests("scan-decision")


def test_list_prints_every_group():
    mt = _script()
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert mt.main(["--list"]) == 0
    assert [line.split(":")[0] for line in out.getvalue().splitlines()] == list(mt.GROUPS)
    json.dumps(mt.GROUPS)  # the summary records them as JSON
