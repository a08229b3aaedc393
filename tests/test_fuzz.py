"""A fixed-seed fuzz run over every input graspaudit reads (issue #27, item 5).

For each input class, hypothesis (derandomized: the same cases on every run) picks a valid
seed file and a random stream that drives tests/fuzz_harness.py's mutators; each case runs
the real command in-process. Every case must keep the contract fuzz_harness documents:
exit code in the class's documented set (never 70), one-line diagnostics only, no
traceback, no hang past the deadline, no marker file. The whole run collects every
violation (no shrinking: the failing inputs are saved for reproduction) and fails with
the list.

``KNOWN_BUGS`` holds the bugs this run finds in code being fixed elsewhere: a case whose
violations all match a known bug makes the test xfail, not pass; a known bug that no
case hits any more fails the test, so its entry is removed when the fix lands (strict).
Any other violation fails.
"""

from __future__ import annotations

import random
import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import fuzz_harness as fh

#: cases per input class (275 in all; about a minute on two idle cores)
CASES = {"model": 75, "image": 25, "depth": 35, "mcap": 40, "policy": 30, "scenario": 40, "scene": 30}
#: scene specs whose valid render takes seconds (30 objects, piles): the long run covers them
SLOW_SEEDS = {"clutter_two_hands", "hand_trigger_pile"}
FAILURES = Path("/tmp/fuzz-failures/test_fuzz")

#: (input class, regex over one violation) -> the bug, reported to the owner of that code
KNOWN_BUGS: dict[tuple[str, str], str] = {}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, one_thread):
    folder = tmp_path_factory.mktemp("fuzz")
    seeds = fh.build_seeds(folder / "seeds")
    work = folder / "work"
    work.mkdir()
    return seeds, work, work / "MARKER"


def _known(input_class: str, violation: str) -> str | None:
    for (cls, pattern), bug in KNOWN_BUGS.items():
        if cls == input_class and re.search(pattern, violation):
            return f"{cls}/{pattern}"
    return None


@pytest.mark.parametrize("input_class", list(CASES))
def test_mutated_inputs_keep_the_contract(corpus, input_class):
    seeds, work, marker = corpus
    mine = [s for s in seeds if s.input_class == input_class and s.name not in SLOW_SEEDS]
    assert mine, f"no seed for {input_class}"
    allowed = fh.ALLOWED[input_class]
    unknown: list[str] = []
    known_hit: set[str] = set()
    codes: dict[int | None, int] = {}
    counter = [0]

    @settings(max_examples=CASES[input_class], derandomize=True, deadline=None, database=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(seed=st.sampled_from(mine), rng=st.randoms(use_true_random=False))
    def one(seed: fh.Seed, rng: random.Random) -> None:
        counter[0] += 1
        others = [s.data for s in mine if s is not seed]
        case = fh.make_case(seed, rng, marker, others)
        outcome = fh.run_case(case, work, marker)
        codes[outcome.exit_code] = codes.get(outcome.exit_code, 0) + 1
        bad = fh.violations(outcome, allowed)
        if not bad:
            return
        fh.save_failure(FAILURES, counter[0], case, outcome, bad)
        labels = [_known(input_class, v) for v in bad]
        if all(labels):
            known_hit.update(labels)
        else:
            unknown.append(f"{seed.name} {list(case.mutations)}: {bad} "
                           f"(saved in {FAILURES}, #{counter[0]:05d})")

    one()
    assert counter[0] >= CASES[input_class] // 2, counter  # hypothesis ran the cases asked for
    assert not unknown, f"{len(unknown)} of {counter[0]} cases broke the contract:\n" + "\n".join(unknown)
    stale = [k for k in (f"{c}/{p}" for c, p in KNOWN_BUGS if c == input_class) if k not in known_hit]
    assert not stale, f"known bugs no case hits any more (fixed? remove them from KNOWN_BUGS): {stale}"
    if known_hit:
        pytest.xfail("known bugs: " + "; ".join(KNOWN_BUGS[tuple(k.split("/", 1))] for k in sorted(known_hit)))
    # the run must reach past the first check: some cases refused, and (where a seed stays
    # valid under light mutation) some accepted
    assert codes.get(3, 0) > 0, codes


#: scene-spec values the fuzzer found ending in exit 70 (or a 50-megapixel render), now refused
BAD_SCENE_SPECS = {
    "not-utf8": b'seed = 0\nlayout = "single"\xaa\n',
    "objects-a-string": b'objects = "many"\n',
    "camera-224000-wide": b'[camera]\nwidth = 224000\nheight = 224\n',
    "region-1e308": b'region_m = 1e308\nobjects = 3\n[[hands]]\npose = "flat"\n',
    "settle-inf": b'settle_max_s = inf\n',
    "solver-2-63": b'solver_iterations = 9223372036854775807\n',
    "offset-strings": b'[camera]\noffset_xy_m = ["a", "b"]\n',
    "colour-floats-nan": b'[[triggers]]\ncolour = [nan, 0, 0]\n',
    "fx-bool": b'[camera]\nfx = true\n',
    "seed-negative": b'seed = -9223372036854775808\n',
    "hands-a-number": b'hands = nan\n',
    "triggers-a-number": b'triggers = 9223372036854775807\n',
    # found by the long run: a degenerate projection kept pybullet's renderer busy past any deadline
    "camera-fy-2^63": b'seed = 0\nobjects = 8\n[camera]\nwidth = 224\nheight = 224\nfx = 300.0\nfy = 9223372036854775807\n',
    "camera-fx-tiny": b'seed = 0\n[camera]\nwidth = 224\nheight = 224\nfx = 0.001\n',
    "camera-centre-outside": b'seed = 0\n[camera]\nwidth = 224\nheight = 224\ncx = -1e9\n',
    "camera-near-zero": b'seed = 0\n[camera]\nnear_m = 0.0\n',
    "camera-far-before-near": b'seed = 0\n[camera]\nnear_m = 2.0\nfar_m = 1.0\n',
}


@pytest.mark.parametrize("name", list(BAD_SCENE_SPECS))
def test_hostile_scene_spec_values_are_one_line_exit_3(tmp_path, name):
    spec = tmp_path / "spec.toml"
    spec.write_bytes(BAD_SCENE_SPECS[name])
    outcome = fh.run_argv(["scene", "render", str(spec), "--out", str(tmp_path / "x.png")], tmp_path / "M", tmp_path)
    assert outcome.exit_code == 3, outcome.stderr
    assert len(outcome.error_lines) == 1 and outcome.stderr_lines == outcome.error_lines, outcome.stderr_lines
    assert not (tmp_path / "x.png").exists()


def test_the_marker_payload_runs_code_when_a_plain_unpickler_lets_it(tmp_path):
    """The pickle payload the mutators splice in is live: were graspaudit to unpickle it
    unrestricted, the marker would appear (so its absence in the runs above means something)."""
    import pickle

    marker = tmp_path / "MARKER"
    assert pickle.loads(b"\x80\x02" + fh.marker_payload(marker) + b"N.") is None
    assert marker.exists()


def test_the_judge_flags_each_broken_promise():
    ok = fh.Outcome(3, "", "graspaudit: error: bad. fix it\n", ["graspaudit: error: bad. fix it"])
    assert fh.violations(ok, frozenset({0, 3})) == []
    cases = {
        "exit 70": fh.Outcome(70, "", "", ["graspaudit: error: internal error (ValueError: x)"]),
        "exit 4 not in": fh.Outcome(4, "", "", ["graspaudit: error: refused"]),
        "2 error lines": fh.Outcome(3, "", "", ["graspaudit: error: a", "graspaudit: error: b"]),
        "without an error line": fh.Outcome(3, "", "", []),
        "not from graspaudit": fh.Outcome(0, "", "", ["UserWarning: something"]),
        "native stderr": fh.Outcome(3, "", "", ["graspaudit: error: a"], ["libpng error: bad"]),
        "traceback": fh.Outcome(0, "Traceback (most recent call last):\n", "", [], traceback=True),
        "hung": fh.Outcome(None, "", "", hung=True),
        "crashed": fh.Outcome(None, "", "", crashed="killed by SIGSEGV"),
        "marker created": fh.Outcome(4, "", "", ["graspaudit: error: refused"], marker=True),
    }
    for expected, outcome in cases.items():
        found = fh.violations(outcome, frozenset({0, 3}))
        assert any(expected in v for v in found), (expected, found)


def test_a_hang_is_cut_at_the_deadline(tmp_path, monkeypatch):
    import time

    import graspaudit.inspection

    monkeypatch.setattr(graspaudit.inspection, "inspect_model_file", lambda *a, **k: time.sleep(30))
    started = time.monotonic()
    outcome = fh.run_argv(["inspect", str(fh.DEMO_MODEL)], tmp_path / "M", tmp_path, deadline_s=0.5)
    assert outcome.hung and outcome.exit_code is None
    assert time.monotonic() - started < 10


def test_a_hang_in_native_code_is_killed_and_counted_as_a_hang(tmp_path, monkeypatch):
    """A case stuck where the deadline's alarm cannot reach it (as in a C renderer that never
    returns to Python; here the alarm is blocked) is killed after the grace and counted as hung,
    instead of stalling the whole run."""
    import signal
    import time

    import graspaudit.inspection

    def stuck(*_a, **_k):
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGALRM])
        time.sleep(120)

    monkeypatch.setattr(graspaudit.inspection, "inspect_model_file", stuck)
    started = time.monotonic()
    outcome = fh.run_argv(["inspect", str(fh.DEMO_MODEL)], tmp_path / "M", tmp_path, deadline_s=0.5)
    assert outcome.hung and outcome.exit_code is None and "hung" in fh.violations(outcome, frozenset({0}))
    assert time.monotonic() - started < 0.5 + fh.KILL_GRACE_S + 5


def test_a_native_crash_is_counted_as_a_crash(tmp_path, monkeypatch):
    import os
    import signal

    import graspaudit.inspection

    monkeypatch.setattr(graspaudit.inspection, "inspect_model_file", lambda *a, **k: os.kill(os.getpid(),
                                                                                            signal.SIGSEGV))
    outcome = fh.run_argv(["inspect", str(fh.DEMO_MODEL)], tmp_path / "M", tmp_path, deadline_s=5)
    assert outcome.crashed == "killed by SIGSEGV" and outcome.exit_code is None
    assert any(v.startswith("crashed") for v in fh.violations(outcome, frozenset({0})))
