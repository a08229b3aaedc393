"""Scenarios: a scene, a model, grasp policies, metrics and pass conditions in one file
(docs/scenarios.md); ``graspaudit scenario run NAME`` runs one.

- :mod:`.spec`: the file format, validated by hand with one-line errors;
- :mod:`.files`: where scenario files are (bundled, or a path) and reading one;
- :mod:`.runner`: planning the scenes, running the policies, executing the grasps;
- :mod:`.metrics`: ND-ACC, CH-Rate, GS-Rate, latency, the conditions and the report.
"""

from graspaudit.scenarios.metrics import build_report
from graspaudit.scenarios.runner import ScenarioRun, run_scenario
from graspaudit.scenarios.files import bundled_scenarios, load_scenario, resolve_scenario
from graspaudit.scenarios.spec import METRICS, Scenario, scenario_from_dict

__all__ = ["METRICS", "Scenario", "ScenarioRun", "build_report", "bundled_scenarios", "load_scenario",
           "resolve_scenario", "run_scenario", "scenario_from_dict", "scenario_result"]


def scenario_result(name_or_path: str, model: str, seed: int | None = None, scenes: int | None = None):
    """One scenario run folded into a single CheckResult (every condition of every check,
    prefixed by its check): what a gate that requires scenarios records."""
    from graspaudit.results import CheckResult, Condition

    scenario = load_scenario(name_or_path)
    report = build_report(run_scenario(scenario, model=model, seed=seed, scenes=scenes),
                          f"graspaudit scenario run {scenario.name}")
    conditions = [Condition(f"{c.check}: {cond.name}", cond.expected, cond.actual, cond.status, cond.required,
                            cond.message) for c in report.checks for cond in c.conditions]
    return CheckResult(f"scenario:{scenario.name}", "1", conditions,
                       {c.check: c.metrics.get("by_policy", c.metrics) for c in report.checks},
                       description=scenario.description)
