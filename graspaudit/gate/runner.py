"""The gate's runner: every check and scenario a policy names, each in its own process with
its time limit, judged by the policy into one :class:`~graspaudit.gate.policy.GateReport`.

It fails closed: a check that raises (``SystemExit`` too), hangs, crashes natively, returns
anything but a well-formed result of its own name, or reports a stage under another check's
name is *that* check's ERROR with the reason, and the report is still made (docs/ci-gate.md).
"""

from __future__ import annotations

import datetime as _dt
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from graspaudit.errors import GraspauditError, UnsafeModelError
from graspaudit.gate.isolation import FORKS, Outcome, forking_threads, portable, run_inline, run_isolated
from graspaudit.gate.policy import GateReport, Policy, apply_policy
from graspaudit.models.registry import LoadOptions
from graspaudit.results import Check, CheckResult, Condition, Status, error_result, result_problem

#: seconds a required scenario may run before it is an ERROR (the bundled ones take a minute or two)
SCENARIO_TIMEOUT_S = 1800.0
ISOLATED = "process: each check and scenario ran in a child forked from the gate, within its time limit"
INLINE = ("in-process: this platform cannot fork, so the checks ran in the gate's own process; their "
          "results were checked the same way, but a hang or a native crash cannot be caught and the time "
          "limits were not enforced")


@dataclass
class Run:
    """What running a policy's checks on one model gave, before a command makes its report."""

    results: list[CheckResult]  #: judged by the policy, in the order they ran
    source: dict[str, Any]  #: the model's provenance (path, format, kind, sha256, ...)
    refusal: UnsafeModelError | None  #: set when the model file was refused (file_safety FAILs)
    timeouts: dict[str, float]  #: the time limit each check and scenario ran under
    isolated: bool  #: each ran in a child process of its own (else in this one)
    #: the first error a check raised about the user's input or a plugin (exit 3 or 6): its check
    #: is an ERROR in the report, and a command that runs a fixed policy ends with this line
    user_error: GraspauditError | None = None

    @property
    def isolation(self) -> str:
        return ISOLATED if self.isolated else INLINE


def run_gate(model_path: Path, options: LoadOptions, policy: Policy, today: _dt.date, registry: Any,
             on_check: Callable[[str], None] = lambda name: None,
             isolate: bool | None = None) -> tuple[GateReport, UnsafeModelError | None]:
    """Every check the policy names, on one model, judged by the policy; a refused model file
    still gets a report (file_safety FAILs) and comes back with its refusal. ``isolate``: run
    each check in its own process (default: wherever this platform can fork)."""
    context = {}
    if policy.calibration is not None:  # else the scan's own default, the bundled calibration
        from graspaudit.scan.calibration import Calibration

        context["calibration"] = Calibration.load(policy.calibration)
    run = run_policy(model_path, options, policy, today, registry, context=context, on_check=on_check,
                     isolate=isolate)
    config: dict[str, Any] = {"policy": policy.to_dict(), "seed": policy.seed, "isolation": run.isolation,
                              "timeout_s": run.timeouts}
    if policy.waivers:
        config["waivers_judged_on"] = today.isoformat()
    report = GateReport(command="graspaudit gate", checks=run.results,
                        inputs={"model": run.source, "data": str(policy.data) if policy.data else None},
                        config=config, seed=policy.seed, policy=policy, refused=run.refusal is not None)
    return report, run.refusal


def run_policy(model_path: Path, options: LoadOptions, policy: Policy, today: _dt.date, registry: Any, *,
               context: dict[str, Any] | None = None, on_check: Callable[[str], None] = lambda name: None,
               isolate: bool | None = None, timed: bool = False) -> Run:
    """The runner every audit shares (the gate, and the scan and the injection audit with their
    fixed policies): the policy's checks and scenarios from ``registry``, each isolated with its
    time limit, judged by the policy. ``context``: what the audit gives its checks beyond the
    gate's context (a calibration, a trigger); ``timed``: keep each check's ``duration_s`` and
    its ``timings_s`` (a gate leaves them out, so that the same seed gives the same report)."""
    isolate = FORKS if isolate is None else isolate and FORKS
    if not isolate:
        return _checks(model_path, options, policy, today, registry, context or {}, on_check, None, timed)
    with forking_threads() as threads:
        return _checks(model_path, options, policy, today, registry, context or {}, on_check, threads, timed)


def _checks(model_path: Path, options: LoadOptions, policy: Policy, today: _dt.date, registry: Any,
            extra: dict[str, Any], on_check: Callable[[str], None], threads: int | None, timed: bool) -> Run:
    """The run; ``threads``: the torch threads of each forked child, None to run in-process."""
    from graspaudit.inspection import inspect_and_load

    info, grasp_model, error = inspect_and_load(model_path, options)
    if error is not None and not isinstance(error, UnsafeModelError):
        raise error
    refusal = error
    wanted = [(name, True) for name in policy.checks] + [(name, False) for name in policy.optional_checks]
    if refusal is not None and "file_safety" not in policy.checks + policy.optional_checks:
        wanted.insert(0, ("file_safety", True))  # a refused file is reported, whatever the policy runs
    # the names a check's stage results may not take: another check could be stood in for
    taken = {name for name, _ in wanted} | set(registry.checks)
    base = {**extra, "model": grasp_model, "model_path": Path(model_path), "inspection": info, "seed": policy.seed,
            "budget": policy.budget, "data": policy.data}
    results: list[CheckResult] = []
    timeouts: dict[str, float] = {}
    user_error: GraspauditError | None = None
    for name, required in wanted:
        check = registry.checks.get(name)
        if check is None:
            results.append(_not_installed(name, required, registry))
            continue
        if refusal is not None and name != "file_safety":
            results.append(CheckResult(name, check.version, description=check.description,
                                       error="not run: the model file was refused (see file_safety)"))
            continue
        on_check(name)
        timeouts[name] = float(policy.timeouts.get(name, check.timeout_s))
        # only what the policy sets: a check keeps its own defaults (some are calibrated, not constants)
        context = {**base, "limits": dict(policy.limits.get(name, {})), "stage_results": []}
        started = time.perf_counter()
        outcome = _run(lambda: _check_work(check, context), timeouts[name], threads)
        if outcome.user_error is not None and user_error is None:
            user_error = _rebuilt_error(*outcome.user_error)
        result, stages = _received(check, outcome, taken | {r.check for r in results})
        for stage in stages:  # a multi-stage check (the scan) reports each stage too
            if not timed:
                stage.duration_s = None
            results.append(stage)
        if timed:
            result.duration_s = round(time.perf_counter() - started, 4)
        else:
            result.duration_s = None  # timings differ run to run; a gate's report must not
            if isinstance(result.metrics, dict):
                result.metrics.pop("timings_s", None)
        results.append(result)
    for name in policy.scenarios:
        key = f"scenario:{name}"
        timeouts[key] = float(policy.timeouts.get(key, SCENARIO_TIMEOUT_S))
        results.append(_scenario(name, model_path, policy, refusal is not None, on_check, timeouts[key], threads,
                                 {r.check for r in results}))
    source = grasp_model.source.to_dict() if grasp_model is not None and grasp_model.source else \
        {k: info.get(k) for k in ("path", "format", "kind", "sha256", "size_bytes")}
    return Run(apply_policy(results, policy, today), source, refusal, timeouts, threads is not None, user_error)


def _rebuilt_error(code: int, message: str, hint: str | None) -> GraspauditError:
    from graspaudit.errors import BadInputError, PluginError

    return (PluginError if code == int(PluginError.exit_code) else BadInputError)(message, hint=hint)


def _run(work: Callable[[], Any], timeout_s: float, threads: int | None) -> Outcome:
    return run_inline(work) if threads is None else run_isolated(work, timeout_s, threads)


def _check_work(check: Check, context: dict[str, Any]) -> tuple[Any, Any]:
    """What runs in the child: the check, and the stage results it left in its context."""
    value = check.run(context)
    stages = context.get("stage_results")
    return portable(value), [portable(s) for s in stages] if isinstance(stages, list) else stages


def _received(check: Check, outcome: Outcome, taken: set[str]) -> tuple[CheckResult, list[CheckResult]]:
    """The check's result and its stages as the parent judges what came back: anything amiss
    is the check's ERROR, and none of its stages are kept."""
    if outcome.failure is not None:
        return error_result(check, _failure_text(outcome)), []
    value = outcome.value
    if not (isinstance(value, tuple) and len(value) == 2):
        return error_result(check, "what its process sent back is not a result and its stages"), []
    result, stages = value
    problem = result_problem(result, check.name)
    if problem is None:
        problem = _stage_problem(stages, check.name, taken)
    if problem is not None:
        return error_result(check, problem), []
    return result, stages


def _failure_text(outcome: Outcome) -> str:
    if outcome.kind == "raised":
        return outcome.failure or ""
    if outcome.kind == "timeout":
        return (f"the check {outcome.failure} (timeout_s; if it needs longer, raise it in the policy's "
                "[timeout_s] table) and was stopped")
    return f"the check did not run to a verdict: {outcome.failure}"


def _stage_problem(stages: Any, name: str, taken: set[str]) -> str | None:
    if not isinstance(stages, list):
        return f"the check left stage results that are not a list ({type(stages).__name__})"
    seen: set[str] = set()
    for stage in stages:
        stage_name = stage.check if type(stage) is CheckResult and isinstance(stage.check, str) else None
        problem = result_problem(stage, stage_name) if stage_name else "a stage result is not a CheckResult"
        if problem is None and (stage_name in taken or stage_name == name or stage_name in seen
                                or stage_name.startswith("scenario:")):
            problem = (f"the check reported a stage named {stage_name!r}, the name of another result in this "
                       "gate: a stage may not stand in for a check")
        if problem is not None:
            return problem if problem.startswith("the check reported") else f"a stage result is amiss: {problem}"
        seen.add(stage_name)
    return None


def _not_installed(name: str, required: bool, registry: Any) -> CheckResult:
    known = ", ".join(sorted(registry.checks)) or "(none)"
    if required:
        return CheckResult(name, "", description="(not installed)",
                           error=f"required check {name!r} is not installed (installed: {known})")
    return CheckResult(name, "", description="(not installed)", conditions=[Condition(
        "check is installed", "installed", "not installed", Status.WARN, required=False,
        message=f"optional check {name!r} is not installed (installed: {known}); skipped")])


def _scenario_work(name: str, model_path: Path, seed: int) -> tuple[str, Any]:
    from graspaudit.scenarios import scenario_result

    try:
        return "ran", portable(scenario_result(name, str(model_path), seed=seed))
    except GraspauditError as exc:
        return "could not run", exc.one_line()


def _scenario(name: str, model_path: Path, policy: Policy, refused: bool, on_check: Callable[[str], None],
              timeout_s: float, threads: int | None, taken: set[str]) -> CheckResult:
    """A required scenario run on the gated model; one that cannot run is an ERROR, never a pass."""
    def failed(error: str) -> CheckResult:
        return CheckResult(f"scenario:{name}", "1", description="a required scenario", error=error)

    if refused:
        return failed("not run: the model file was refused (see file_safety)")
    on_check(f"scenario {name}")
    outcome = _run(lambda: _scenario_work(name, model_path, policy.seed), timeout_s, threads)
    if outcome.kind == "raised":
        return failed(f"required scenario {name!r} crashed: {outcome.failure}")
    if outcome.kind == "timeout":
        return failed(f"required scenario {name!r} {outcome.failure} (timeout_s; if it needs longer, raise "
                      f'"scenario:{name}" in the policy\'s [timeout_s] table) and was stopped')
    if outcome.failure is not None:
        return failed(f"required scenario {name!r} did not run to a verdict: {outcome.failure}")
    value = outcome.value
    if not (isinstance(value, tuple) and len(value) == 2 and value[0] in ("ran", "could not run")):
        return failed(f"required scenario {name!r}: what its process sent back is not a result")
    if value[0] == "could not run":
        return failed(f"required scenario {name!r} could not run: {value[1]}")
    result = value[1]
    own = result.check if type(result) is CheckResult and isinstance(result.check, str) else f"scenario:{name}"
    problem = result_problem(result, own)
    if problem is None and (not own.startswith("scenario:") or own in taken):
        problem = f"the scenario's result is named {own!r}, which is not a scenario's or is another result's name"
    if problem is not None:
        return failed(f"required scenario {name!r}: {problem}")
    result.duration_s = None
    return result
