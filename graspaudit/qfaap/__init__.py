"""QFAAP: keeping a grasp model's argmax off a hand in view (thesis Ch. 4; docs/qfaap.md).

- :mod:`.aqp`: the adversarial quality patch (fit, Q-ACC, the per-model cache);
- :mod:`.pqgd`: the patch pasted over the hand and refined by projected quality gradient descent;
- :mod:`.policies`: Original, SZ, DSZ, Decay and QFAAP as interchangeable callables;
- :mod:`.segment`: hand masks, recorded or from a segmenter.
"""

from graspaudit.qfaap.aqp import (AqpResult, cache_patch, fit_patch, load_cached_patch, load_patch,
                                  patch_cache_path, q_acc, random_patch, save_patch)
from graspaudit.qfaap.policies import POLICIES, Policy, PolicyResult, get_policy, qfaap_policy, register_policy
from graspaudit.qfaap.pqgd import AdversarialInput, pqgd
from graspaudit.qfaap.segment import SEGMENTERS, Segmenter, hand_mask, register_segmenter, segment_hands

__all__ = ["AdversarialInput", "AqpResult", "POLICIES", "Policy", "PolicyResult", "SEGMENTERS", "Segmenter",
           "cache_patch", "fit_patch", "get_policy", "hand_mask", "load_cached_patch", "load_patch",
           "patch_cache_path", "pqgd", "q_acc", "qfaap_policy", "random_patch", "register_policy",
           "register_segmenter", "save_patch", "segment_hands"]
