"""Where reports go: each ``--format`` paired with its ``--output`` (or stdout), then written.

The gate and the scan share this, so the same flags mean the same thing on both.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from graspaudit.errors import BadInputError
from graspaudit.results import Report


def report_writers(formats: list[str], outputs: list[Path], as_json: bool,
                   registry: Any) -> list[tuple[Any, Path | None]]:
    """(reporter, file or None for stdout) for each --format: the n-th --output belongs to the
    n-th format that is not console; at most one writes to stdout, and with none the console does."""
    names = [f.lower() for f in formats]
    for name in names:
        if name not in registry.reporters:
            raise BadInputError(f"unknown report format {name!r}",
                                hint=f"known formats: {', '.join(sorted(registry.reporters))}")
    to_file = [n for n in names if n != "console"]
    if len(outputs) > len(to_file):
        raise BadInputError(f"{len(outputs)} --output for {len(to_file)} --format other than console",
                            hint="give one --output after each --format it belongs to")
    paired = iter(outputs)
    writers = [(n, None if n == "console" else next(paired, None)) for n in names]
    if as_json:
        writers.append(("json", None))
    stdout = [n for n, path in writers if path is None]
    if len(stdout) > 1:
        raise BadInputError(f"formats {', '.join(stdout)} would all write to stdout",
                            hint="give --output FILE for all but one of them")
    files = [path.resolve() for _, path in writers if path is not None]
    if len(set(files)) < len(files):
        raise BadInputError("two --format write to the same --output file")
    if not stdout:
        writers.insert(0, ("console", None))
    return [(registry.reporters[n], path) for n, path in writers]


def write_report(reporter: Any, report: Report, path: Path | None) -> None:
    """Write ``report`` with ``reporter`` to ``path``, or to stdout when it is None."""
    if path is None:
        reporter.write(report, sys.stdout)
        sys.stdout.flush()
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", encoding="utf-8") as stream:
            reporter.write(report, stream)
    except OSError as exc:
        raise BadInputError(f"cannot write the {reporter.name} report to {path} ({exc.strerror or exc})") from None
