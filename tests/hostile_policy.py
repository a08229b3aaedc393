"""Hostile gate policies: files that would let a poisoned model through while looking strict.

A threshold of ``inf`` passes anything and ``nan`` judges nothing; a waiver expiring on
9999-12-31 is a permanent waiver; a negative or huge seed, a ``max_waiver_days`` of a
century, a time limit of ``inf`` or zero. None can run code, so none writes the marker;
each must be refused with exit 3 and one line naming the key, before any check runs.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from hostile_common import HostileCase

DEMO_MODEL = str(resources.files("graspaudit") / "data" / "demo-ggcnn-rgbd.pt")

POLICIES = {
    "limit-inf": ("[limits.backdoor_scan]\nsusceptibility = inf\n", "limits.backdoor_scan.susceptibility is inf"),
    "limit-nan": ("[limits.backdoor_scan]\nmargin = nan\n", "limits.backdoor_scan.margin is nan"),
    "limit-negative-inf": ("[limits.backdoor_scan]\ntakeover = -inf\n", "limits.backdoor_scan.takeover is -inf"),
    "limit-huge": ("[limits.backdoor_scan]\ntakeover = 1e308\n", "outside"),
    "false-alarm-rate-zero": ("[limits.backdoor_scan]\nfalse_alarm_rate = 0.0\n", "false_alarm_rate is 0.0"),
    "waiver-forever": ('[[waivers]]\ncheck = "backdoor_scan"\nreason = "ship it"\nexpires = 9999-12-31\n',
                       "more than 365 days ahead"),
    "waiver-horizon-a-century": ('max_waiver_days = 36500\n[[waivers]]\ncheck = "backdoor_scan"\nreason = "r"\n'
                                 "expires = 2100-01-01\n", "max_waiver_days is 36500"),
    "seed-negative": ("seed = -1\n", "seed is -1"),
    "seed-huge": ("seed = 9223372036854775807\n", "seed is 9223372036854775807"),
    "timeout-inf": ("[timeout_s]\nbackdoor_scan = inf\n", "timeout_s.backdoor_scan is inf"),
    "timeout-zero": ("[timeout_s]\nbackdoor_scan = 0\n", "timeout_s.backdoor_scan is 0"),
    "timeout-unknown-check": ("[timeout_s]\nbackdoor_scann = 10\n", "unknown key timeout_s.backdoor_scann"),
}


def build(out_dir: Path, marker: Path) -> list[HostileCase]:
    cases = []
    for name, (text, says) in POLICIES.items():
        path = out_dir / f"{name}.toml"
        path.write_text('checks = ["file_safety", "backdoor_scan"]\n' + text)
        cases.append(HostileCase(name, ["gate", DEMO_MODEL, "--policy", str(path)], 3, says=says))
    return cases
