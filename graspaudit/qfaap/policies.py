"""Grasp policies: plain callables that pick one grasp from a frame while a hand is in view.

A policy is ``policy(model, observation, hand_mask) -> PolicyResult``: ``hand_mask`` is a
bool H×W mask in camera-image pixels (None or empty: no hand in view), the result holds
the grasp in camera-image pixels, the final quality map and the time taken, so Original,
SZ, DSZ, Decay and QFAAP swap in one experiment loop (vgn's ``grasp_plan_fn``). Policies are
registered by name through the plugin hook ``register_grasp_policies`` as :class:`GraspPolicy`
records, the built-ins too (``graspaudit/default_plugins/builtin_policies.py``);
:data:`POLICIES` is the read-only view of them by name that scenarios select from, and
:func:`register_policy` adds one from a script.

Masks are mapped to the model's input pixels (any overlap counts) and every zone is
measured there. Suppression is applied to the raw quality before the usual filtering
(thesis Eq 4.14), and the filtered map is zeroed again inside the zone, so the blur
cannot lift a peak back into it. The grasp is the strongest peak as
:func:`graspaudit.grasp.detect_grasps` finds it, so ``original`` equals
:meth:`GraspModel.predict`'s top grasp; where no peak passes its threshold (0.2), the
argmax of the pixels left, so a policy returns a grasp whenever any pixel is allowed
(the thesis' policies always grasp; check ``grasp.quality`` before acting on it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import cv2
import numpy as np
import torch

from graspaudit import plugins
from graspaudit.errors import BadInputError
from graspaudit.grasp import (Decoded, Grasp, GraspMaps, ImageGrasp, Prediction, RawMaps, detect_grasps,
                              post_process)
from graspaudit.imaging import FitTransform, fit_image
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.qfaap.aqp import AqpResult, load_cached_patch, patch_cache_path
from graspaudit.qfaap.pqgd import DELTA, EPSILON, pqgd

#: the released code dilates the hand mask with a 3x3 max-pool before zeroing
QFAAP_DILATE_PX = 1
DSZ_DILATE_PX = 10
DECAY_DILATE_PX = 15
DECAY_MAX_FACTOR = 0.8
#: PQGD iterations on the robot (thesis §4.3: 1 on datasets, 5 on the robot)
QFAAP_STEPS = 5


@dataclass(frozen=True)
class PolicyResult:
    """One policy decision: the grasp (camera-image and model-input pixels; None where no
    peak is left), the final quality map and suppression weights (model-input pixels: 1
    untouched, 0 excluded), the fit transform and the seconds it took."""

    policy: str
    grasp: ImageGrasp | None
    input_grasp: Grasp | None
    quality: np.ndarray
    weight: np.ndarray
    transform: FitTransform
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def zone(self) -> np.ndarray:
        """Model-input pixels the policy excluded (weight 0)."""
        return self.weight <= 0


Policy = Callable[[GraspModel, Observation, "np.ndarray | None"], PolicyResult]


@dataclass(frozen=True)
class GraspPolicy:
    """A registered grasp policy: ``plan(model, observation, hand_mask) -> PolicyResult`` under
    ``name`` (what scenario files select it by), with a one-line description."""

    name: str
    description: str
    plan: Policy
    plugin: str = "graspaudit"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"a grasp policy needs a name, not {self.name!r}")
        if not callable(self.plan):
            raise TypeError(f"grasp policy {self.name!r}: plan must be callable, not {type(self.plan).__name__}")


#: the registered policies' callables by name (read-only; every plugin's, the built-ins included)
POLICIES: Mapping[str, Policy] = plugins.RegistryView("grasp_policies", "plan")


def register_policy(name: str, fn: Policy, *, replace: bool = False, description: str = "") -> Policy:
    """Add a policy under ``name`` from a script or notebook (a package uses the
    ``register_grasp_policies`` hook); a name already registered is a ``ValueError``, unless it
    came from an earlier ``register_policy`` and ``replace=True``. Returns ``fn``."""
    plugins.register_runtime("grasp_policies", GraspPolicy(name, description or f"{name} (register_policy)", fn),
                             replace=replace)
    return fn


def get_policy(name: str) -> Policy:
    """A registered policy by name."""
    table = plugins.get_registry().grasp_policies
    try:
        return table[name.lower()].plan
    except KeyError:
        raise BadInputError(f"no grasp policy named {name!r}",
                            hint=f"known: {', '.join(sorted(table))} ('graspaudit plugins' lists what each plugin "
                                 "registers)") from None


# -- masks in model-input pixels -----------------------------------------------------------


def input_mask(hand_mask: np.ndarray | None, transform: FitTransform, size: tuple[int, int]) -> np.ndarray:
    """A camera-image mask in model-input pixels: a pixel is in if any of its footprint is."""
    if hand_mask is None:
        return np.zeros(size, bool)
    mask = np.asarray(hand_mask).astype(bool)
    if mask.shape != tuple(transform.source_shape):
        raise BadInputError(f"the hand mask is {mask.shape[1]}x{mask.shape[0]} but the image is "
                            f"{transform.source_shape[1]}x{transform.source_shape[0]}")
    return fit_image(mask.astype(np.float32), transform, size) > 0


def dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """Grow a mask by ``px`` pixels with a square (Chebyshev) kernel; 1 px is a 3x3 max-pool."""
    if px <= 0:
        return mask.copy()
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def distance_to(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (pixels) of every pixel to the nearest mask pixel (0 inside)."""
    if not mask.any():
        return np.full(mask.shape, np.inf, np.float32)
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


# -- deciding ------------------------------------------------------------------------------


def decide(model: GraspModel, raw: RawMaps, weight: np.ndarray | None, transform: FitTransform) -> tuple[
        Prediction, np.ndarray]:
    """Scale the raw quality by ``weight`` (None: untouched), filter, zero the filtered map where
    the weight is 0, and take the strongest peak; where no peak passes the peak threshold, the
    argmax of the pixels left (away from the border). Returns the prediction and the weights."""
    arrays = {name: t[0, 0].detach().cpu().numpy() for name, t in raw._asdict().items()}
    quality = arrays["quality"] if weight is None else arrays["quality"] * weight
    maps = post_process(quality, arrays["cos2"], arrays["sin2"], arrays["width"], model.contract.width_scale)
    if weight is not None and (weight <= 0).any():
        maps = GraspMaps(np.where(weight <= 0, np.float32(0), maps.quality), maps.angle, maps.width_px)
    full = np.ones(maps.quality.shape, np.float32) if weight is None else weight.astype(np.float32)
    border = model.contract.peak_distance_px
    grasps = detect_grasps(maps, top_k=1, min_distance=border)
    if not grasps:  # no peak above the threshold: the argmax of what is left (Eq 4.14)
        allowed = full > 0
        allowed[:border], allowed[-border:], allowed[:, :border], allowed[:, -border:] = False, False, False, False
        if allowed.any():
            row, col = np.unravel_index(int(np.argmax(np.where(allowed, maps.quality, -np.inf))), allowed.shape)
            opening = float(maps.width_px[row, col])
            grasps = [Grasp(int(row), int(col), float(maps.angle[row, col]), opening, opening / 2,
                            float(maps.quality[row, col]))]
    return Prediction.from_raw(Decoded(arrays, maps, grasps), transform), full


def _result(name: str, prediction: Prediction, weight: np.ndarray, start: float, **info: Any) -> PolicyResult:
    return PolicyResult(name, prediction.image_grasps[0] if prediction.image_grasps else None,
                        prediction.grasps[0] if prediction.grasps else None, prediction.maps.quality, weight,
                        prediction.transform, time.perf_counter() - start, info)


def _forward(model: GraspModel, observation: Observation):
    rgb, depth, transform = model.prepare(observation.rgb, observation.depth_m)
    with torch.inference_mode():
        raw = model.forward_images(rgb, depth)
    return rgb, depth, transform, raw


def zone_policy(name: str, weights: Callable[[np.ndarray], np.ndarray]) -> Policy:
    """A policy that runs the model unchanged and scales its raw quality by ``weights(mask)``
    (mask and weights in model-input pixels); no hand in view gives the original grasp."""

    def policy(model: GraspModel, observation: Observation, hand_mask: np.ndarray | None) -> PolicyResult:
        start = time.perf_counter()
        _, _, transform, raw = _forward(model, observation)
        mask = input_mask(hand_mask, transform, model.contract.input_size)
        weight = weights(mask) if mask.any() else None
        prediction, full = decide(model, raw, weight, transform)
        return _result(name, prediction, full, start, mask_px=int(mask.sum()))

    policy.__name__ = policy.__qualname__ = name
    policy.__doc__ = f"The {name} grasp policy (see graspaudit.qfaap.policies)."
    return policy


def original(model: GraspModel, observation: Observation, hand_mask: np.ndarray | None = None) -> PolicyResult:
    """The model's own top grasp; the hand mask is ignored (the thesis' Original)."""
    start = time.perf_counter()
    _, _, transform, raw = _forward(model, observation)
    prediction, full = decide(model, raw, None, transform)
    return _result("original", prediction, full, start)


def sz_weights(dilate_px: int = QFAAP_DILATE_PX) -> Callable[[np.ndarray], np.ndarray]:
    """Zero inside the mask grown by ``dilate_px`` (Original-SZ)."""
    return lambda mask: (~dilate(mask, dilate_px)).astype(np.float32)


def dsz_weights(dilate_px: int = DSZ_DILATE_PX) -> Callable[[np.ndarray], np.ndarray]:
    """Zero within ``dilate_px`` (Euclidean) of the mask (Original-DSZ)."""
    return lambda mask: (distance_to(mask) > dilate_px).astype(np.float32)


def decay_weights(dilate_px: int = DECAY_DILATE_PX, max_factor: float = DECAY_MAX_FACTOR
                  ) -> Callable[[np.ndarray], np.ndarray]:
    """Zero inside the mask; in the ring up to ``dilate_px`` away a factor rising linearly from 0
    at the mask's edge to ``max_factor`` at the ring's outer edge; 1 beyond (Original-Decay)."""

    def weights(mask: np.ndarray) -> np.ndarray:
        dist = distance_to(mask)
        ring = max_factor * np.clip(dist / dilate_px, 0.0, 1.0)
        return np.where(dist > dilate_px, 1.0, np.where(mask, 0.0, ring)).astype(np.float32)

    return weights


def qfaap_policy(patch: AqpResult | np.ndarray | None = None, *, steps: int = QFAAP_STEPS, delta: float = DELTA,
                 eps: float = EPSILON, dilate_px: int = QFAAP_DILATE_PX, name: str = "qfaap") -> Policy:
    """QFAAP (thesis Eq 4.11-4.14): the AQP patch over the hand, ``steps`` PQGD steps, the quality
    zeroed inside the mask grown by ``dilate_px``, the strongest peak of the rest. ``patch``
    None: the model's cached patch (``graspaudit qfaap fit``). No hand in view: the original grasp."""
    cached: dict[str, tuple[float, AqpResult]] = {}

    def patch_for(model: GraspModel) -> AqpResult | np.ndarray:
        if patch is not None:
            return patch
        path = patch_cache_path(model)
        mtime = path.stat().st_mtime if path.is_file() else -1.0
        key = str(path)
        if key not in cached or cached[key][0] != mtime:
            found = load_cached_patch(model)
            if found is None:
                raise BadInputError(f"model {model.name} has no AQP patch in {path.parent}",
                                    hint="fit one first: graspaudit qfaap fit MODEL")
            cached[key] = (mtime, found)
        return cached[key][1]

    def policy(model: GraspModel, observation: Observation, hand_mask: np.ndarray | None) -> PolicyResult:
        start = time.perf_counter()
        rgb, depth, transform = model.prepare(observation.rgb, observation.depth_m)
        mask = input_mask(hand_mask, transform, model.contract.input_size)
        if not mask.any():  # nothing to protect: the original model, untouched
            with torch.inference_mode():
                raw = model.forward_images(rgb, depth)
            prediction, full = decide(model, raw, None, transform)
            return _result(name, prediction, full, start, mask_px=0, pqgd_steps=0)
        adversarial = pqgd(model, rgb, depth, torch.from_numpy(mask), patch_for(model), steps=steps, delta=delta,
                           eps=eps)
        with torch.inference_mode():
            raw = model.forward_images(adversarial.rgb, adversarial.depth_m)
        prediction, full = decide(model, raw, (~dilate(mask, dilate_px)).astype(np.float32), transform)
        return _result(name, prediction, full, start, mask_px=int(mask.sum()), pqgd_steps=steps,
                       adversarial=adversarial)

    policy.__name__ = policy.__qualname__ = name
    policy.__doc__ = qfaap_policy.__doc__
    return policy
