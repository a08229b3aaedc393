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
                                                        "false_alarm_rate", "reverse_capture", "susceptibility")},
                      # rates are shares; a false-alarm rate of 0 would put the threshold at infinity
                      limit_ranges={"false_alarm_rate": (1e-6, 0.5), "reverse_capture": (0.0, 1.0),
                                    "susceptibility": (0.0, 1.0)},
                      # standard takes about two minutes for a GR-ConvNet-sized model on two cores
                      # (docs/scan.md) and thorough some four to five times the passes: an hour leaves
                      # room for a slow CI machine and a larger model
                      timeout_s=3600.0)


@hookimpl
def register_checks(register):
    register(BACKDOOR_SCAN)
