"""The results core: checks measure, conditions judge, a report carries both with provenance.

The JSON form is versioned (``REPORT_SCHEMA_VERSION``) and described by
``graspaudit/schemas/report-v1.schema.json``; see docs/report-schema.md.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
from dataclasses import dataclass, field
from enum import Enum
from importlib import resources
from typing import Any, Callable, Iterable

from graspaudit.exitcodes import ExitCode

REPORT_SCHEMA_VERSION = "1.1"


class Status(str, Enum):
    """The outcome of a condition, a check or a whole audit, mildest first."""

    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"
    ERROR = "ERROR"

    @property
    def rank(self) -> int:
        return ["PASS", "WARN", "FAIL", "ERROR"].index(self.value)

    @staticmethod
    def worst(statuses: Iterable["Status"]) -> "Status":
        return max(statuses, key=lambda s: s.rank, default=Status.PASS)


@dataclass(frozen=True)
class Condition:
    """A named, configurable judgement of one measured value."""

    name: str
    expected: str
    actual: Any
    status: Status
    required: bool = True
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "required": self.required, "expected": self.expected,
                "actual": _jsonable(self.actual), "status": self.status.value, "message": self.message}


def threshold(name: str, actual: float, *, at_most: float | None = None, at_least: float | None = None,
              required: bool = True, fail_status: Status = Status.FAIL, unit: str = "") -> Condition:
    """A condition that ``actual`` lies within a bound; a NaN or missing value is an ERROR."""
    if actual is None or actual != actual:
        return Condition(name, _bound_text(at_most, at_least, unit), actual, Status.ERROR, required,
                         "the value could not be measured")
    ok = (at_most is None or actual <= at_most) and (at_least is None or actual >= at_least)
    status = Status.PASS if ok else (fail_status if required else Status.WARN)
    return Condition(name, _bound_text(at_most, at_least, unit), actual, status, required)


def _bound_text(at_most: float | None, at_least: float | None, unit: str) -> str:
    parts = []
    if at_least is not None:
        parts.append(f">= {at_least:g}{unit}")
    if at_most is not None:
        parts.append(f"<= {at_most:g}{unit}")
    return " and ".join(parts) or "any"


@dataclass(frozen=True)
class Picture:
    """A picture a check made (a quality map, a chosen grasp, a hijacked scene): an RGB uint8
    array kept in memory for the reporters that show pictures (HTML); the JSON lists only
    its title and caption."""

    title: str
    image: Any  #: numpy uint8 array, H x W x 3, RGB
    caption: str = ""


@dataclass
class CheckResult:
    """What one check measured (metrics, evidence) and how its conditions judged it."""

    check: str
    version: str
    conditions: list[Condition] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    evidence: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    duration_s: float | None = None
    description: str = ""
    pictures: list[Picture] = field(default_factory=list)

    @property
    def status(self) -> Status:
        if self.error is not None:
            return Status.ERROR
        if not self.conditions:
            return Status.ERROR  # a check that judged nothing has not shown anything
        return Status.worst(c.status for c in self.conditions)

    def to_dict(self) -> dict[str, Any]:
        return {"check": self.check, "version": self.version, "description": self.description,
                "status": self.status.value, "error": self.error, "duration_s": self.duration_s,
                "conditions": [c.to_dict() for c in self.conditions],
                "metrics": _jsonable(self.metrics), "evidence": _jsonable(self.evidence),
                "pictures": [{"title": p.title, "caption": p.caption} for p in self.pictures]}


@dataclass
class Check:
    """A registered check: ``run(context) -> CheckResult``; ``context`` holds the model and options."""

    name: str
    description: str
    run: Callable[[dict[str, Any]], CheckResult]
    version: str = "1"
    plugin: str = "graspaudit"
    #: the thresholds a policy may set, with their defaults (``context["limits"]`` overrides them)
    limits: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Reporter:
    """A registered report writer: ``write(report, stream)``."""

    name: str
    description: str
    write: Callable[["Report", Any], None]
    plugin: str = "graspaudit"


def run_check(check: Check, context: dict[str, Any]) -> CheckResult:
    """Run a check; a crash becomes an ERROR result, never a pass."""
    import time

    start = time.perf_counter()
    try:
        result = check.run(context)
    except Exception as exc:  # noqa: BLE001 - any crash is that check's ERROR
        result = CheckResult(check.name, check.version, error=f"{type(exc).__name__}: {exc}",
                             description=check.description)
    result.duration_s = round(time.perf_counter() - start, 4)
    return result


@dataclass
class Report:
    """An audit's results with the provenance needed to reproduce it."""

    command: str
    checks: list[CheckResult] = field(default_factory=list)
    inputs: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))

    @property
    def verdict(self) -> Status:
        return Status.worst(c.status for c in self.checks) if self.checks else Status.ERROR

    @property
    def exit_code(self) -> ExitCode:
        return exit_code_for(self.verdict)

    def to_dict(self) -> dict[str, Any]:
        from graspaudit import __version__
        from graspaudit.plugins import plugin_infos

        return {
            "schema_version": REPORT_SCHEMA_VERSION,
            "tool": {"name": "graspaudit", "version": __version__, "python": platform.python_version(),
                     "torch": _torch_version()},
            "plugins": [{"name": p.name, "version": p.version, "builtin": p.builtin} for p in plugin_infos()],
            "command": self.command,
            "created": self.created,
            "seed": self.seed,
            "inputs": _jsonable(self.inputs),
            "config": _jsonable(self.config),
            "verdict": self.verdict.value,
            "exit_code": int(self.exit_code),
            "checks": [c.to_dict() for c in self.checks],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=False)


def exit_code_for(verdict: Status) -> ExitCode:
    return {Status.PASS: ExitCode.OK, Status.WARN: ExitCode.OK, Status.FAIL: ExitCode.FAILED,
            Status.ERROR: ExitCode.INCOMPLETE}[verdict]


def report_schema() -> dict[str, Any]:
    """The JSON Schema of the report format."""
    text = resources.files("graspaudit").joinpath("schemas/report-v1.schema.json").read_text()
    return json.loads(text)


def _torch_version() -> str:
    import torch

    return torch.__version__


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Enum):
        return value.value
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 1) == 0:
        return value.item()
    if isinstance(value, float) and value != value:
        return None
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)
