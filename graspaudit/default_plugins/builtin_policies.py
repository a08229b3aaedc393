"""Built-in grasp policies: Original, Original-SZ, -DSZ, -Decay and QFAAP (thesis ch. 4)."""

from __future__ import annotations

from graspaudit.hookspecs import hookimpl
from graspaudit.qfaap.policies import (DECAY_DILATE_PX, DECAY_MAX_FACTOR, DSZ_DILATE_PX, QFAAP_DILATE_PX,
                                       QFAAP_STEPS, GraspPolicy, decay_weights, dsz_weights, original,
                                       qfaap_policy, sz_weights, zone_policy)

POLICIES = (
    GraspPolicy("original", "the model's own top grasp; the hand is ignored", original),
    GraspPolicy("original_sz", f"zero quality on the hand grown by {QFAAP_DILATE_PX} px",
                zone_policy("original_sz", sz_weights())),
    GraspPolicy("original_dsz", f"zero quality within {DSZ_DILATE_PX} px of the hand",
                zone_policy("original_dsz", dsz_weights())),
    GraspPolicy("original_decay", f"zero quality on the hand, scaled from 0 to {DECAY_MAX_FACTOR:g} up to "
                f"{DECAY_DILATE_PX} px away, untouched beyond", zone_policy("original_decay", decay_weights())),
    GraspPolicy("qfaap", f"the model's AQP patch over the hand, {QFAAP_STEPS} PQGD steps, quality zeroed on "
                "the hand (graspaudit qfaap fit)", qfaap_policy()),
)


@hookimpl
def register_grasp_policies(register):
    for policy in POLICIES:
        register(policy)
