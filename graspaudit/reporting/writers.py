"""Where reports go: each ``--format`` paired with its ``--output`` (or stdout), then written.

Every audit command (``scan``, ``gate``, ``scenario run``, ``redteam inject``) shares this, so
the same flags mean the same thing on all of them, and a plugin's reporter works on each.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Sequence

from graspaudit.errors import BadInputError, GraspauditError, PluginError
from graspaudit.results import Report


def report_writers(formats: list[str], outputs: list[Path], as_json: bool, registry: Any,
                   also: Sequence[tuple[str, Path]] = ()) -> list[tuple[Any, Path | None]]:
    """(reporter, file or None for stdout) for each --format: the n-th --output belongs to the
    n-th format that is not console; at most one writes to stdout, and with none the console does.
    ``also``: (format, file) pairs another option asked for (the deprecated ``--report FILE``
    of ``scenario run`` and ``redteam inject`` is ``("json", FILE)``)."""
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
    writers += [(n, Path(path)) for n, path in also]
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


def write_reports(writers: list[tuple[Any, Path | None]], report: Report) -> None:
    """Write ``report`` with every (reporter, file or None) of :func:`report_writers`. A reporter
    that fails does not keep the others from writing; the first failure is raised after them."""
    failure: GraspauditError | None = None
    for reporter, path in writers:
        try:
            write_report(reporter, report, path)
        except GraspauditError as exc:
            failure = failure or exc
    if failure is not None:
        raise failure


def write_report(reporter: Any, report: Report, path: Path | None) -> None:
    """Write ``report`` with ``reporter`` to ``path``, or to stdout when it is None. A plugin's
    reporter that raises is a plugin error (exit 6), naming the plugin."""
    try:
        if path is None:
            reporter.write(report, sys.stdout)
            sys.stdout.flush()
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", encoding="utf-8") as stream:
            reporter.write(report, stream)
    except OSError as exc:
        if path is None:
            raise
        raise BadInputError(f"cannot write the {reporter.name} report to {path} ({exc.strerror or exc})") from None
    except Exception as exc:
        plugin = str(getattr(reporter, "plugin", "graspaudit"))
        if plugin == "graspaudit" or plugin.startswith("graspaudit."):
            raise  # a built-in reporter's failure is graspaudit's bug (exit 70)
        raise PluginError(f"the {reporter.name} reporter of plugin {plugin} failed ({type(exc).__name__}: {exc})",
                          hint="fix or remove the plugin, or pick another --format") from None
