"""Every case of every hostile-corpus builder (tests/hostile_*.py) is refused as documented.

Each builder writes its files and says, per file, the command line that must refuse it, the
exit code and a fragment of the one error line. Here each case runs in-process (typer's
CliRunner, through tests/fuzz_harness.py ``run_argv``: a deadline, a cap on added address
space, C-level stderr captured) and must: exit with its code, print exactly one stderr line
and it ``graspaudit: error: ...`` containing ``says``, print no traceback, and leave the
marker that a payload would create absent. Bombs run too: they are bounded by design
(benchmarks/bench_bombs.py times them in fresh processes).
"""

from __future__ import annotations

import importlib

import pytest

import fuzz_harness as fh
from hostile_common import builders

#: seconds one hostile case may take in-process (bombs must end in < 10 s in a fresh process)
DEADLINE_S = 60.0


@pytest.mark.parametrize("builder", builders())
def test_every_hostile_case_is_refused_with_its_code_and_one_line(builder, tmp_path, one_thread):
    marker = tmp_path / "MARKER"
    folder = tmp_path / builder
    folder.mkdir()
    cases = importlib.import_module(builder).build(folder, marker)
    assert cases, f"{builder} built no case"
    assert len({c.name for c in cases}) == len(cases), "case names must be unique within a builder"
    assert not marker.exists(), f"building {builder}'s corpus created the marker"
    failures = []
    for case in cases:
        outcome = fh.run_argv(case.argv, marker, tmp_path, DEADLINE_S, env=case.env)
        problems = []
        if outcome.hung:
            problems.append(f"ran past {DEADLINE_S:g} s")
        if outcome.marker:
            problems.append("MARKER CREATED: the file ran code")
        if outcome.traceback:
            problems.append(f"traceback ({outcome.exception})")
        if outcome.exit_code != case.exit_code:
            problems.append(f"exit {outcome.exit_code}, documented {case.exit_code}")
        lines = outcome.stderr_lines + outcome.native_stderr
        if len(lines) != 1 or not lines[0].startswith(fh.ERROR_PREFIX):
            problems.append(f"stderr is {len(lines)} lines, not one error line: {lines[:3]}")
        elif case.says and case.says.lower() not in lines[0].lower():
            problems.append(f"the error line does not say {case.says!r}: {lines[0][:200]}")
        if problems:
            failures.append(f"{case.name}: {'; '.join(problems)}")
    assert not failures, f"{len(failures)} of {len(cases)} {builder} cases:\n" + "\n".join(failures)
