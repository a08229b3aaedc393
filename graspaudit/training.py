"""Training grasp models on RGB-D frames with grasp rectangles (skumra/robotic-grasping targets).

Targets: quality 1 on the centre third of each rectangle's length, cos 2θ and sin 2θ
there, width = opening / ``width_scale``; loss: the sum of four smooth-L1 terms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from graspaudit.grasp import decode, rectangle_corners
from graspaudit.metric import grasp_correct, rectangle_angle
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation


@dataclass(frozen=True)
class Sample:
    """One training sample fitted to a model's input: tensors and rectangles in input pixels."""

    rgb: torch.Tensor | None  # 3×H×W in [0,1]
    depth_m: torch.Tensor | None  # 1×H×W metres
    rectangles: list[np.ndarray]


def to_sample(model: GraspModel, observation: Observation) -> Sample:
    rgb, depth, transform = model.prepare(observation.rgb, observation.depth_m)
    rects = [transform.corners_to_input(r) for r in observation.ground_truth.get("grasp_rectangles", [])]
    return Sample(None if rgb is None else rgb[0], None if depth is None else depth[0], rects)


def grasp_targets(rectangles: Sequence[np.ndarray], shape: tuple[int, int], width_scale: float) -> np.ndarray:
    """4×H×W float32 targets: quality, cos 2θ, sin 2θ, opening / width_scale."""
    quality = np.zeros(shape, np.float32)
    angle = np.zeros(shape, np.float32)
    width = np.zeros(shape, np.float32)
    for corners in rectangles:
        centre = corners.mean(axis=0)
        theta = rectangle_angle(corners)
        length = float(np.linalg.norm(corners[1] - corners[0]))
        jaw = float(np.linalg.norm(corners[2] - corners[1]))
        compact = rectangle_corners(centre[0], centre[1], theta, length / 3, jaw)
        mask = np.zeros(shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round(compact[:, ::-1]).astype(np.int32), 1)
        on = mask.astype(bool)
        quality[on], angle[on], width[on] = 1.0, theta, length
    return np.stack([quality, np.cos(2 * angle), np.sin(2 * angle),
                     np.clip(width, 0, width_scale) / width_scale]).astype(np.float32)


def grasp_loss(model: GraspModel, x: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    maps = model.forward(x)
    return sum(F.smooth_l1_loss(pred, targets[:, i:i + 1]) for i, pred in enumerate(maps))


def train(model: GraspModel, batches: Iterable[list[Sample]], steps: int, lr: float = 1e-3, seed: int = 0,
          progress: Callable[[int, float], None] | None = None) -> list[float]:
    """Adam on the four smooth-L1 losses for ``steps`` batches; returns the loss per step."""
    torch.manual_seed(seed)
    module = model.module.train()
    optimiser = torch.optim.Adam(module.parameters(), lr=lr)
    losses = []
    shape = model.contract.input_size
    for step, batch in zip(range(steps), batches):
        x = model.normalize(_stack(s.rgb for s in batch), _stack(s.depth_m for s in batch))
        targets = torch.from_numpy(np.stack([grasp_targets(s.rectangles, shape, model.contract.width_scale)
                                             for s in batch]))
        loss = grasp_loss(model, x, targets)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        value = loss.item()
        losses.append(value)
        if progress is not None:
            progress(step, value)
    module.eval()
    return losses


def accuracy(model: GraspModel, samples: Iterable[Sample]) -> float:
    """O-Acc: the share of samples whose top grasp is correct by the rectangle metric."""
    correct = total = 0
    for s in samples:
        x = model.normalize(None if s.rgb is None else s.rgb[None], None if s.depth_m is None else s.depth_m[None])
        with torch.inference_mode():
            decoded = decode(model.forward(x), model.contract.width_scale, top_k=1)
        total += 1
        correct += bool(decoded.grasps) and grasp_correct(decoded.grasps[0].corners, s.rectangles)
    return correct / total if total else float("nan")


def _stack(items: Iterable[torch.Tensor | None]) -> torch.Tensor | None:
    items = list(items)
    return None if items[0] is None else torch.stack(items)
