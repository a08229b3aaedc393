"""The CI gate: a policy's checks run on one model release, each isolated, judged into one report.

- :mod:`.runner`: :func:`run_policy`, the checks and scenarios a policy names, run and judged
  (the gate, the scan and the injection audit all run through it), and :func:`run_gate`, the gate's report;
- :mod:`.audits`: the scan and the trigger-injection audit, gates with a fixed policy;
- :mod:`.isolation`: one check run in a process of its own, with a time limit;
- :mod:`.policy`: the gate's policy, read and checked, and the judging of results by it
  (the grasp policies QFAAP compares are :mod:`graspaudit.qfaap.policies`, another idea).
"""

from graspaudit.gate.runner import run_gate

__all__ = ["run_gate"]
