"""A scenario's AQP patch: from a file, the model's cache, or fitted on the scenario's
``patch.spec`` frames, with its Q-ACC on held-out frames (docs/scenarios.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from graspaudit.errors import BadInputError
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.scenarios.spec import PatchSpec

Progress = Callable[[str, int, int], None]


def ensure_patch(model: GraspModel, spec: PatchSpec, progress: Progress | None = None) -> tuple[Any, dict[str, Any]]:
    """The qfaap policy's patch and where it came from (``cached``, ``fitted`` or ``file``), with
    its Q-ACC on held-out frames of ``spec.spec`` (the seeds after the fitting ones; recorded
    frames are split as ``qfaap fit`` splits them: :func:`graspaudit.scenes.split_scenes`)."""
    from graspaudit.qfaap.aqp import cache_patch, fit_patch, load_cached_patch, load_patch, patch_cache_path, q_acc, \
        random_patch
    from graspaudit.scenes import resolve_source, split_scenes

    def frames(train: bool) -> tuple[list[Observation], list[Observation]]:
        return split_scenes(spec.spec, spec.scenes, spec.test_scenes, spec.seed, where="scenario patch.spec",
                            train=train)

    test: list[Observation] | None = None
    if spec.source.endswith(".npz"):
        result, origin, path = load_patch(spec.source), "file", Path(spec.source)
    else:
        result = None if spec.source == "fit" else load_cached_patch(model)
        origin, path = "cached", patch_cache_path(model)
        if result is None and spec.source == "cache":
            raise BadInputError(f"model {model.name} has no AQP patch in {path.parent} (patch.source = 'cache')",
                                hint="fit one: graspaudit qfaap fit MODEL, or set patch.source = 'auto'")
        if result is None:
            if progress is not None:
                progress("fitting the AQP patch", 0, 1)
            train, test = frames(train=True)
            epochs = spec.epochs
            result = fit_patch(model, train, epochs=epochs, batches_per_epoch=spec.batches_per_epoch,
                               batch=spec.batch, lr=spec.lr, alpha=spec.alpha, beta=spec.beta, gamma=spec.gamma,
                               milestones=(int(round(epochs * 0.6)), int(round(epochs * 0.8))), seed=spec.seed)
            result.settings.update({"data": spec.spec, "fitted_by": "graspaudit scenario run"})
            origin = "fitted"
            cache_patch(model, result)
    if test is None:
        test = frames(train=False)[1]
    if resolve_source(spec.spec, where="scenario patch.spec").generated:
        first = spec.seed + spec.scenes
        held_out: dict[str, Any] = {"spec": spec.spec, "seeds": [first, first + spec.test_scenes - 1]}
    else:
        held_out = {"spec": spec.spec, "frames": len(test)}
    info = {"source": origin, "path": str(path), "channels": result.channels,
            "q_acc": round(q_acc(model, result, test, seed=spec.seed), 6),
            "q_acc_random_patch": round(q_acc(model, random_patch(model, spec.seed), test, seed=spec.seed), 6),
            "q_acc_frames": held_out,
            "settings": {k: v for k, v in result.settings.items() if k != "seconds"}}
    return result, info
