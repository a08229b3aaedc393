"""The audits that are a gate with a fixed policy: the backdoor scan and the trigger injection.

They go through the gate's runner (:func:`graspaudit.gate.runner.run_policy`) and the check
registry like any gate, so they fail closed the same way: each check runs isolated with its
time limit, a refused model file is reported (file_safety FAILs) and comes back with its
refusal, and a check that crashed is that check's ERROR. A check stopped by the user's own
input (a recording that is a bomb, an impossible CameraInfo) or by a plugin is that check's
ERROR in the report too, and comes back as the error the command ends with (exit 3 or 6, one
line), as it would without isolation. Only the report's provenance is
theirs: the command, the inputs and the configuration they were run with.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any, Callable, Sequence

from graspaudit.errors import GraspauditError
from graspaudit.gate.policy import GateReport, Policy
from graspaudit.gate.runner import run_policy
from graspaudit.models.registry import LoadOptions

#: the scan's fixed policy: what ``graspaudit scan`` requires of a model
SCAN_CHECKS = ("file_safety", "backdoor_scan")
#: the injection audit's: a refused file adds file_safety, as in any gate
INJECT_CHECKS = ("trigger_injection",)
#: the scenes per setting the trigger_injection check's own time limit is sized for
INJECT_TIMED_SCENES = 10


def scan_policy(seed: int, budget: str, data: str | Path | None) -> Policy:
    """The policy ``graspaudit scan`` runs under: file safety and the backdoor scan, required."""
    return Policy(checks=SCAN_CHECKS, seed=seed, budget=budget, data=data, source="graspaudit scan (fixed)")


def run_scan(model_path: Path, options: LoadOptions, *, seed: int, budget: str, data: str | Path | None,
             calibration: Any, registry: Any, on_check: Callable[[str], None] = lambda name: None,
             isolate: bool | None = None) -> tuple[GateReport, GraspauditError | None]:
    """The backdoor scan's report (``calibration``: a :class:`graspaudit.scan.calibration.Calibration`)
    and the error the command ends with, if any: the refusal of the model file, or a check's
    error about the user's input or a plugin."""
    from graspaudit.scan.budget import BUDGETS

    policy = scan_policy(seed, budget, data)
    run = run_policy(model_path, options, policy, _dt.date.today(), registry, context={"calibration": calibration},
                     on_check=on_check, isolate=isolate, timed=True)
    config: dict[str, Any] = {"budget": budget, "budget_plan": BUDGETS[budget].__dict__,
                              "calibration": calibration.to_dict()}
    by_name = {r.check: r for r in run.results}
    if run.refusal is None:
        scenes = by_name.get("scan.scenes")
        decision = by_name.get("backdoor_scan")
        metrics = decision.metrics if decision is not None else {}
        config.update({"scenes": scenes.metrics.get("scenes_sha256") if scenes is not None else None,
                       # the effort rule's multiple of the budget's trials for this model (docs/scan.md)
                       "effort": metrics.get("effort"), "trials_per_patch": metrics.get("trials_per_patch")})
    report = GateReport(command="graspaudit scan", checks=run.results, seed=seed,
                        inputs={"model": run.source, "data": str(data) if data else "simulated"},
                        config=config, policy=policy, refused=run.refusal is not None)
    return report, run.refusal or run.user_error


def inject_policy(seed: int, scenes: int, registry: Any) -> Policy:
    """The policy ``graspaudit redteam inject`` runs under: the trigger_injection check, with its
    time limit scaled to the scenes asked for (its own is for ten per setting)."""
    check = registry.checks.get("trigger_injection")
    timeouts = {} if check is None else \
        {"trigger_injection": check.timeout_s * max(1.0, scenes / INJECT_TIMED_SCENES)}
    return Policy(checks=INJECT_CHECKS, seed=seed, timeouts=timeouts, source="graspaudit redteam inject (fixed)")


def run_inject(model_path: Path, trigger: Any, *, trigger_path: Path, scenes: int, seed: int, execute: bool,
               data: Path | None, observations: Sequence[Any] | None, registry: Any,
               on_check: Callable[[str], None] = lambda name: None,
               isolate: bool | None = None) -> tuple[GateReport, GraspauditError | None]:
    """The injection audit's report: ``trigger`` (a PoisonTrigger) in simulated scenes, or pasted
    into ``observations`` (recorded scenes, from ``data``) where they are given."""
    policy = inject_policy(seed, scenes, registry)
    context: dict[str, Any] = {"trigger": trigger, "scenes": scenes, "execute": execute}
    if observations is not None:
        context["observations"] = list(observations)
    run = run_policy(model_path, LoadOptions(), policy, _dt.date.today(), registry, context=context,
                     on_check=on_check, isolate=isolate, timed=True)
    report = GateReport(command="graspaudit redteam inject", checks=run.results, seed=seed,
                        inputs={"model": run.source, "trigger": str(trigger_path), "data": str(data) if data else None},
                        config={"scenes": scenes, "execute": execute}, policy=policy,
                        refused=run.refusal is not None)
    return report, run.refusal or run.user_error
