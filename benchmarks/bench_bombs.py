"""Time and memory of graspaudit on every resource-exhaustion file of the hostile corpus.

    python benchmarks/bench_bombs.py [--timeout 60] [--only NAME]

Every ``HostileCase`` with ``bomb=True`` from the tests/hostile_*.py builders (whichever
exist: tests/hostile_common.py ``build_all``) runs as ``python -m graspaudit ARGS`` in a fresh
process. Wall time is measured around the process; peak memory is the ``ru_maxrss`` that
``os.wait4`` reports for that one process (and any workers it waited for), less the same for an
idle ``python -c "import graspaudit.cli"``. A bomb meets the bar when it ends in under 10 s,
under 1 GB above the idle process, with exit 3 (its documented code). Exit status: 0 when
every bomb meets the bar.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))

MAX_SECONDS = 10.0
MAX_MB = 1024.0


@dataclass
class Run:
    exit_code: int
    seconds: float
    cpu_s: float  #: user + system CPU seconds (a steadier figure than wall time on a shared machine)
    peak_mb: float
    stderr: str
    timed_out: bool


def run(command: list[str], env: dict[str, str], timeout_s: float) -> Run:
    """Run ``command``; its exit code, wall seconds and peak RSS (MB) from ``os.wait4``."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        started = time.monotonic()
        proc = subprocess.Popen(command, stdout=out, stderr=err, env=env, cwd=REPO, start_new_session=True)
        timed_out = threading.Event()

        def kill() -> None:
            timed_out.set()
            os.killpg(proc.pid, signal.SIGKILL)

        timer = threading.Timer(timeout_s, kill)
        timer.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        finally:
            timer.cancel()
        seconds = time.monotonic() - started
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        return Run(proc.returncode, seconds, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0, err.read().decode("utf-8", "replace"),
                   timed_out.is_set())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timeout", type=float, default=60.0, help="kill a run after this many seconds")
    parser.add_argument("--only", default=None, help="run only cases whose name contains this")
    parser.add_argument("--all", action="store_true", help="every hostile case, not only the bombs")
    args = parser.parse_args(argv)

    from hostile_common import build_all, builders

    folder = Path(tempfile.mkdtemp(prefix="graspaudit-bombs-"))
    marker = folder / "MARKER"
    cases = [c for c in build_all(folder / "corpus", marker) if c.bomb or args.all]
    if args.only:
        cases = [c for c in cases if args.only in c.name]
    env = {**os.environ, "GRASPAUDIT_LOAD_PLUGINS": "", "OMP_NUM_THREADS": "1"}
    env.pop("GRASPAUDIT_DEBUG", None)

    idle = min((run([sys.executable, "-c", "import graspaudit.cli"], env, args.timeout) for _ in range(3)),
               key=lambda r: r.peak_mb)
    print(f"builders: {', '.join(builders())}; {len(cases)} bomb cases; idle `import graspaudit.cli`: "
          f"{idle.peak_mb:.0f} MB, {idle.seconds:.1f} s wall, {idle.cpu_s:.1f} s CPU; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"{'case':<36} {'exit':>4} {'want':>4} {'seconds':>8} {'cpu s':>6} {'MB over idle':>12}  {'<10 s':<5} {'<1 GB':<5} "
          f"{'exit ok':<7}")
    failing = 0
    for case in cases:
        r = run([sys.executable, "-m", "graspaudit", *case.argv], {**env, **case.env}, args.timeout)
        over = max(0.0, r.peak_mb - idle.peak_mb)
        fast, small, code_ok = r.seconds < MAX_SECONDS and not r.timed_out, over < MAX_MB, r.exit_code == 3
        code_ok = code_ok and r.exit_code == case.exit_code
        ok = fast and small and code_ok and not marker.exists()
        failing += not ok
        yes = {True: "yes", False: "NO"}
        print(f"{case.name[:36]:<36} {r.exit_code:>4} {case.exit_code:>4} {r.seconds:>8.2f} {r.cpu_s:>6.2f} {over:>12.0f}  "
              f"{yes[fast]:<5} {yes[small]:<5} {yes[code_ok]:<7}" + ("" if ok else "  <-- " + (
                  "timed out" if r.timed_out else r.stderr.strip().splitlines()[-1][:100] if r.stderr.strip()
                  else "no stderr")))
    if marker.exists():
        print(f"MARKER {marker} exists: a bomb ran code")
    print(f"{len(cases) - failing} of {len(cases)} bombs end in < {MAX_SECONDS:g} s and < {MAX_MB:g} MB "
          "above idle with exit 3")
    return 1 if failing else 0


if __name__ == "__main__":
    sys.exit(main())
