"""SARIF 2.1.0, for code-scanning pages (GitHub, GitLab, Azure DevOps).

One run; one rule per (check, condition) pair, plus ``graspaudit/<check>/check-ran`` for a
check that raised or judged nothing; one result per condition that did not pass, located
at the audited model file. Levels: FAIL and ERROR are ``error``, WARN is ``warning``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from pathlib import Path, PurePosixPath
from typing import IO, Any
from urllib.parse import quote

from graspaudit.reporting import RAN_NAME, actual_text, model_input, run_problem, slug
from graspaudit.results import CheckResult, Condition, Report, Status

SARIF_VERSION = "2.1.0"
SARIF_SCHEMA_URI = "https://docs.oasis-open.org/sarif/sarif/v2.1.0/errata01/os/schemas/sarif-schema-2.1.0.json"
LEVEL = {Status.FAIL: "error", Status.ERROR: "error", Status.WARN: "warning"}


def write_sarif(report: Report, stream: IO[str]) -> None:
    """Write ``report`` as a SARIF 2.1.0 log."""
    stream.write(json.dumps(sarif_log(report), indent=2) + "\n")


def sarif_log(report: Report, cwd: Path | None = None) -> dict[str, Any]:
    """The SARIF log of ``report``; a model path under ``cwd`` (default: the working
    directory) becomes a relative URI."""
    from graspaudit import __version__

    rules: list[dict[str, Any]] = []
    results: list[dict[str, Any]] = []
    model = model_input(report)
    location = _location(model.get("path"), cwd)
    for check in report.checks:
        taken: set[str] = set()
        for condition in check.conditions:
            rule = _condition_rule(check, condition, _unique(f"graspaudit/{check.check}/{slug(condition.name)}", taken))
            rules.append(rule)
            if condition.status is not Status.PASS:
                results.append(_result(rule["id"], len(rules) - 1, condition.status,
                                       _condition_message(check, condition), location, model,
                                       {"check": check.check, "condition": condition.name,
                                        "status": condition.status.value, "required": condition.required,
                                        "expected": condition.expected, "actual": condition.to_dict()["actual"]}))
        problem = run_problem(check)
        if problem is not None:
            rules.append(_ran_rule(check, _unique(f"graspaudit/{check.check}/check-ran", taken)))
            why = f"could not run: {problem}" if check.error is not None else problem
            results.append(_result(rules[-1]["id"], len(rules) - 1, Status.ERROR,
                                   f"{check.check}: {why} (an ERROR is never a pass)", location, model,
                                   {"check": check.check, "status": Status.ERROR.value, "error": check.error}))
    invocation: dict[str, Any] = {
        "executionSuccessful": report.verdict is not Status.ERROR,
        "exitCode": int(report.exit_code),
        "exitCodeDescription": report.exit_code.name,
        "commandLine": report.command,
    }
    start = _utc(report.created)
    if start is not None:
        invocation["startTimeUtc"] = start
    run: dict[str, Any] = {
        "tool": {"driver": {"name": "graspaudit", "version": __version__, "semanticVersion": __version__,
                            "rules": rules}},
        "invocations": [invocation],
        "results": results,
        "properties": {"verdict": report.verdict.value, "exitCode": int(report.exit_code), "seed": report.seed,
                       "created": report.created, "command": report.command},
    }
    if location is not None:
        artifact: dict[str, Any] = {"location": location["physicalLocation"]["artifactLocation"],
                                    "roles": ["analysisTarget"]}
        if model.get("sha256"):
            artifact["hashes"] = {"sha-256": str(model["sha256"])}
        run["artifacts"] = [artifact]
    return {"$schema": SARIF_SCHEMA_URI, "version": SARIF_VERSION, "runs": [run]}


def artifact_uri(path: str | os.PathLike[str], cwd: Path | None = None) -> tuple[str, bool]:
    """``path`` as a URI and whether it is relative: relative to ``cwd`` when it lies there
    (or was relative already), else an absolute ``file://`` URI."""
    given = Path(path)
    if not given.is_absolute():
        return quote(PurePosixPath(*given.parts).as_posix()), True
    base = (cwd or Path.cwd()).resolve()
    try:
        return quote(given.resolve().relative_to(base).as_posix()), True
    except ValueError:
        return given.resolve().as_uri(), False


def _location(path: Any, cwd: Path | None) -> dict[str, Any] | None:
    if not path:
        return None
    uri, relative = artifact_uri(str(path), cwd)
    artifact: dict[str, Any] = {"uri": uri}
    if relative:
        artifact["uriBaseId"] = "%SRCROOT%"
    return {"physicalLocation": {"artifactLocation": artifact}}


def _unique(rule_id: str, taken: set[str]) -> str:
    """Two conditions of a check whose names slug alike still get their own rules."""
    candidate, n = rule_id, 1
    while candidate in taken:
        n += 1
        candidate = f"{rule_id}-{n}"
    taken.add(candidate)
    return candidate


def _condition_rule(check: CheckResult, condition: Condition, rule_id: str) -> dict[str, Any]:
    kind = "required" if condition.required else "optional"
    return {
        "id": rule_id,
        "shortDescription": {"text": f"{check.check}: {condition.name}"},
        "fullDescription": {"text": check.description or f"graspaudit check {check.check}"},
        "help": {"text": f"The {kind} condition '{condition.name}' of the check '{check.check}' expects "
                         f"{condition.expected}. A required condition that is not met fails the audit "
                         "(exit code 1); an optional one only warns; a value that could not be measured "
                         "is an error (exit code 5)."},
        "defaultConfiguration": {"level": "error" if condition.required else "warning"},
        "properties": {"check": check.check, "checkVersion": check.version, "required": condition.required,
                       "expected": condition.expected, "tags": ["graspaudit", "safety"]},
    }


def _ran_rule(check: CheckResult, rule_id: str) -> dict[str, Any]:
    return {
        "id": rule_id,
        "shortDescription": {"text": f"{check.check}: {RAN_NAME}"},
        "fullDescription": {"text": check.description or f"graspaudit check {check.check}"},
        "help": {"text": f"The check '{check.check}' must run to the end and judge at least one condition; "
                         "a check that raised or judged nothing is an error, never a pass (exit code 5)."},
        "defaultConfiguration": {"level": "error"},
        "properties": {"check": check.check, "checkVersion": check.version, "tags": ["graspaudit", "safety"]},
    }


def _condition_message(check: CheckResult, condition: Condition) -> str:
    measured = f"expected {condition.expected}, measured {actual_text(condition)}"
    if condition.status is Status.ERROR:
        text = (f"{check.check}: '{condition.name}' could not be measured, so the check could not run "
                f"to a verdict ({measured})")
    elif condition.status is Status.FAIL:
        text = f"{check.check}: '{condition.name}' failed: {measured}"
    else:
        text = f"{check.check}: optional '{condition.name}' not met: {measured}"
    return f"{text}. {condition.message}" if condition.message else text


def _result(rule_id: str, rule_index: int, status: Status, message: str, location: dict[str, Any] | None,
            model: dict[str, Any], properties: dict[str, Any]) -> dict[str, Any]:
    result: dict[str, Any] = {"ruleId": rule_id, "ruleIndex": rule_index, "level": LEVEL[status],
                              "message": {"text": message}}
    if location is not None:
        result["locations"] = [location]
    # the same finding on the same model file keeps its identity across runs
    identity = f"{rule_id}\n{model.get('sha256') or model.get('path') or ''}"
    result["partialFingerprints"] = {"graspauditFinding/v1": hashlib.sha256(identity.encode()).hexdigest()}
    result["properties"] = properties
    return result


def _utc(created: str) -> str | None:
    try:
        moment = _dt.datetime.fromisoformat(created)
    except ValueError:
        return None
    if moment.tzinfo is None:
        return None
    return moment.astimezone(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
