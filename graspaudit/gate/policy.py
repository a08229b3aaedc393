"""The gate's policy: which checks a model release must pass, with which limits and waivers.

A policy comes from ``--policy FILE``, else ``./graspaudit.toml``, else ``[tool.graspaudit]``
in ``./pyproject.toml``, else the built-in defaults; command-line flags override it. Every
key is checked: an unknown one is an error, never silently ignored. See docs/ci-gate.md.
"""

from __future__ import annotations

import datetime as _dt
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from graspaudit.errors import BadInputError, shown
from graspaudit.exitcodes import ExitCode
from graspaudit.results import CheckResult, Condition, Report, Status, exit_code_for

POLICY_FILE = "graspaudit.toml"
DEFAULT_CHECKS = ("file_safety", "backdoor_scan")
BUDGETS = ("quick", "standard", "thorough")
FAIL_ON = ("fail", "warn")
KEYS = ("checks", "optional_checks", "scenarios", "fail_on", "warn_only", "seed", "budget", "data",
        "calibration", "limits", "waivers", "max_waiver_days", "timeout_s")
#: how far ahead a waiver may expire unless the policy's ``max_waiver_days`` says otherwise
MAX_WAIVER_DAYS = 365
#: the most ``max_waiver_days`` may be: ten years is a permanent waiver by another name
WAIVER_DAYS_CEILING = 3650
#: seeds are 32-bit: every random generator a check may use takes them
SEED_CEILING = 2**32 - 1
#: the largest magnitude of a limit a policy may set: beyond it a threshold judges nothing
LIMIT_CEILING = 1e6
#: the longest ``[timeout_s]`` a check or scenario may get (a day)
TIMEOUT_CEILING_S = 86400.0
WAIVER_KEYS = ("check", "condition", "reason", "expires")


@dataclass(frozen=True)
class Waiver:
    """A time-boxed, reasoned exception: the check's (or one condition's) FAIL/WARN becomes WARN."""

    check: str
    reason: str
    expires: _dt.date
    condition: str | None = None  #: None: every condition of the check

    def covers(self, check: str, condition: str) -> bool:
        return self.check == check and (self.condition is None or self.condition == condition)

    def to_dict(self) -> dict[str, Any]:
        return {"check": self.check, "condition": self.condition, "reason": self.reason,
                "expires": self.expires.isoformat()}


@dataclass(frozen=True)
class Policy:
    """What a gate requires; ``source`` says where it was read from."""

    checks: tuple[str, ...] = DEFAULT_CHECKS
    optional_checks: tuple[str, ...] = ()
    scenarios: tuple[str, ...] = ()
    fail_on: str = "fail"
    warn_only: bool = False
    seed: int = 0
    budget: str = "standard"
    data: Path | str | None = None  #: a path, or a scene source's name or NAME:PATH
    #: the backdoor scan's calibration file (``graspaudit scan calibrate``; None: the bundled one)
    calibration: Path | None = None
    limits: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    waivers: tuple[Waiver, ...] = ()
    max_waiver_days: int = MAX_WAIVER_DAYS
    #: seconds a check (by name) or a scenario (``scenario:NAME``) may run; the rest keep their defaults
    timeouts: Mapping[str, float] = field(default_factory=dict)
    source: str = "built-in defaults"
    overridden: tuple[str, ...] = ()  #: keys a command-line flag set

    def with_flags(self, **flags: Any) -> "Policy":
        """This policy with every flag that was given (not None) in place of the file's value."""
        given = {k: v for k, v in flags.items() if v is not None}
        where = "the command line"
        checked = {"seed": _seed(given["seed"], "--seed", where)} if "seed" in given else {}
        for key, choices in (("budget", BUDGETS), ("fail_on", FAIL_ON)):
            if key in given:
                checked[key] = _choice(given[key], choices, "--" + key.replace("_", "-"), where)
        if "warn_only" in given:
            checked["warn_only"] = bool(given["warn_only"])
        if "data" in given:
            checked["data"] = _source(str(given["data"]), None, "--data", where)
        if "calibration" in given:
            checked["calibration"] = _calibration(str(given["calibration"]), None, "--calibration", where)
        return replace(self, **checked, overridden=tuple(sorted(set(self.overridden) | set(checked))))

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "checks": list(self.checks), "optional_checks": list(self.optional_checks),
                "scenarios": list(self.scenarios), "fail_on": self.fail_on, "warn_only": self.warn_only,
                "seed": self.seed, "budget": self.budget, "data": str(self.data) if self.data else None,
                "calibration": str(self.calibration) if self.calibration else None,
                "limits": {c: dict(v) for c, v in sorted(self.limits.items())},
                "waivers": [w.to_dict() for w in self.waivers], "max_waiver_days": self.max_waiver_days,
                "timeout_s": dict(sorted(self.timeouts.items())), "overridden_by_flags": list(self.overridden)}


def load_policy(path: Path | None, cwd: Path, registry: Any = None, today: _dt.date | None = None) -> Policy:
    """The policy from ``path``, else ``cwd/graspaudit.toml``, else ``cwd/pyproject.toml``'s
    ``[tool.graspaudit]``, else the defaults; ``[limits.*]`` keys are checked against the
    installed checks' ``Check.limits``, waivers against ``today``'s horizon."""
    today = today or _dt.date.today()
    if path is not None:
        if not Path(path).is_file():
            raise BadInputError(f"policy file {path} does not exist", hint="check the --policy path")
        found = _read_toml(Path(path))
        if Path(path).name == "pyproject.toml":
            table = _tool_table(found, Path(path))
            if table is None:
                raise BadInputError(f"{path} has no [tool.graspaudit] table",
                                    hint="add one, or give a graspaudit.toml with the keys at the top level")
            return _build(table, Path(path), "tool.graspaudit.", registry, today)
        return _build(found, Path(path), "", registry, today)
    if (cwd / POLICY_FILE).is_file():
        return _build(_read_toml(cwd / POLICY_FILE), cwd / POLICY_FILE, "", registry, today)
    if (cwd / "pyproject.toml").is_file():
        table = _tool_table(_read_toml(cwd / "pyproject.toml"), cwd / "pyproject.toml")
        if table is not None:
            return _build(table, cwd / "pyproject.toml", "tool.graspaudit.", registry, today)
    return Policy()


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise BadInputError(f"{path} is not valid TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"policy file {path} could not be read ({type(exc).__name__}: {exc})") from None


def _tool_table(document: dict[str, Any], path: Path) -> dict[str, Any] | None:
    tool = document.get("tool", {})
    table = tool.get("graspaudit") if isinstance(tool, dict) else None
    if table is not None and not isinstance(table, dict):
        raise BadInputError(f"{path}: tool.graspaudit must be a table ([tool.graspaudit])")
    return table


def _build(table: dict[str, Any], path: Path, prefix: str, registry: Any, today: _dt.date) -> Policy:
    where = str(path)
    _known(table, KEYS, prefix, where)
    values: dict[str, Any] = {}
    for key in ("checks", "optional_checks", "scenarios"):
        if key in table:
            values[key] = _names(table[key], prefix + key, where)
    checks = values.get("checks", DEFAULT_CHECKS)
    if not checks:
        raise BadInputError(f"{where}: {prefix}checks is empty",
                            hint="a gate must require at least one check, e.g. checks = [\"file_safety\"]")
    both = sorted(set(checks) & set(values.get("optional_checks", ())))
    if both:
        raise BadInputError(f"{where}: {', '.join(both)} is in both {prefix}checks and {prefix}optional_checks",
                            hint="a check is either required or optional")
    for key, choices in (("fail_on", FAIL_ON), ("budget", BUDGETS)):
        if key in table:
            values[key] = _choice(table[key], choices, prefix + key, where)
    if "warn_only" in table:
        if not isinstance(table["warn_only"], bool):
            raise BadInputError(f"{where}: {prefix}warn_only must be true or false, not {table['warn_only']!r}")
        values["warn_only"] = table["warn_only"]
    if "seed" in table:
        values["seed"] = _seed(table["seed"], prefix + "seed", where)
    if "data" in table:
        if not isinstance(table["data"], str) or not table["data"]:
            raise BadInputError(f"{where}: {prefix}data must be a path (a string), not {table['data']!r}")
        values["data"] = _source(table["data"], path.parent, prefix + "data", where)
    if "calibration" in table:
        if not isinstance(table["calibration"], str) or not table["calibration"]:
            raise BadInputError(f"{where}: {prefix}calibration must be a path (a string), "
                                f"not {table['calibration']!r}")
        values["calibration"] = _calibration(table["calibration"], path.parent, prefix + "calibration", where)
    run = set(checks) | set(values.get("optional_checks", ()))
    if "limits" in table:
        values["limits"] = _limits(table["limits"], run, prefix + "limits", where, registry)
    if "max_waiver_days" in table:
        values["max_waiver_days"] = _integer(table["max_waiver_days"], prefix + "max_waiver_days", where)
        if not 1 <= values["max_waiver_days"] <= WAIVER_DAYS_CEILING:
            raise BadInputError(f"{where}: {prefix}max_waiver_days is {values['max_waiver_days']}",
                                hint=f"give a number of days from 1 to {WAIVER_DAYS_CEILING}")
    if "waivers" in table:
        values["waivers"] = _waivers(table["waivers"], run, prefix + "waivers", where, today,
                                     values.get("max_waiver_days", MAX_WAIVER_DAYS), prefix)
    if "timeout_s" in table:
        scenarios = {f"scenario:{name}" for name in values.get("scenarios", ())}
        values["timeouts"] = _timeouts(table["timeout_s"], run | scenarios, prefix + "timeout_s", where)
    return Policy(**values, source=f"{where} [tool.graspaudit]" if prefix else where)


def _known(table: dict[str, Any], known: tuple[str, ...] | list[str], prefix: str, where: str,
           none_known: str = "") -> None:
    for key in table:
        if key not in known:
            hint = f"known keys: {', '.join(sorted(known))}" if known else none_known
            raise BadInputError(f"{where}: unknown key {prefix}{key}", hint=hint)


def _names(value: Any, key: str, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v.strip() for v in value):
        raise BadInputError(f"{where}: {key} must be a list of names, not {value!r}",
                            hint=f'e.g. {key.rsplit(".", 1)[-1]} = ["file_safety"]')
    names = tuple(v.strip().lower() for v in value)
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise BadInputError(f"{where}: {key} names {', '.join(repeated)} more than once")
    return names


def _choice(value: Any, choices: tuple[str, ...], key: str, where: str) -> str:
    if value not in choices:
        raise BadInputError(f"{where}: {key} is {value!r}", hint=f"use one of: {', '.join(choices)}")
    return value


def _integer(value: Any, key: str, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadInputError(f"{where}: {key} must be an integer, not {value!r}")
    return value


def _seed(value: Any, key: str, where: str) -> int:
    seed = _integer(value, key, where)
    if not 0 <= seed <= SEED_CEILING:
        raise BadInputError(f"{where}: {key} is {seed}", hint=f"a seed is a whole number from 0 to {SEED_CEILING}")
    return seed


def _number(value: Any, key: str, where: str) -> float:
    """A finite number: inf or nan as a threshold would let anything through (or nothing)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BadInputError(f"{where}: {key} must be a number, not {value!r}")
    if not math.isfinite(value):
        raise BadInputError(f"{where}: {key} is {value!r}, not a finite number",
                            hint="a threshold of inf or nan judges nothing; give the value it should be")
    return value


def _source(text: str, base: Path | None, key: str, where: str) -> Path | str:
    """The reference scenes a policy names: an existing file or folder (relative to the policy's
    folder), else any scene source ``graspaudit scan --data`` reads (``NAME:PATH``, a source's
    name, a bundled spec), checked now so that a misspelt one fails before any check runs."""
    from graspaudit.scenes import path_exists, resolve_source

    path = Path(text) if base is None else base / text
    if path_exists(path):
        return path
    try:
        resolve_source(text, where=key)
    except BadInputError:
        raise BadInputError(f"{where}: {key} {shown(str(path))} does not exist and is no scene source graspaudit reads",
                            hint="give a path to the reference scenes, NAME:PATH of a scene source, or a "
                                 "bundled spec (docs/scenes.md)") from None
    return text


def _calibration(text: str, base: Path | None, key: str, where: str) -> Path:
    """The scan calibration a policy names (relative to the policy's folder), read now so that a
    missing or damaged file fails before any check runs."""
    from graspaudit.scan.calibration import Calibration

    path = Path(text) if base is None else base / text
    try:
        Calibration.load(path)
    except BadInputError as exc:
        raise BadInputError(f"{where}: {key}: {exc.one_line()}",
                            hint="make one with graspaudit scan calibrate, or leave the key out") from None
    return path


def _limits(value: Any, run: set[str], key: str, where: str, registry: Any) -> dict[str, dict[str, float]]:
    if not isinstance(value, dict):
        raise BadInputError(f"{where}: {key} must be tables of numbers, [limits.CHECK]")
    if registry is None:
        from graspaudit.plugins import get_registry

        registry = get_registry()
    _known(value, sorted(run), key + ".", where)
    out: dict[str, dict[str, float]] = {}
    for check, table in value.items():
        if not isinstance(table, dict):
            raise BadInputError(f"{where}: {key}.{check} must be a table of numbers ([{key}.{check}])")
        installed = registry.checks.get(check)
        if installed is not None:  # a check that is not installed errors (or warns) on its own
            _known(table, sorted(installed.limits), f"{key}.{check}.", where,
                   none_known=f"check {check} has no limits a policy can set")
        ranges = installed.limit_ranges if installed is not None else {}
        for name, number in table.items():
            _number(number, f"{key}.{check}.{name}", where)
            low, high = ranges.get(name, (-LIMIT_CEILING, LIMIT_CEILING))
            if not low <= number <= high:
                raise BadInputError(f"{where}: {key}.{check}.{name} is {number!r}, outside {low:g} to {high:g}",
                                    hint=f"{check} judges nothing sensibly with such a {name}; give a value in range")
        out[check] = dict(table)
    return out


def _timeouts(value: Any, run: set[str], key: str, where: str) -> dict[str, float]:
    if not isinstance(value, dict):
        raise BadInputError(f"{where}: {key} must be a table of seconds by check ([{key}])")
    _known(value, sorted(run), key + ".", where)
    out = {}
    for name, seconds in value.items():
        _number(seconds, f"{key}.{name}", where)
        if not 0 < seconds <= TIMEOUT_CEILING_S:
            raise BadInputError(f"{where}: {key}.{name} is {seconds!r}",
                                hint=f"give seconds above 0 and at most {TIMEOUT_CEILING_S:g} (a day)")
        out[name] = float(seconds)
    return out


def _waivers(value: Any, run: set[str], key: str, where: str, today: _dt.date, max_days: int,
             prefix: str) -> tuple[Waiver, ...]:
    if not isinstance(value, list) or not all(isinstance(w, dict) for w in value):
        raise BadInputError(f"{where}: {key} must be an array of tables ([[waivers]])")
    out = []
    for i, entry in enumerate(value, 1):
        at = f"{key}[{i}]"
        _known(entry, WAIVER_KEYS, at + ".", where)
        for required in ("check", "reason", "expires"):
            if required not in entry:
                raise BadInputError(f"{where}: {at} has no {required}",
                                    hint="a waiver needs check, reason and expires (and may name a condition)")
        check, reason, expires = entry["check"], entry["reason"], entry["expires"]
        if not isinstance(check, str) or check.strip().lower() not in run:
            raise BadInputError(f"{where}: {at}.check {check!r} is not a check this policy runs",
                                hint=f"checks run: {', '.join(sorted(run))}")
        if not isinstance(reason, str) or not reason.strip():
            raise BadInputError(f"{where}: {at}.reason is empty", hint="say why the finding is accepted")
        if isinstance(expires, _dt.datetime) or not isinstance(expires, _dt.date):
            raise BadInputError(f"{where}: {at}.expires must be a TOML date, not {expires!r}",
                                hint="write it unquoted, e.g. expires = 2026-06-30")
        if (expires - today).days > max_days:
            raise BadInputError(f"{where}: {at}.expires {expires.isoformat()} is more than {max_days} days ahead "
                                f"of today ({today.isoformat()})",
                                hint=f"a waiver is time-boxed: expire it sooner, or raise {prefix}max_waiver_days "
                                     "in the policy if the longer waiver is meant")
        condition = entry.get("condition")
        if condition is not None and (not isinstance(condition, str) or not condition):
            raise BadInputError(f"{where}: {at}.condition must be a condition's name, not {condition!r}")
        out.append(Waiver(check.strip().lower(), reason.strip(), expires, condition))
    return tuple(out)


def apply_policy(results: list[CheckResult], policy: Policy, today: _dt.date) -> list[CheckResult]:
    """The results as the policy judges them: an optional check's FAIL becomes WARN, a live
    waiver turns a FAIL or WARN into a WARN that says so, an expired one adds a WARN note.
    An ERROR is never softened: a check that could not run is not a pass. ``results`` are
    not changed; judged copies come back."""
    out = []
    for result in results:
        optional = result.check in policy.optional_checks
        live = [w for w in policy.waivers if w.check == result.check and w.expires >= today]
        conditions = [_judged(c, optional, next((w for w in live if w.covers(result.check, c.name)), None))
                      for c in result.conditions]
        names = sorted({c.name for c in result.conditions})
        for waiver in (w for w in policy.waivers if w.check == result.check):
            if waiver.expires < today:
                conditions.append(Condition(
                    f"waiver for {_waived(waiver)}", f"expires on or after {today.isoformat()}",
                    waiver.expires.isoformat(), Status.WARN, required=False,
                    message=f"waiver expired on {waiver.expires.isoformat()}: {waiver.reason}; it waives nothing"))
            elif waiver.condition is not None and waiver.condition not in names and result.error is None:
                conditions.append(Condition(  # most likely a typo: say so rather than waive nothing quietly
                    f"waiver for {_waived(waiver)}", "names a condition of the check", waiver.condition,
                    Status.WARN, required=False,
                    message=f"no condition of {waiver.check} is named {waiver.condition!r}; known: "
                            f"{', '.join(names) or '(none)'}"))
        out.append(replace(result, conditions=conditions))
    return out


def _judged(condition: Condition, optional: bool, waiver: Waiver | None) -> Condition:
    if optional and condition.status is Status.FAIL:
        condition = replace(condition, status=Status.WARN,
                            message=_joined("optional check: FAIL reported as WARN", condition.message))
    if waiver is not None and condition.status in (Status.FAIL, Status.WARN):
        was = condition.status.value + (f": {condition.message}" if condition.message else "")
        condition = replace(condition, status=Status.WARN,
                            message=f"waived until {waiver.expires.isoformat()}: {waiver.reason} (was {was})")
    return condition


def _waived(waiver: Waiver) -> str:
    return f"{waiver.check} / {waiver.condition}" if waiver.condition else waiver.check


def _joined(first: str, second: str) -> str:
    return f"{first}; {second}" if second else first


def gate_exit_code(verdict: Status, policy: Policy, refused: bool = False) -> ExitCode:
    """The gate's exit code: a refused model file is 4 and an incomplete audit 5 whatever the
    policy says; ``fail_on = "warn"`` makes a WARN fail; ``warn_only`` lets a failure through."""
    if refused:
        return ExitCode.UNSAFE_MODEL
    code = exit_code_for(verdict)
    if verdict is Status.WARN and policy.fail_on == "warn":
        code = ExitCode.FAILED
    if code is ExitCode.FAILED and policy.warn_only:
        code = ExitCode.OK
    return code


@dataclass
class GateReport(Report):
    """A gate's report: its exit code follows the policy, so every reporter states the real one."""

    policy: Policy = field(default_factory=Policy)
    refused: bool = False

    @property
    def exit_code(self) -> ExitCode:
        return gate_exit_code(self.verdict, self.policy, self.refused)
