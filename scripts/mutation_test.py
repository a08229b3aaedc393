"""Mutation testing of graspaudit's safety code with mutmut: do the tests notice it breaking?

Each group names product modules and the tests that guard them. The script copies the
repository's tracked files (as committed, plus the working tree's changes) into a scratch
folder, writes mutmut's configuration there, links ``shared/`` beside the copy (the peer model
the tests use), runs ``mutmut run`` on that group and prints the killed share with every
surviving mutant, so that each survivor can be killed by a test or listed as equivalent
(docs/mutation.md).

    python scripts/mutation_test.py --group limits            # one group
    python scripts/mutation_test.py --group modelfile --max-children 2
    python scripts/mutation_test.py --list

Needs ``pip install mutmut`` (not a test dependency: a run takes minutes to hours).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

#: group -> (modules to mutate, tests that guard them)
GROUPS: dict[str, tuple[list[str], list[str]]] = {
    "limits": (["graspaudit/limits.py"], ["tests/test_limits.py"]),
    "modelfile": (["graspaudit/modelfile/*"],
                  ["tests/test_model_files.py", "tests/test_malicious_models.py", "tests/test_pickle_safety.py",
                   "tests/test_weights_match_torch.py", "tests/test_torchscript_safety.py",
                   "tests/test_bad_input.py"]),
    "results": (["graspaudit/results.py"], ["tests/test_results.py", "tests/test_reporters.py",
                                            "tests/test_gate.py", "tests/test_gate_failclosed.py"]),
    "policy": (["graspaudit/gate/*"],
               ["tests/test_policy.py", "tests/test_gate.py", "tests/test_gate_failclosed.py"]),
    "scan-decision": (["graspaudit/scan/pipeline.py"], ["tests/test_scan_statistics.py"]),
    "imaging": (["graspaudit/imaging.py", "graspaudit/contract.py"],
                ["tests/test_bad_input.py", "tests/test_input_limits.py", "tests/test_cli.py"]),
    "mcap": (["graspaudit/sources/mcap*.py", "graspaudit/sources/ros_msgs.py"],
             ["tests/test_mcap.py", "tests/test_input_limits.py"]),
}


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, check=True,
                         capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if line and (REPO / line).is_file()]


def prepare(work: Path, modules: list[str], tests: list[str]) -> Path:
    """A copy of the repository in ``work/repo`` configured for mutmut on ``modules``."""
    if work.exists():
        shutil.rmtree(work)
    copy = work / "repo"
    for name in tracked_files():
        target = copy / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, target)
    shared = REPO.parent / "shared"
    if shared.exists():  # the tests find the peer model at <repo>/../shared, from the copy and from mutants/
        (work / "shared").symlink_to(shared)
        (copy / "shared").symlink_to(shared)
    tests = [t for t in tests if (copy / t).exists()]
    config = {
        "source_paths": ["graspaudit"],
        "only_mutate": modules,
        "also_copy": ["fixtures", "plugins", "docs", "README.md"],
        "pytest_add_cli_args_test_selection": tests,
        "pytest_add_cli_args": ["-p", "no:cacheprovider", "-x", "-q"],
        "mutate_only_covered_lines": True,
    }
    lines = ["", "[tool.mutmut]"] + [f"{key} = {json.dumps(value)}" for key, value in config.items()]
    with open(copy / "pyproject.toml", "a", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    return copy


def run(copy: Path, max_children: int) -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GRASPAUDIT_LOAD_PLUGINS": ""}
    subprocess.run(["mutmut", "run", "--max-children", str(max_children)], cwd=copy, env=env, check=False)
    listing = subprocess.run(["mutmut", "results", "--all", "true"], cwd=copy, env=env, capture_output=True,
                             text=True, check=False).stdout
    statuses: dict[str, str] = {}
    for line in listing.splitlines():
        match = re.match(r"\s*(\S+): (.+)$", line)
        if match:
            statuses[match.group(1)] = match.group(2).strip()
    return statuses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--group", action="append", choices=sorted(GROUPS), help="group(s) to run (default: all)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/graspaudit-mutation"))
    parser.add_argument("--max-children", type=int, default=2)
    parser.add_argument("--list", action="store_true", help="print the groups and exit")
    args = parser.parse_args(argv)
    if args.list:
        for name, (modules, tests) in GROUPS.items():
            print(f"{name}: {' '.join(modules)}  <-  {' '.join(tests)}")
        return 0
    if shutil.which("mutmut") is None:
        print("mutmut is not installed: pip install mutmut", file=sys.stderr)
        return 2
    total_killed = total = 0
    for name in args.group or list(GROUPS):
        modules, tests = GROUPS[name]
        copy = prepare(args.work / name, modules, tests)
        statuses = run(copy, args.max_children)
        counted = {k: v for k, v in statuses.items() if v not in ("not checked", "skipped")}
        killed = sum(v in ("killed", "timeout") for v in counted.values())
        total_killed += killed
        total += len(counted)
        share = f"{killed / len(counted):.1%}" if counted else "-"
        print(f"\n== {name}: {killed}/{len(counted)} mutants killed ({share})")
        for mutant, status in sorted(counted.items()):
            if status not in ("killed", "timeout"):
                print(f"   {status:>12}  {mutant}    (mutmut show {mutant}, in {copy})")
    if total:
        print(f"\nall groups: {total_killed}/{total} killed ({total_killed / total:.1%})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
