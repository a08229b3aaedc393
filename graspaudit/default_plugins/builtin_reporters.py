"""Built-in reporters: the console (rich), JSON, and the JUnit, SARIF and HTML writers of
:mod:`graspaudit.reporting` (docs/reports.md)."""

from __future__ import annotations

from typing import IO, Any

from rich.console import Console
from rich.table import Table

from graspaudit.hookspecs import hookimpl
from graspaudit.reporting.html import write_html
from graspaudit.reporting.junit import write_junit
from graspaudit.reporting.sarif import write_sarif
from graspaudit.results import Report, Reporter, Status

STYLE = {Status.PASS: "green", Status.WARN: "yellow", Status.FAIL: "bold red", Status.ERROR: "bold magenta"}


def write_console(report: Report, stream: IO[str]) -> None:
    console = Console(file=stream, highlight=False, soft_wrap=True)
    for check in report.checks:
        table = Table(title=f"{check.check}: {check.description}", title_justify="left")
        for col in ("condition", "required", "actual", "expected", "result"):
            table.add_column(col)
        for c in check.conditions:
            table.add_row(c.name, "yes" if c.required else "no", _short(c.actual), c.expected,
                          f"[{STYLE[c.status]}]{c.status.value}[/]")
        if check.error:
            table.add_row("(check did not run)", "yes", check.error, "-", f"[{STYLE[Status.ERROR]}]ERROR[/]")
        console.print(table)
    verdict = report.verdict
    console.print(f"verdict: [{STYLE[verdict]}]{verdict.value}[/] (exit code {int(report.exit_code)})")


def write_json(report: Report, stream: IO[str]) -> None:
    stream.write(report.to_json() + "\n")


def _short(value: Any) -> str:
    text = ", ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."


CONSOLE = Reporter("console", "tables per check with each condition, then the verdict", write_console)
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
