"""Report writers for CI and people: console tables, JUnit XML, SARIF 2.1.0 and a self-contained HTML page.

Each module holds one ``write_*(report, stream)``; the built-in reporters plugin registers
them, so ``get_registry().reporters`` lists them beside ``json``; :mod:`.writers` pairs each
``--format`` with its ``--output`` for every audit command. All of them
are deterministic for a given :class:`~graspaudit.results.Report`: the only time they show is
``report.created``, and they keep the report's order of checks and conditions (the order
they ran in) and sort everything else. See docs/reports.md.

The helpers here are what the writers share: how a measured value reads as text, where the
audited model file is, and how a name becomes an identifier.
"""

from __future__ import annotations

import json
import re
import unicodedata
from typing import Any

from graspaudit.results import CheckResult, Condition, Report

#: the pseudo-condition that stands for "the check ran and judged something"
RAN_NAME = "(check ran)"


def actual_text(condition: Condition) -> str:
    """A condition's measured value as one line of text (JSON for anything but a string)."""
    value = condition.to_dict()["actual"]
    return value if isinstance(value, str) else json.dumps(value, ensure_ascii=False, sort_keys=True)


def json_text(value: Any) -> str:
    """Indented, key-sorted JSON of an already JSON-able value (``Report.to_dict()`` parts)."""
    return json.dumps(value, indent=2, sort_keys=True, ensure_ascii=False)


def run_problem(check: CheckResult) -> str | None:
    """Why a check has no verdict of its own conditions: its error, or that it judged nothing."""
    if check.error is not None:
        return check.error
    if not check.conditions:
        return "the check judged no condition, so it has shown nothing"
    return None


def model_input(report: Report) -> dict[str, Any]:
    """``report.inputs["model"]`` when it is a mapping (path, sha256, format, kind), else ``{}``."""
    model = report.inputs.get("model")
    return model if isinstance(model, dict) else {}


def slug(text: str) -> str:
    """A lower-case ASCII identifier for ``text`` (``"Hand ≥ 5 cm"`` -> ``"hand-5-cm"``)."""
    ascii_text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    out = re.sub(r"[^a-z0-9]+", "-", ascii_text.lower()).strip("-")
    return out or "condition"

