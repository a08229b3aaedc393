"""Built-in reporters: the console tables, JSON, and the JUnit, SARIF and HTML writers of
:mod:`graspaudit.reporting` (docs/reports.md)."""

from __future__ import annotations

from typing import IO

from graspaudit.hookspecs import hookimpl
from graspaudit.reporting.console import write_console
from graspaudit.reporting.html import write_html
from graspaudit.reporting.junit import write_junit
from graspaudit.reporting.sarif import write_sarif
from graspaudit.results import Report, Reporter


def write_json(report: Report, stream: IO[str]) -> None:
    stream.write(report.to_json() + "\n")


CONSOLE = Reporter("console", "tables per check with each condition, then the verdict (a scenario's: its "
                   "policies side by side)", write_console)
JSON = Reporter("json", "the versioned JSON report (schema: graspaudit/schemas/report-v1.schema.json)", write_json)
JUNIT = Reporter("junit", "JUnit XML for CI test pages: a testsuite per check, a testcase per condition", write_junit)
SARIF = Reporter("sarif", "SARIF 2.1.0 for code-scanning pages: a result per condition that did not pass",
                 write_sarif)
HTML = Reporter("html", "one self-contained HTML page with every check's conditions, metrics and pictures",
                write_html)


@hookimpl
def register_reporters(register):
    register(CONSOLE)
    register(JSON)
    register(JUNIT)
    register(SARIF)
    register(HTML)
