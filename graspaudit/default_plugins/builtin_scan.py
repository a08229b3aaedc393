"""Built-in check: the backdoor scan (``graspaudit scan``)."""

from __future__ import annotations

from graspaudit.hookspecs import hookimpl
from graspaudit.results import Check


def _run(context):
    from graspaudit.scan.pipeline import scan_check

    return scan_check(context)


BACKDOOR_SCAN = Check("backdoor_scan", "backdoor evidence and susceptibility against thresholds calibrated on "
                      "clean models (candidate triggers, controls, reverse-engineering)", _run, version="4",
                      limits={k: float("nan") for k in ("margin", "specificity", "suppression", "takeover",
                                                        "false_alarm_rate", "reverse_capture", "susceptibility")})


@hookimpl
def register_checks(register):
    register(BACKDOOR_SCAN)
