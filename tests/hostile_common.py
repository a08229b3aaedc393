"""The shape every hostile-corpus builder shares (tests/hostile_*.py).

Each builder module exposes ``build(out_dir: Path, marker: Path) -> list[HostileCase]``: it
writes its hostile files under ``out_dir`` (made by a script, never downloaded) and returns
one case per file with the graspaudit command line that must refuse it. A file that would
run code if it got its way creates ``marker``; the corpus test asserts the marker never
appears, that each case exits with its documented code, and that stderr is one line.
``bomb`` cases are resource-exhaustion files: benchmarks/bench_bombs.py times them and
measures their memory (under 10 s and 1 GB above the idle process, exit 3).
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path

TESTS = Path(__file__).resolve().parent


@dataclass(frozen=True)
class HostileCase:
    """One hostile input and what graspaudit must answer to it."""

    name: str  #: unique within its builder, e.g. "zip-bomb-data-pkl"
    argv: list[str]  #: graspaudit's arguments (without the program name), paths absolute
    exit_code: int  #: the documented exit code (3 bad input, 4 unsafe model, 5 incomplete)
    bomb: bool = False  #: a resource-exhaustion case, for benchmarks/bench_bombs.py
    says: str = ""  #: a fragment the one error line must contain (case-insensitive), if any
    env: dict[str, str] = field(default_factory=dict)  #: extra environment for the run


def builders() -> list[str]:
    """The names of the builder modules in tests/ (``hostile_<area>``)."""
    return sorted(m.name for m in pkgutil.iter_modules([str(TESTS)])
                  if m.name.startswith("hostile_") and m.name != "hostile_common")


def build_all(out_dir: Path, marker: Path) -> list[HostileCase]:
    """Every builder's cases, each builder writing into its own subfolder of ``out_dir``."""
    cases: list[HostileCase] = []
    for name in builders():
        module = importlib.import_module(name)
        folder = out_dir / name
        folder.mkdir(parents=True, exist_ok=True)
        cases.extend(module.build(folder, marker))
    return cases
