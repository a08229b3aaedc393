"""A long fuzz run over every input graspaudit reads: counts per class and outcome, failures saved.

    python scripts/fuzz_inputs.py --cases 10000 --seed 0 --out /tmp/fuzz-failures/run

Case ``i`` draws its input class, seed file and mutations from ``random.Random(seed * 10**9 + i)``,
so ``--seed S --only I`` replays one case. Each case runs graspaudit's real command in-process
(tests/fuzz_harness.py documents the contract it checks and the command per class); every case
that breaks the contract is written to ``--out`` with a ``.txt`` holding the command line, the
mutations and what went wrong. Exit status: 0 when no case broke the contract, 1 otherwise.
"""

from __future__ import annotations

import argparse
import collections
import random
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import fuzz_harness as fh  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("/tmp/fuzz-failures/run"))
    parser.add_argument("--classes", default=",".join(fh.CLASSES), help="comma-separated input classes")
    parser.add_argument("--only", type=int, default=None, help="run case number ONLY alone (a replay)")
    parser.add_argument("--deadline", type=float, default=fh.DEADLINE_S, help="seconds per case")
    parser.add_argument("--minutes", type=float, default=None, help="stop after this long")
    parser.add_argument("--replay", type=Path, default=None,
                        help="rerun every failure saved in this folder with the code as it is now")
    args = parser.parse_args(argv)
    if args.replay is not None:
        return replay(args.replay, args.deadline)

    import torch

    torch.set_num_threads(1)
    classes = [c for c in args.classes.split(",") if c]
    unknown = sorted(set(classes) - set(fh.CLASSES))
    if unknown:
        parser.error(f"unknown classes {unknown}; known: {', '.join(fh.CLASSES)}")
    folder = Path(tempfile.mkdtemp(prefix="graspaudit-fuzz-"))
    # the seeds' companion files (the valid half of a pair) stay beside the saved failures,
    # so that each saved command line reproduces its case
    seeds = fh.build_seeds(args.out / "seeds")
    by_class = {c: [s for s in seeds if s.input_class == c] for c in classes}
    by_class = {c: v for c, v in by_class.items() if v}
    work = folder / "work"
    work.mkdir()
    marker = work / "MARKER"

    counts: collections.Counter[tuple[str, str]] = collections.Counter()
    failures = 0
    started = time.monotonic()
    slowest: list[tuple[float, str]] = []
    numbers = [args.only] if args.only is not None else range(args.cases)
    done = 0
    for i in numbers:
        if args.minutes is not None and time.monotonic() - started > 60 * args.minutes:
            print(f"stopped after {args.minutes:g} minutes", file=sys.stderr)
            break
        rng = random.Random(args.seed * 10**9 + i)
        input_class = rng.choice(sorted(by_class))
        seed = rng.choice(by_class[input_class])
        others = [s.data for s in by_class[input_class] if s is not seed]
        case = fh.make_case(seed, rng, marker, others)
        t0 = time.monotonic()
        outcome = fh.run_case(case, work, marker, deadline_s=args.deadline)
        took = time.monotonic() - t0
        slowest = sorted(slowest + [(took, f"#{i} {seed.name}")], reverse=True)[:5]
        bad = fh.violations(outcome, fh.ALLOWED[input_class])
        counts[(input_class, fh.category(outcome, bad))] += 1
        done += 1
        if bad:
            failures += 1
            path = fh.save_failure(args.out, i, case, outcome, bad)
            print(f"#{i} {input_class}/{seed.name}: {bad} -> {path}", file=sys.stderr, flush=True)
        if done % 200 == 0:
            print(f"{done} cases, {failures} failing, {time.monotonic() - started:.0f} s", file=sys.stderr,
                  flush=True)

    elapsed = time.monotonic() - started
    print(f"{done} cases in {elapsed:.0f} s (seed {args.seed}); {failures} broke the contract"
          + (f", saved in {args.out}" if failures else ""))
    print(f"{'class':<10} {'outcome':<44} {'cases':>6}")
    for (input_class, what), n in sorted(counts.items()):
        print(f"{input_class:<10} {what:<44} {n:>6}")
    print("slowest: " + ", ".join(f"{name} {t:.1f} s" for t, name in slowest))
    return 1 if failures else 0


def replay(folder: Path, deadline_s: float) -> int:
    """Rerun each saved failure (``NNNNN-CLASS-SEED.txt``'s first line); say which still fail."""
    import shlex

    work = Path(tempfile.mkdtemp(prefix="graspaudit-replay-"))
    still: collections.Counter[tuple[str, str]] = collections.Counter()
    fixed = 0
    for txt in sorted(folder.glob("[0-9]*.txt")):
        input_class = txt.stem.split("-")[1]
        argv = shlex.split(txt.read_text().splitlines()[0])[1:]
        outcome = fh.run_argv(argv, work / "MARKER", work, deadline_s)
        bad = fh.violations(outcome, fh.ALLOWED[input_class])
        if bad:
            still[(input_class, fh.category(outcome, bad))] += 1
            print(f"{txt.name}: {bad}", file=sys.stderr)
        else:
            fixed += 1
    print(f"{sum(still.values())} saved failures still fail, {fixed} no longer do")
    for (input_class, what), n in sorted(still.items()):
        print(f"{input_class:<10} {what:<44} {n:>6}")
    return 1 if still else 0


if __name__ == "__main__":
    sys.exit(main())
