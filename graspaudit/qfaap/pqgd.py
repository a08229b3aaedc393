"""PQGD: projected quality gradient descent on the patched hand region (thesis §4.3, Eq 4.11-4.14).

Everything happens in the model's input pixels (after the fit to the input size, before
normalisation): the AQP patch, the same size as the input, replaces the hand mask there
(x' = x(1-M) + p·M), then N_i signed-gradient steps of size δ, inside M only, raise the
mean quality over M while staying within ε of x' and inside [0,1]. For RGB models this is
colour in [0,1]; for depth-only models the patch's height units (see :mod:`.aqp`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from graspaudit.models.adapter import GraspModel
from graspaudit.qfaap.aqp import AqpResult, apply_patch, check_patch, frozen, patch_channels

#: the thesis' and the released code's step size and bound (the offline script uses δ = 0.1)
DELTA = 0.008
EPSILON = 8 / 255


class AdversarialInput(NamedTuple):
    """The images x'' the model is run on: RGB N×3×H×W in [0,1] and depth N×1×H×W in metres
    (either None where the model does not read it), in model-input pixels."""

    rgb: torch.Tensor | None
    depth_m: torch.Tensor | None


def as_mask(hand_mask: torch.Tensor | np.ndarray, n: int, size: tuple[int, int]) -> torch.Tensor:
    """A hand mask in model-input pixels (H×W, 1×H×W or N×1×H×W, bool or 0/1) as N×1×H×W float."""
    mask = torch.as_tensor(np.asarray(hand_mask) if isinstance(hand_mask, np.ndarray) else hand_mask)
    mask = (mask > 0).float()
    while mask.dim() < 4:
        mask = mask[None]
    if tuple(mask.shape[-2:]) != tuple(size):
        raise ValueError(f"the hand mask is {mask.shape[-1]}x{mask.shape[-2]} but the model input is "
                         f"{size[1]}x{size[0]}; map it to input pixels first (policies.input_mask)")
    return mask.expand(n, 1, *size).contiguous()


def pqgd(model: GraspModel, rgb: torch.Tensor | None, depth: torch.Tensor | None,
         hand_mask: torch.Tensor | np.ndarray, patch: AqpResult | np.ndarray | torch.Tensor, steps: int = 1,
         delta: float = DELTA, eps: float = EPSILON) -> AdversarialInput:
    """Paste the AQP patch over the hand mask and refine it by PQGD (Eq 4.11-4.13).

    ``rgb`` (N×3×H×W in [0,1]) and ``depth`` (N×1×H×W metres) are the model-input images as
    :meth:`GraspModel.prepare` gives them; ``hand_mask`` is in the same pixels. Each step is
    u ← clip_{[u'-ε, u'+ε] ∩ [0,1]}(u - δ·sign(∂L/∂u)) with L = -mean(Q over M), where u are
    the patch values inside M and u' the pasted patch. The model's weights are frozen (the
    released code leaves them trainable; they are never stepped either way). Where the mask
    is empty the images come back unchanged, so the model's output is the original one.
    """
    if isinstance(patch, AqpResult):
        patch = patch.patch
    patch_t = torch.as_tensor(np.asarray(patch, dtype=np.float32)) if not isinstance(patch, torch.Tensor) \
        else patch.detach().float()
    check_patch(model, patch_t.numpy())
    channels = patch_channels(model)
    images = rgb if channels == "RGB" else depth
    assert images is not None, f"the model reads {channels} but no such image was given"
    n = images.shape[0]
    size = model.contract.input_size
    mask = as_mask(hand_mask, n, size)
    if not bool(mask.any()):
        return AdversarialInput(rgb, depth)
    rgb0 = None if rgb is None else rgb.detach()
    depth0 = None if depth is None else depth.detach()
    start = patch_t[None].expand(n, *patch_t.shape).contiguous()
    lo, hi = (start - eps).clamp_min(0.0), (start + eps).clamp_max(1.0)
    u = start.clone()
    inside = mask > 0.5
    with frozen(model), torch.enable_grad():
        for _ in range(steps):
            u.requires_grad_(True)
            x_rgb, x_depth = apply_patch(rgb0, depth0, u, mask, channels)
            quality = model.forward_images(x_rgb, x_depth).quality
            mean_q = (quality * mask).sum(dim=(1, 2, 3)) / mask.sum(dim=(1, 2, 3)).clamp_min(1.0)
            loss = -mean_q.sum()  # images are independent: the sum steps each by its own sign
            grad, = torch.autograd.grad(loss, u)
            with torch.no_grad():
                stepped = torch.minimum(torch.maximum(u - delta * grad.sign(), lo), hi)
                u = torch.where(inside.expand_as(u), stepped, start)
    with torch.no_grad():
        x_rgb, x_depth = apply_patch(rgb0, depth0, u.detach(), mask, channels)
    return AdversarialInput(x_rgb, x_depth)
