"""The studies import each other by module name (``make_scan_zoo``), and the builders of
scripts/ (``calibrate_scan``, ``make_reference_models``) likewise."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
for folder in ("scripts", "research"):
    if str(ROOT / folder) not in sys.path:
        sys.path.insert(0, str(ROOT / folder))
