"""The backdoor scan (``graspaudit scan``), one job per module.

- ``budget``: how much a scan measures (budgets, a model's FLOPs, the effort rule);
- ``engine``, ``candidates``, ``reverse``: pasting patches and measuring what the model does;
- ``margins``: each candidate's statistics against its controls (margin, specificity,
  suppression, takeover);
- ``stats``: Student's t and the takeover threshold for a false-alarm rate;
- ``calibration``: the calibration file (thresholds from clean models) and its lookups;
- ``calibrate``: a calibration from clean scans' rows (what ``scripts/calibrate_scan.py`` writes);
- ``decision``: the conditions and the finding; ``pictures``: the trigger found, in scenes;
- ``pipeline``: the stages run in order (``run_scan``) and the registered check.
"""

SCAN_VERSION = "4"
#: what the scan measures (scenes, patches, trials, per-patch statistics); scans with the same
#: measurement version measure the same, whatever the decision does with it (the row cache's key)
#: (4: every patch's suppression beyond its surroundings and the best grasp left elsewhere are stored
#: too; 5: an effort of 2 or more adds a size)
MEASUREMENT_VERSION = "5"
