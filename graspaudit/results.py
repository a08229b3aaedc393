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
    #: the range (lowest, highest, both allowed) a policy's value of a limit must lie in, where
    #: the check knows it (a rate: 0 to 1); every value must be finite in any case
    limit_ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    #: seconds the gate lets the check run in its own process before it is an ERROR (the
    #: policy's ``[timeout_s]`` table overrides it)
    timeout_s: float = 600.0


@dataclass(frozen=True)
class Reporter:
    """A registered report writer: ``write(report, stream)``."""

    name: str
    description: str
    write: Callable[["Report", Any], None]
    plugin: str = "graspaudit"


def run_check(check: Check, context: dict[str, Any]) -> CheckResult:
    """Run a check in this process; a crash (any exception, ``SystemExit`` too) or anything but
    a well-formed result of its own name becomes an ERROR result, never a pass."""
    import time

    start = time.perf_counter()
    try:
        result = check.run(context)
    except BaseException as exc:  # noqa: BLE001 - even sys.exit() in a check is that check's ERROR
        result = error_result(check, raised_text(exc))
    problem = result_problem(result, check.name)
    if problem is not None:
        result = error_result(check, problem)
    result.duration_s = round(time.perf_counter() - start, 4)
    return result


def error_result(check: Check, error: str) -> CheckResult:
    """The ERROR result of ``check`` that could not run to a verdict, saying why."""
    return CheckResult(check.name, check.version, error=error, description=check.description)


def raised_text(exc: BaseException) -> str:
    """What a check raised, as an error message; a ``BaseException`` that is not an ``Exception``
    (``SystemExit``, ``KeyboardInterrupt``) says that it tried to stop graspaudit."""
    try:
        text = f"{type(exc).__name__}: {exc}"
    except BaseException:  # noqa: BLE001 - an exception whose text cannot be made says only its type
        text = f"{type(exc).__name__} (its message could not be read)"
    if not isinstance(exc, Exception):
        text += " (the check tried to stop graspaudit; a check that stops the audit has shown nothing)"
    return text


def result_problem(value: Any, name: str) -> str | None:
    """Why ``value`` is not a well-formed :class:`CheckResult` of the check named ``name``
    (None when it is). The types must be exactly ours: a subclass could report any status."""
    if type(value) is not CheckResult:
        return f"the check returned {_type_text(value)}, not a CheckResult"
    if value.check != name:
        return (f"the check returned a result named {value.check!r}, not {name!r}: a check reports only "
                "itself (a result under another check's name could stand in for that check)")
    if value.error is not None and not isinstance(value.error, str):
        return f"the check's result has an error that is {_type_text(value.error)}, not text"
    if not isinstance(value.conditions, list):
        return f"the check's conditions are {_type_text(value.conditions)}, not a list of Conditions"
    for i, condition in enumerate(value.conditions, 1):
        if type(condition) is not Condition:
            return f"the check's condition {i} is {_type_text(condition)}, not a Condition"
        if type(condition.status) is not Status:
            return (f"the check's condition {condition.name!r} has the status {condition.status!r}, "
                    "not a Status (PASS, WARN, FAIL or ERROR)")
        if not isinstance(condition.name, str) or not isinstance(condition.required, bool):
            return f"the check's condition {i} has a name that is not text or a required that is not true/false"
    for key in ("metrics", "evidence"):
        if not isinstance(getattr(value, key), dict):
            return f"the check's {key} are {_type_text(getattr(value, key))}, not a mapping"
    if not isinstance(value.pictures, list) or not all(type(p) is Picture for p in value.pictures):
        return "the check's pictures are not a list of Pictures"
    return None


def _type_text(value: Any) -> str:
    return "None" if value is None else f"a {type(value).__module__}.{type(value).__qualname__}"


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
