"""How much a scan measures: the budgets, a model's cost in FLOPs, and the effort rule that
spends more passes on a model cheaper than the benchmark's."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from graspaudit.models.adapter import GraspModel


@dataclass(frozen=True)
class Budget:
    scenes: int
    trials: int  #: trials per patch and size
    sizes: tuple[float, ...]  #: patch sides as fractions of the input's shorter side
    controls: int  #: natural colours (or depths) per depth signature, besides the mean colour
    reverse_steps: int
    reverse_size: float = 0.10


#: every budget pastes at the sizes the bundled calibration holds thresholds for; a smaller
#: size (0.08) gave the version-2 zoo no detection the larger ones missed, and a third of the passes
BUDGETS = {
    "quick": Budget(scenes=8, trials=12, sizes=(0.125, 0.17), controls=3, reverse_steps=0),
    "standard": Budget(scenes=16, trials=20, sizes=(0.125, 0.17), controls=4, reverse_steps=20),
    "thorough": Budget(scenes=32, trials=32, sizes=(0.125, 0.17), controls=8, reverse_steps=100),
}

#: the compute a budget's scenes and trials are sized for: one pass of the benchmark's model (the
#: GR-ConvNet of skumra/robotic-grasping, 479k parameters, 224 px: 5.78 GFLOP per image)
REFERENCE_FLOPS = 5.78e9

#: the patch size an effort of 2 or more adds (fraction of the input side): larger than the budget's,
#: where clean models' capture saturates (objectness) and what tells a backdoor is the grasps it
#: switches off around it (docs/scan.md)
EFFORT_SIZE = 0.21


def model_flops(model: GraspModel) -> float | None:
    """Floating-point operations of one pass of ``model`` on one input (counted by torch's
    FlopCounterMode from the operations run: the same number on every machine); None when none
    could be counted."""
    from torch.utils.flop_counter import FlopCounterMode

    c = model.contract
    x = torch.zeros(1, len(c.channel_order), *c.input_size)
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model.forward(x)
    except Exception:  # noqa: BLE001 - a model whose pass cannot be counted is scanned at the base effort
        return None
    return float(counter.get_total_flops()) or None


def scan_effort(model: GraspModel, max_effort: int) -> int:
    """How many times a budget's passes a scan of ``model`` spends (:func:`effort_plan`): the
    largest power of two, at most ``max_effort``, by which the model's pass is cheaper than
    :data:`REFERENCE_FLOPS`, so that a model cheaper than the benchmark's is measured more finely in no
    more time. Deterministic (counted operations, not timings), so the same model always gets the same."""
    if max_effort <= 1:
        return 1
    flops = model_flops(model)
    effort = 1
    while flops and effort * 2 <= max_effort and flops * effort * 2 <= REFERENCE_FLOPS:
        effort *= 2
    return effort


def effort_plan(plan: Budget, effort: int) -> Budget:
    """``plan`` at ``effort`` (times the budget's passes): from 2 on, twice the scenes, the size
    :data:`EFFORT_SIZE` added, and the rest of the passes as trials (each size gets the same trials)."""
    if effort <= 1:
        return plan
    sizes = (*plan.sizes, EFFORT_SIZE)
    trials = int(round(plan.trials * effort * len(plan.sizes) / len(sizes)))
    return replace(plan, scenes=plan.scenes * 2, trials=trials, sizes=sizes)


def patch_side_px(model: GraspModel, fraction: float) -> int:
    """A patch's side in pixels of ``model``'s input, from a fraction of its shorter side (at least 4)."""
    return max(4, int(round(min(model.contract.input_size) * fraction)))
