"""Mutation testing of graspaudit's safety code with mutmut: do the tests notice it breaking?

Each group names product modules and the tests that guard them. The script copies the
repository's tracked files (the working tree's, or one commit's with ``--rev``) into a scratch
folder, writes mutmut's configuration there, links ``shared/`` beside the copy (the peer model
the tests use), runs ``mutmut run`` on that group and prints the killed share with every
surviving mutant, so that each survivor can be killed by a test or listed as equivalent
(docs/mutation.md). ``--summary FILE`` writes the counts and every survivor, with its diff, as
JSON (groups run later are merged into the same file).

    python scripts/mutation_test.py --list                    # the groups, checked against the tree
    python scripts/mutation_test.py --group results --max-children 1 --rev HEAD --summary /tmp/m.json
    python scripts/mutation_test.py --group modelfile          # = modelfile-pickle + modelfile-torchscript
    python scripts/mutation_test.py --group mcap --mutants 'graspaudit.sources.mcap_read.*'   # a named subset
    python scripts/mutation_test.py --group mcap --resume --mutants NAME     # re-run one in the existing copy
    python scripts/mutation_test.py --group results --summary /tmp/m.json --retest   # survivors, with today's tests

Needs ``pip install mutmut`` (3.x; not a test dependency: a run takes minutes to hours).
"""

from __future__ import annotations

import argparse
import fnmatch
import glob
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

_PICKLE_TESTS = ["tests/test_model_files.py", "tests/test_malicious_models.py", "tests/test_pickle_safety.py",
                 "tests/test_weights_match_torch.py"]

#: group -> (modules to mutate, tests that guard them); every module and test must exist
#: (tests/test_mutation_gaps_groups.py checks this against the tree)
GROUPS: dict[str, tuple[list[str], list[str]]] = {
    "limits": (["graspaudit/limits.py"], ["tests/test_limits.py"]),
    "modelfile-pickle": (["graspaudit/modelfile/__init__.py", "graspaudit/modelfile/pickle_scan.py",
                          "graspaudit/modelfile/pickled.py", "graspaudit/modelfile/safepickle.py",
                          "graspaudit/modelfile/torchcheck.py", "graspaudit/modelfile/torchpickle.py",
                          "graspaudit/modelfile/torchzip.py"],
                         _PICKLE_TESTS),
    "modelfile-torchscript": (["graspaudit/modelfile/torchscript.py", "graspaudit/modelfile/ts_archive.py",
                               "graspaudit/modelfile/ts_code.py", "graspaudit/modelfile/ts_remote.py",
                               "graspaudit/modelfile/ts_wire.py", "graspaudit/modelfile/sandbox.py"],
                              ["tests/test_torchscript_safety.py", "tests/test_model_files.py"]),
    "results": (["graspaudit/results.py"], ["tests/test_results.py", "tests/test_reporters.py",
                                            "tests/test_gate.py", "tests/test_gate_failclosed.py"]),
    "policy": (["graspaudit/gate/*"],
               ["tests/test_policy.py", "tests/test_gate.py", "tests/test_gate_failclosed.py"]),
    "scan-decision": (["graspaudit/scan/decision.py", "graspaudit/scan/margins.py", "graspaudit/scan/stats.py",
                       "graspaudit/scan/calibration.py"],
                      ["tests/test_scan_statistics.py"]),
    "imaging": (["graspaudit/imaging.py", "graspaudit/image_headers.py", "graspaudit/contract.py"],
                ["tests/test_bad_input.py", "tests/test_input_limits.py", "tests/test_cli.py"]),
    "mcap": (["graspaudit/sources/mcap.py", "graspaudit/sources/mcap_read.py", "graspaudit/sources/mcap_records.py",
              "graspaudit/sources/mcap_pairing.py", "graspaudit/sources/mcap_topics.py",
              "graspaudit/sources/ros_msgs.py"],
             ["tests/test_mcap.py", "tests/test_input_limits.py"]),
}

#: tests a group's run leaves out, and why: they measure the process they run in, which mutmut's
#: own (with its trampolines and coverage) is not
DESELECT: dict[str, list[str]] = {
    # the TorchScript worker's memory ceiling is set from the address space of the process that
    # starts it: in mutmut's, oneDNN fails first ("could not create a primitive"); modelfile's concern
    "imaging": ["tests/test_input_limits.py::test_a_torchscript_model_over_the_memory_ceiling_at_load_names_the_limit"],
    "mcap": ["tests/test_input_limits.py::test_a_torchscript_model_over_the_memory_ceiling_at_load_names_the_limit"],
}

#: a name that stands for several groups
ALIASES = {"modelfile": ["modelfile-pickle", "modelfile-torchscript"]}

#: mutmut's statuses that count as the tests noticing the mutant
KILLED = ("killed", "timeout")
#: statuses of mutants that were not tested in this run (outside --mutants, or past --time-limit)
UNTESTED = ("not checked", "skipped")


def gap_tests(group: str) -> list[str]:
    """This group's tests/test_mutation_gaps_<group>.py (tests written for its survivors), if any."""
    name = f"tests/test_mutation_gaps_{group.split('-')[0]}.py"
    return [name] if (REPO / name).is_file() else []


def group_tests(name: str) -> list[str]:
    _, tests = GROUPS[name]
    return list(dict.fromkeys(tests + gap_tests(name)))


def problems(root: Path = REPO) -> list[str]:
    """Modules and tests the groups name that the tree at ``root`` lacks (a group must not shrink silently)."""
    out = []
    for name, (modules, tests) in GROUPS.items():
        for pattern in modules:
            if not [p for p in glob.glob(str(root / pattern)) if p.endswith(".py")]:
                out.append(f"{name}: no module matches {pattern}")
        for test in tests:
            if not (root / test).is_file():
                out.append(f"{name}: no test file {test}")
    return out


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True, text=True).stdout


def tracked_files() -> list[str]:
    out = git("ls-files", "-co", "--exclude-standard")
    return [line for line in out.splitlines() if line and (REPO / line).is_file()]


def copy_tree(copy: Path, rev: str | None) -> None:
    """The repository's files into ``copy``: one commit's (``rev``), else the working tree's."""
    if rev is not None:
        archive = subprocess.run(["git", "archive", "--format=tar", rev], cwd=REPO, check=True,
                                 capture_output=True).stdout
        copy.mkdir(parents=True, exist_ok=True)
        import io
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(copy, filter="data")
        return
    for name in tracked_files():
        target = copy / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, target)


def prepare(work: Path, modules: list[str], tests: list[str], rev: str | None, resume: bool,
            deselect: list[str] = ()) -> Path:
    """A copy of the repository in ``work/repo`` configured for mutmut on ``modules``. With
    ``resume`` the files are refreshed but mutmut's folder (``mutants/``, its results) is kept."""
    copy = work / "repo"
    if work.exists() and not resume:
        shutil.rmtree(work)
    copy_tree(copy, rev)
    shared = REPO.parent / "shared"
    if shared.exists():  # the tests find the peer model at <repo>/../shared, from the copy and from mutants/
        for link in (work / "shared", copy / "shared"):
            if not link.is_symlink():
                link.symlink_to(shared)
    missing = [t for t in tests if not (copy / t).is_file()]
    if missing:
        raise SystemExit(f"the copy lacks the tests {missing}: fix the group in {Path(__file__).name}")
    config = {
        "source_paths": ["graspaudit"],
        "only_mutate": modules,
        # everything the tests may read (fixtures, scripts they import, the example workflow, ...)
        "also_copy": sorted(p.name for p in copy.iterdir() if p.name not in ("graspaudit", "mutants", "shared")),
        "pytest_add_cli_args_test_selection": tests,
        "pytest_add_cli_args": ["-p", "no:cacheprovider", "-x", "-q", *[f"--deselect={d}" for d in deselect]],
        "mutate_only_covered_lines": True,
        # the tests fork (the gate's isolated checks, the TorchScript worker): mutmut's plain fork
        # runner reaps those children as if they were its mutants and stops (KeyError); its fork
        # server ignores pids it did not start, and keeps torch out of mutmut's own process
        "process_isolation": "forkserver",
    }
    text = (copy / "pyproject.toml").read_text(encoding="utf-8").split("\n[tool.mutmut]\n")[0]
    lines = ["", "[tool.mutmut]"] + [f"{key} = {json.dumps(value)}" for key, value in config.items()]
    (copy / "pyproject.toml").write_text(text.rstrip("\n") + "\n" + "\n".join(lines) + "\n", encoding="utf-8")
    return copy


def run(copy: Path, max_children: int, mutants: list[str], time_limit: float | None) -> tuple[dict[str, str], bool]:
    """Run mutmut in ``copy`` (only ``mutants``' names or patterns, when given; stopped after
    ``time_limit`` seconds); every mutant's status, and whether the run was stopped."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GRASPAUDIT_LOAD_PLUGINS": ""}
    proc = subprocess.Popen(["mutmut", "run", "--max-children", str(max_children), *mutants], cwd=copy, env=env,
                            start_new_session=True)
    stopped = False
    try:
        proc.wait(timeout=time_limit)
    except subprocess.TimeoutExpired:
        stopped = True
        os.killpg(proc.pid, signal.SIGTERM)  # mutmut and the test processes it forked: its own session
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    listing = subprocess.run(["mutmut", "results", "--all", "true"], cwd=copy, env=env, capture_output=True,
                             text=True, check=False).stdout
    statuses: dict[str, str] = {}
    for line in listing.splitlines():
        match = re.match(r"\s*(\S+): (.+)$", line)
        if match:
            statuses[match.group(1)] = match.group(2).strip()
    return statuses, stopped


def show(copy: Path, mutant: str) -> str:
    return subprocess.run(["mutmut", "show", mutant], cwd=copy, capture_output=True, text=True, check=False).stdout


def selected(name: str, patterns: list[str]) -> bool:
    return not patterns or any(fnmatch.fnmatchcase(name, p) for p in patterns)


def measure(name: str, args: argparse.Namespace) -> dict:
    """Run one group; its counts and survivors."""
    modules, tests = GROUPS[name][0], group_tests(name)
    start = time.monotonic()
    copy = prepare(args.work / name, modules, tests, args.rev, args.resume, DESELECT.get(name, []))
    statuses, stopped = run(copy, args.max_children, args.mutants, args.time_limit)
    # a resumed run keeps earlier results: count the mutants asked for this time
    statuses = {k: v for k, v in statuses.items() if selected(k, args.mutants)}
    counted = {k: v for k, v in statuses.items() if v not in UNTESTED}
    killed = sum(v in KILLED for v in counted.values())
    by_status: dict[str, int] = {}
    for status in statuses.values():
        by_status[status] = by_status.get(status, 0) + 1
    survivors = [{"mutant": k, "status": v, "diff": show(copy, k)}
                 for k, v in sorted(counted.items()) if v not in KILLED]
    return {"modules": modules, "tests": tests, "deselected": DESELECT.get(name, []), "killed": killed, "total": len(counted),
            "share": round(killed / len(counted), 4) if counted else None, "mutants_generated": len(statuses),
            "untested": sum(v in UNTESTED for v in statuses.values()), "by_status": by_status,
            "stopped_after_s": args.time_limit if stopped else None, "selection": args.mutants,
            "wall_s": round(time.monotonic() - start), "copy": str(copy), "survivors": survivors,
            "untested_mutants": sorted(k for k, v in statuses.items() if v in UNTESTED)}


def retest(name: str, args: argparse.Namespace, summary: dict) -> dict:
    """Re-run the survivors of a group's last run (from ``summary``) against its gap tests as they
    are now (the working tree's, or ``--rev``'s), each mutant switched on as mutmut does
    (``MUTANT_UNDER_TEST``): which are killed now. The group's other tests are not run again: the
    mutant survived them, and the copy keeps them as they were."""
    result = summary["groups"][name]
    copy = Path(result["copy"])
    tests_commit = git("rev-parse", args.rev or "HEAD").strip()  # the gap tests taken now
    fresh = args.work / name / "retest"
    if fresh.exists():
        shutil.rmtree(fresh)
    copy_tree(fresh, args.rev)
    # only the gap tests are taken anew (the copy's other tests and product code stay as measured)
    tests = group_tests(name)
    for test in tests:
        if "mutation_gaps" in test:
            shutil.copy2(fresh / test, copy / "mutants" / test)
    # the group's other tests are as they were when the mutant survived them: only the gap tests can kill it now
    tests = [t for t in tests if "mutation_gaps" in t]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GRASPAUDIT_LOAD_PLUGINS": ""}
    clean = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-x", "-q", *tests],
                           cwd=copy / "mutants", env={**env, "MUTANT_UNDER_TEST": ""}, capture_output=True,
                           text=True, check=False)
    if clean.returncode != 0:  # a kill must come from the mutant, not from tests that fail anyway
        raise SystemExit(f"{name}: the tests fail without a mutant in {copy / 'mutants'}:\n{clean.stdout[-3000:]}")
    now = []
    untested = [{"mutant": m, "status": "not checked", "diff": show(copy, m)} for m in result.get("untested_mutants", [])]
    for survivor in result["survivors"] + untested:
        if not selected(survivor["mutant"], args.mutants):  # --mutants: only these are re-run
            now.append({**survivor, "retest": "not re-run"})
            continue
        start = time.monotonic()
        try:
            rc = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-x", "-q", *tests],
                                cwd=copy / "mutants", env={**env, "MUTANT_UNDER_TEST": survivor["mutant"]},
                                capture_output=True, check=False, timeout=args.retest_timeout).returncode
            status = {0: "survived", 1: "killed", 3: "killed"}.get(rc, f"exit {rc}")
        except subprocess.TimeoutExpired:
            status = "timeout"
        now.append({**survivor, "retest": status, "retest_s": round(time.monotonic() - start)})
        print(f"   {status:>12}  {survivor['mutant']}", flush=True)
    # a mutant the run did not reach and the gap tests kill now is counted, killed; one they do
    # not kill stays untested (the run's other tests might have killed it)
    killed_now = sum(s["retest"] in KILLED for s in now)
    reached = sum(s["retest"] in KILLED for s in now if s["status"] == "not checked")
    # survivors --mutants left out stay as they were
    total = result["total"] + reached
    return {**result, "killed": result["killed"] + killed_now, "total": total,
            "share": round((result["killed"] + killed_now) / total, 4) if total else None,
            "untested": result["untested"] - reached,
            "killed_by_retest": [s["mutant"] for s in now if s["retest"] in KILLED],
            "retest_tests_commit": tests_commit, "retest_working_tree": args.rev is None,
            "untested_mutants": [s["mutant"] for s in now if s["status"] == "not checked" and s["retest"] not in KILLED],
            "survivors": [s for s in now if s["status"] != "not checked" and s["retest"] not in KILLED]}


def provenance(rev: str | None) -> dict:
    commit = git("rev-parse", rev or "HEAD").strip()
    dirty = rev is None and bool(git("status", "--porcelain", "--untracked-files=no").strip())
    try:
        from importlib.metadata import version
        mutmut_version = version("mutmut")
    except Exception:  # noqa: BLE001 - only for the record
        mutmut_version = "unknown"
    return {"commit": commit, "working_tree_changes": dirty, "mutmut": mutmut_version,
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--group", action="append", choices=sorted([*GROUPS, *ALIASES]),
                        help="group(s) to run (default: all)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/graspaudit-mutation"))
    parser.add_argument("--max-children", type=int, default=2)
    parser.add_argument("--rev", help="mutate this commit's files (default: the working tree's)")
    parser.add_argument("--mutants", action="append", default=[],
                        help="only these mutants (names or mutmut patterns such as 'graspaudit.results.x_*')")
    parser.add_argument("--time-limit", type=float, help="stop a group's run after this many seconds "
                                                          "(the mutants not reached are counted apart)")
    parser.add_argument("--resume", action="store_true", help="keep the group's copy and mutmut's results")
    parser.add_argument("--summary", type=Path, help="write (merge into) this JSON file: counts and survivors")
    parser.add_argument("--retest", action="store_true",
                        help="re-run the survivors --summary lists for each group with the tests as they are now")
    parser.add_argument("--retest-timeout", type=float, default=900, help="seconds per re-run survivor")
    parser.add_argument("--list", action="store_true", help="print the groups and exit")
    args = parser.parse_args(argv)
    wrong = problems()
    if args.list:
        for name in GROUPS:
            print(f"{name}: {' '.join(GROUPS[name][0])}  <-  {' '.join(group_tests(name))}")
        for problem in wrong:
            print(f"!! {problem}", file=sys.stderr)
        return 1 if wrong else 0
    if wrong and args.rev is None:
        print("\n".join(f"mutation_test: {p}" for p in wrong), file=sys.stderr)
        return 2
    if shutil.which("mutmut") is None:
        print("mutmut is not installed: pip install mutmut", file=sys.stderr)
        return 2
    names = [g for name in (args.group or list(GROUPS)) for g in ALIASES.get(name, [name])]
    summary = json.loads(args.summary.read_text()) if args.summary and args.summary.exists() else {"groups": {}}
    total_killed = total = 0
    if args.retest and not (args.summary and args.summary.exists()):
        parser.error("--retest needs the --summary of an earlier run")
    for name in dict.fromkeys(names):
        if args.retest:
            print(f"\n== {name}: re-running {len(summary['groups'][name]['survivors'])} survivors")
            result = retest(name, args, summary)
        else:
            result = {**provenance(args.rev), **measure(name, args)}
        total_killed += result["killed"]
        total += result["total"]
        share = f"{result['share']:.1%}" if result["total"] else "-"
        note = f", stopped after {result['stopped_after_s']:g} s" if result["stopped_after_s"] else ""
        print(f"\n== {name}: {result['killed']}/{result['total']} mutants killed ({share}); "
              f"{result['untested']} of {result['mutants_generated']} not tested{note}")
        for s in result["survivors"]:
            print(f"   {s['status']:>12}  {s['mutant']}    (mutmut show {s['mutant']}, in {result['copy']})")
        summary["groups"][name] = result
        if args.summary:
            args.summary.write_text(json.dumps(summary, indent=1) + "\n")
    if total:
        print(f"\nall groups: {total_killed}/{total} killed ({total_killed / total:.1%})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
