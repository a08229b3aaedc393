"""JUnit XML, the flavour Jenkins, GitLab and GitHub test-report pages read.

One ``<testsuite>`` per check, one ``<testcase>`` per condition. A FAIL is a ``<failure>``,
an ERROR (a condition that could not be measured, a check that raised or judged nothing)
is an ``<error>``. A WARN is a passing testcase whose ``<system-out>`` says why: it was
measured and judged, and it does not fail the audit (exit code 0), so it is neither a
failure nor ``<skipped>`` (which would claim it did not run).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from typing import IO

from graspaudit.reporting import RAN_NAME, actual_text, run_problem
from graspaudit.results import CheckResult, Condition, Report, Status

#: characters XML 1.0 cannot carry at all, not even as character references
_NOT_XML = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")


def write_junit(report: Report, stream: IO[str]) -> None:
    """Write ``report`` as JUnit XML (ASCII, non-ASCII as character references)."""
    root = junit_tree(report)
    ET.indent(root)
    # us-ascii turns every non-ASCII character into a reference, so the file reads the
    # same whatever encoding the stream was opened with; ASCII is valid UTF-8.
    body = ET.tostring(root, encoding="us-ascii", xml_declaration=False).decode("ascii")
    stream.write('<?xml version="1.0" encoding="UTF-8"?>\n' + body + "\n")


def junit_tree(report: Report) -> ET.Element:
    """The ``<testsuites>`` element for ``report``."""
    properties = _report_properties(report)
    suites = [_suite(check, properties) for check in report.checks]
    root = ET.Element("testsuites", {"name": "graspaudit"})
    totals = {key: sum(int(s.get(key)) for s in suites) for key in ("tests", "failures", "errors", "skipped")}
    for key, value in totals.items():
        root.set(key, str(value))
    root.set("time", _seconds(sum(c.duration_s or 0.0 for c in report.checks)))
    root.extend(suites)
    return root


def _report_properties(report: Report) -> list[tuple[str, str]]:
    from graspaudit import __version__

    props = {"graspaudit.version": __version__, "graspaudit.command": report.command,
             "graspaudit.created": report.created, "graspaudit.verdict": report.verdict.value,
             "graspaudit.exit_code": str(int(report.exit_code))}
    if report.seed is not None:
        props["graspaudit.seed"] = str(report.seed)
    for name, value in sorted(report.inputs.items()):
        if isinstance(value, dict):
            for key in ("path", "sha256"):
                if value.get(key) is not None:
                    props[f"graspaudit.inputs.{name}.{key}"] = str(value[key])
    return sorted(props.items())


def _suite(check: CheckResult, report_properties: list[tuple[str, str]]) -> ET.Element:
    cases = [_condition_case(check, c) for c in check.conditions]
    problem = run_problem(check)
    if problem is not None:
        cases.append(_ran_case(check, problem))
    share = (check.duration_s or 0.0) / len(cases)  # conditions share one measurement
    for case in cases:
        case.set("time", _seconds(share))
    suite = ET.Element("testsuite", {
        "name": _safe(check.check),
        "tests": str(len(cases)),
        "failures": str(sum(c.find("failure") is not None for c in cases)),
        "errors": str(sum(c.find("error") is not None for c in cases)),
        "skipped": "0",
        "time": _seconds(check.duration_s or 0.0),
    })
    props = ET.SubElement(suite, "properties")
    own = [("graspaudit.check.version", check.version), ("graspaudit.check.status", check.status.value)]
    for name, value in sorted(report_properties + own):
        ET.SubElement(props, "property", {"name": _safe(name), "value": _safe(value)})
    suite.extend(cases)
    return suite


def _condition_case(check: CheckResult, condition: Condition) -> ET.Element:
    case = _case(check, condition.name)
    detail = (f"expected {condition.expected}, measured {actual_text(condition)}"
              f" ({'required' if condition.required else 'optional'})")
    if condition.message:
        detail += f": {condition.message}"
    if condition.status is Status.FAIL:
        _child(case, "failure", f"{condition.name}: {detail}", "FAIL", detail)
    elif condition.status is Status.ERROR:
        _child(case, "error", f"{condition.name}: {condition.message or 'could not be measured'}", "ERROR", detail)
    elif condition.status is Status.WARN:
        ET.SubElement(case, "system-out").text = _safe(f"WARN (does not fail the audit): {detail}")
    return case


def _ran_case(check: CheckResult, problem: str) -> ET.Element:
    case = _case(check, RAN_NAME)
    _child(case, "error", f"{check.check} could not run: {problem}", "ERROR", problem)
    return case


def _case(check: CheckResult, name: str) -> ET.Element:
    return ET.Element("testcase", {"classname": _safe(f"graspaudit.{check.check}"), "name": _safe(name)})


def _child(case: ET.Element, tag: str, message: str, kind: str, text: str) -> None:
    child = ET.SubElement(case, tag, {"message": _safe(message), "type": kind})
    child.text = _safe(text)


def _safe(text: str) -> str:
    """``text`` with the characters XML cannot hold shown as ``\\xNN`` instead."""
    return _NOT_XML.sub(lambda m: f"\\x{ord(m.group()):02x}", str(text))


def _seconds(value: float) -> str:
    return f"{value:.3f}"
