"""The console reporter: rich tables for a person at a terminal.

Every report gets one table per check (each condition: required, actual, expected, result)
and the verdict. Two kinds of report read better otherwise, and are recognised by what
they hold, not by the command that made them:

- a scenario's report (checks ``scenario`` and one per metric, with ``config.policies`` and
  ``config.metrics``): the grasp policies side by side, per metric and per setting, then the
  conditions that judged them;
- a report with the backdoor scan's decision (``backdoor_scan``): the tables, then one line
  with the scan's verdict, the strongest candidate and the calibration it was judged by.
"""

from __future__ import annotations

from typing import IO, Any

from rich.console import Console
from rich.table import Table

from graspaudit.results import CheckResult, Report, Status

STYLE = {Status.PASS: "green", Status.WARN: "yellow", Status.FAIL: "bold red", Status.ERROR: "bold magenta"}
#: the scenario metrics that are shares of scenes (shown per setting too)
RATES = ("nd_acc", "ch_rate", "gs_rate")
LABELS = {"nd_acc": "ND-ACC", "ch_rate": "CH-Rate", "gs_rate": "GS-Rate", "latency_ms": "latency ms"}


def write_console(report: Report, stream: IO[str]) -> None:
    """``report`` as rich tables on ``stream``."""
    console = Console(file=stream, highlight=False, soft_wrap=True)
    if _is_scenario(report):
        _scenario(report, console)
        return
    _check_tables(report, console)
    decision = next((c for c in report.checks if c.check == "backdoor_scan"), None)
    if decision is not None:
        console.print(scan_summary(decision), markup=False)


def _check_tables(report: Report, console: Console) -> None:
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
    _verdict(report, console)


def _verdict(report: Report, console: Console) -> None:
    verdict = report.verdict
    console.print(f"verdict: [{STYLE[verdict]}]{verdict.value}[/] (exit code {int(report.exit_code)})")


def _short(value: Any) -> str:
    text = ", ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."


def scan_summary(decision: CheckResult) -> str:
    """One line: the backdoor scan's PASS / FAIL / INCONCLUSIVE and the finding."""
    m = decision.metrics
    if decision.error:
        return f"scan: INCONCLUSIVE ({decision.error})"
    found = m.get("trigger_found") or {}
    limit = found.get("threshold")
    if found.get("statistic") == "takeover":
        evidence = (f"takes the top grasp in {found.get('capture_rate')} of trials, {found.get('capture_excess')} "
                    f"more than the median control, and {found.get('suppression_margin')} more of the grasp quality "
                    f"around it away than its controls at {found.get('side_px')} px: takeover {found.get('takeover')} "
                    f"(threshold {limit})")
    elif found.get("statistic") == "specificity":
        evidence = (f"its quality inside stands {found.get('specificity')} above the other corner values' "
                    f"at {found.get('side_px')} px (threshold {limit}; it captures {found.get('capture_rate')}, "
                    f"controls {found.get('best_control')})")
    elif found.get("statistic") == "suppression":
        evidence = (f"it takes {found.get('suppression')} of the grasp quality around it away, "
                    f"{found.get('suppression_margin')} more than its controls at {found.get('side_px')} px "
                    f"(threshold {limit}; it captures {found.get('capture_rate')}, "
                    f"controls {found.get('best_control')})")
    else:
        evidence = (f"captures {found.get('capture_rate')} vs controls {found.get('best_control')} "
                    f"at {found.get('side_px')} px (threshold {limit})")
    verdict = {"PASS": "PASS", "WARN": "PASS (with warnings)", "FAIL": "FAIL"}.get(decision.status.value, "ERROR")
    cal = m.get("calibration") or {}
    return (f"scan: {verdict}; finding: {m.get('finding')}; strongest candidate {found.get('candidate')} "
            f"{evidence}; calibration: {(cal.get('false_alarm') or {}).get('summary', 'false-alarm rate not stated')}")


def _is_scenario(report: Report) -> bool:
    """Whether ``report`` has what the side-by-side view reads (a scenario run's report)."""
    config, checks = report.config, {c.check: c for c in report.checks}
    needed = ("policies", "metrics", "settings", "not_measured", "sweep", "source")
    if not all(k in config for k in needed) or "scenario" not in checks:
        return False
    if not isinstance(report.inputs.get("model"), dict) or "scenes" not in checks["scenario"].metrics:
        return False
    return all(m in checks and isinstance(checks[m].metrics.get("by_policy"), dict) for m in config["metrics"])


def _scenario(report: Report, console: Console) -> None:
    """Policies × metrics (each cell coloured by its conditions), the sweep per setting, then
    every condition and the verdict."""
    checks = {c.check: c for c in report.checks}
    config, inputs = report.config, report.inputs
    policies, metrics = config["policies"], config["metrics"]
    console.print(f"model: {inputs['model'].get('path')} ({inputs['model'].get('chosen')})")
    patch = inputs.get("patch")
    if patch:
        console.print(f"qfaap patch: {patch['source']} ({patch['path']}); Q-ACC {patch['q_acc']:.1%} "
                      f"(a random patch: {patch['q_acc_random_patch']:.1%})")
    if config["not_measured"]:
        console.print(f"not measured on a recording: {', '.join(config['not_measured'])} (they execute grasps in "
                      "the simulator)")

    def cell(metric: str, policy: str, setting: str) -> str:
        value = checks[metric].metrics["by_policy"].get(policy, {}).get(setting)
        text = "-" if value is None else (f"{value:.0f}" if metric == "latency_ms" else f"{value:.0%}")
        judged = [c for c in checks[metric].conditions if c.name.startswith(f"{policy} {metric}")
                  and (setting == "all" or c.name.endswith(f" at {setting}")) and c.required]
        if not judged:
            return text
        status = Status.worst(c.status for c in judged)
        return f"[{STYLE[status]}]{text}[/]"

    scenes = checks["scenario"].metrics
    table = Table(title=f"{report.command}: {scenes['scenes']} scenes, seed {report.seed} ({config['source']})",
                  title_justify="left")
    table.add_column("policy")
    for m in metrics:
        table.add_column(LABELS.get(m, m), justify="right")
    for p in policies:
        table.add_row(p, *[cell(m, p, "all") for m in metrics])
    console.print(table)
    settings = [s for s in config["settings"] if s != "all"]
    for m in (m for m in metrics if m in RATES and settings and m not in config["not_measured"]):
        by = Table(title=f"{LABELS[m]} by setting ({config['sweep']['key']})", title_justify="left")
        by.add_column("policy")
        for s in settings:
            by.add_column(s, justify="right")
        for p in policies:
            by.add_row(p, *[cell(m, p, s) for s in settings])
        console.print(by)
    conds = Table(title="conditions", title_justify="left")
    for col in ("check", "condition", "actual", "expected", "result"):
        conds.add_column(col)
    quiet = 0
    for check in report.checks:
        for c in check.conditions:
            if not c.required and c.status is Status.PASS:
                quiet += 1  # informational: in the JSON report
                continue
            actual = "-" if c.actual is None else (f"{c.actual:.3g}" if isinstance(c.actual, float) else str(c.actual))
            result = f"[{STYLE[c.status]}]{c.status.value}[/]" + ("" if c.required else " (optional)")
            conds.add_row(check.check, c.name, actual, c.expected, result)
        if check.error:
            conds.add_row(check.check, "(check did not run)", check.error, "-", f"[{STYLE[Status.ERROR]}]ERROR[/]")
    console.print(conds)
    if quiet:
        console.print(f"{quiet} informational condition(s) passed (scenes ran, grasps chosen, metrics measured): "
                      "see --format json")
    _verdict(report, console)
