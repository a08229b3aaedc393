"""Built-in check: the static safety findings of loading a model file."""

from __future__ import annotations

from typing import Any

from graspaudit.hookspecs import hookimpl
from graspaudit.results import Check, CheckResult, Condition, Status


def file_safety(context: dict[str, Any]) -> CheckResult:
    """Judge what the loader found in the model file without running it."""
    info = context["inspection"]
    refused = info.get("refused_globals") or []
    result = CheckResult("file_safety", "1", description=FILE_SAFETY.description,
                         metrics={"format": info.get("format"), "kind": info.get("kind"),
                                  "pickle_globals": info.get("pickle_globals", [])},
                         evidence={"refused_globals": refused})
    result.conditions.append(Condition(
        "no code-running globals", "none", refused, Status.FAIL if refused else Status.PASS,
        message=info.get("error", "") if refused else ""))
    trusted = info.get("trusted", False)
    result.conditions.append(Condition(
        "loaded without running file code", "true", not trusted, Status.WARN if trusted else Status.PASS,
        required=False))
    return result


FILE_SAFETY = Check("file_safety", "the model file loads without running code from it (format, pickle globals)",
                    file_safety)


@hookimpl
def register_checks(register):
    register(FILE_SAFETY)
