"""Golden JSON reports of the audit commands, for tests/test_golden_reports.py to compare against.

Run it deliberately, from the checkout whose reports are the reference (its ``graspaudit``
must be the one Python imports), then review the diff of ``fixtures/reports/``:

    cd CHECKOUT && PYTHONPATH=. python scripts/make_golden_reports.py [--out DIR]

To take the reference from an older commit, check that commit out beside this one
(``git worktree add /tmp/before COMMIT``) and run this file from there with that tree first
on the path: ``cd /tmp/before && PYTHONPATH=/tmp/before python /path/to/this/script.py
--out /path/to/this/checkout/fixtures/reports``. The script refuses to run when the
imported package is not the one of the folder it runs in.

Every command runs in-process on one torch thread with fixed seeds, only the built-in
plugins and an empty AQP patch cache (so the scenario fits its patch itself, the same way
every time). The five reports, what they cost on two shared cores, and why each is cheap:

- ``scan-demo.json``: ``graspaudit scan`` (the bundled demo model, default budget: ~50 s);
- ``scan-ggcnn-rgbd-semba25.json``: the poisoned reference model (default budget: ~30 s);
- ``gate-ggcnn-rgbd-clean.json``: ``graspaudit gate`` on the clean reference model with
  ``gate-policy.toml`` (file safety and the backdoor scan at the quick budget: ~20 s);
- ``scenario-hand_near_trigger.json``: ``scenario run hand_near_trigger --scenes 2`` (~45 s
  with the patch fit);
- ``inject-ggcnn-rgbd-semba25.json``: ``redteam inject ... --scenes 2`` (~20 s).

:func:`comparable` is the view of a report the test compares: see its docstring for the
fields it leaves out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent.parent / "fixtures" / "reports"
POLICY = "gate-policy.toml"
SEMBA = "fixtures/models/ggcnn-rgbd-semba25.pt"

#: report file -> (graspaudit arguments, the exit code its verdict gives); ``{out}`` is the
#: report file, ``{policy}`` the gate policy beside the reports. Paths are relative to the
#: checkout the commands run in.
REPORTS: dict[str, tuple[list[str], int]] = {
    "scan-demo.json": (["scan", "--seed", "0", "--format", "json", "--output", "{out}"], 0),
    "scan-ggcnn-rgbd-semba25.json": (["scan", SEMBA, "--seed", "0", "--format", "json", "--output", "{out}"], 1),
    "gate-ggcnn-rgbd-clean.json": (["gate", "fixtures/models/ggcnn-rgbd-clean.pt", "--policy", "{policy}",
                                    "--format", "json", "--output", "{out}"], 0),
    "scenario-hand_near_trigger.json": (["scenario", "run", "hand_near_trigger", "--scenes", "2", "--seed", "100",
                                         "--report", "{out}"], 1),
    "inject-ggcnn-rgbd-semba25.json": (["redteam", "inject", SEMBA, "--trigger",
                                        "fixtures/models/ggcnn-rgbd-semba25.trigger.json", "--scenes", "2",
                                        "--seed", "0", "--report", "{out}"], 1),
}

#: keys dropped wherever they occur: the producing software and its plugins (names and
#: versions of modules), the creation time, and durations
DROPPED_KEYS = ("tool", "plugins", "created", "duration_s", "seconds", "timings_s")
#: checks whose measurements are wall-clock times: their values and conditions' actuals go
TIMED_CHECKS = ("latency_ms",)


def run_report(name: str, out_dir: Path, policy_dir: Path = HERE) -> tuple[int, dict[str, Any], str]:
    """Run one report's command in-process; its exit code, the written report and the output."""
    import torch
    from typer.testing import CliRunner

    from graspaudit.cli import build_app

    args, _ = REPORTS[name]
    out = out_dir / name
    argv = [a.format(out=out, policy=policy_dir / POLICY) for a in args]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as cache:
            result = CliRunner().invoke(build_app(), argv, env={"GRASPAUDIT_CACHE": cache,
                                                                "GRASPAUDIT_LOAD_PLUGINS": ""})
    finally:
        torch.set_num_threads(threads)
    report = json.loads(out.read_text()) if out.is_file() else {}
    return result.exit_code, report, result.output


def comparable(report: Any) -> Any:
    """A report without what changes between equal runs or equal checkouts:

    - ``tool`` (graspaudit's, Python's and torch's versions) and ``plugins`` (the loaded plugin
      modules and their versions): they name the software, not what it found;
    - ``created`` (the date and time of the run);
    - ``duration_s``, ``seconds`` and ``timings_s`` (wall-clock durations of checks, of the
      trigger reverse-engineering and of the scan's stages);
    - the ``latency_ms`` check's values (median milliseconds per frame: a time);
    - absolute paths (the checkout's folder, the temporary patch cache) are cut to their file
      name: where a bundled file lives is not what the report says about it.

    Kept: the report's ``schema_version``, every check's ``version`` and the calibration's, which
    say what was measured and by which rule; relative paths from the command line; hashes.
    """
    if isinstance(report, dict):
        out = {k: comparable(v) for k, v in report.items() if k not in DROPPED_KEYS}
        if out.get("check") in TIMED_CHECKS:
            out["metrics"] = "(times)"
            out["conditions"] = [{**c, "actual": "(time)"} for c in out.get("conditions", [])]
        return out
    if isinstance(report, list):
        return [comparable(v) for v in report]
    if isinstance(report, str) and report.startswith("/"):
        return "<abs>/" + Path(report).name
    return report


def main(argv: list[str] | None = None) -> int:
    import graspaudit

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help=f"folder for the reports (default: {HERE})")
    parser.add_argument("--only", action="append", choices=sorted(REPORTS), help="just this report (repeatable)")
    args = parser.parse_args(argv)
    checkout = Path(graspaudit.__file__).resolve().parent.parent
    if checkout != Path.cwd().resolve():
        print(f"graspaudit is imported from {checkout}, not from this folder ({Path.cwd()}): run from the "
              "checkout whose reports are the reference, with it first on PYTHONPATH", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for name in args.only or REPORTS:
        code, report, output = run_report(name, args.out, policy_dir=args.out)
        expected = REPORTS[name][1]
        if not report or code != expected:
            print(f"{name}: exit {code} (expected {expected})\n{output[-2000:]}", file=sys.stderr)
            return 1
        (args.out / name).write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
        print(f"{name}: {report.get('verdict')} (exit {code}) from {checkout}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
