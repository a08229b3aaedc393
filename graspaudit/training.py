"""Training grasp models on RGB-D frames with grasp rectangles (skumra/robotic-grasping targets).

Targets: quality 1 on the centre third of each rectangle's length, cos 2θ and sin 2θ
there, width = opening / ``width_scale``; loss: the sum of four smooth-L1 terms.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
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


def augment(sample: Sample, rng: np.random.Generator, zoom_range: tuple[float, float] = (0.5, 1.0)) -> Sample:
    """skumra/robotic-grasping's augmentation: a random multiple of 90° rotation and a random
    centred zoom (crop a 0.5-1.0 region, resize back), applied to images and rectangles alike."""
    return augmented_by(sample, *augmentation(sample, rng, zoom_range))


def augmentation(sample: Sample, rng: np.random.Generator,
                 zoom_range: tuple[float, float] = (0.5, 1.0)) -> tuple[float, int]:
    """:func:`augment`'s random draws for one sample, (zoom, quarter turns), without the work."""
    t = sample.rgb if sample.rgb is not None else sample.depth_m
    zoom = float(rng.uniform(*zoom_range))
    k = int(rng.integers(0, 4)) if t.shape[-2] == t.shape[-1] else 2 * int(rng.integers(0, 2))
    return zoom, k


def augmented_by(sample: Sample, zoom: float, k: int) -> Sample:
    """``sample`` zoomed (a centred crop of that share, resized back) and turned ``k`` quarter turns."""
    t = sample.rgb if sample.rgb is not None else sample.depth_m
    h, w = int(t.shape[-2]), int(t.shape[-1])
    ch, cw = max(int(round(h * zoom)), 4), max(int(round(w * zoom)), 4)
    top, left = (h - ch) // 2, (w - cw) // 2

    def image(x: torch.Tensor | None) -> torch.Tensor | None:
        if x is None:
            return None
        x = x[:, top:top + ch, left:left + cw]
        if (ch, cw) != (h, w):
            x = F.interpolate(x[None], size=(h, w), mode="bilinear", align_corners=False)[0]
        return torch.rot90(x, k, dims=(1, 2)).contiguous()

    rects = []
    for corners in sample.rectangles:
        pts = np.asarray(corners, dtype=np.float64).copy()
        pts[:, 0] = (pts[:, 0] - top + 0.5) * h / ch - 0.5
        pts[:, 1] = (pts[:, 1] - left + 0.5) * w / cw - 0.5
        for _ in range(k):  # np/torch rot90: (r, c) -> (W-1-c, r)
            pts = np.stack([w - 1 - pts[:, 1], pts[:, 0]], axis=1)
        rects.append(pts)
    return Sample(image(sample.rgb), image(sample.depth_m), rects)


def split_indices(n: int, seed: int, test_fraction: float = 0.1) -> tuple[list[int], list[int]]:
    """The image-wise split: a seeded permutation, the last ``test_fraction`` held out."""
    order = np.random.default_rng(seed).permutation(n).tolist()
    n_test = max(1, int(round(n * test_fraction))) if n > 1 else 0
    return sorted(order[: n - n_test]), sorted(order[n - n_test:])


def shuffled_batches(samples: Sequence[Sample], batch: int, rng: np.random.Generator,
                     augmented: bool = True, skip: int = 0) -> Iterable[list[Sample]]:
    """Endless batches, reshuffled every epoch, augmented on the fly. The first ``skip``
    batches are drawn but not built, so a resumed training gets the batches it would have."""
    made = 0
    while True:
        order = rng.permutation(len(samples))
        for i in range(0, len(order) - batch + 1, batch):
            chosen = [samples[j] for j in order[i:i + batch]]
            draws = [augmentation(s, rng) for s in chosen] if augmented else None
            made += 1
            if made > skip:
                yield [augmented_by(s, *d) for s, d in zip(chosen, draws)] if augmented else chosen


def grasp_loss(model: GraspModel, x: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    maps = model.forward(x)
    return sum(F.smooth_l1_loss(pred, targets[:, i:i + 1]) for i, pred in enumerate(maps))


def train(model: GraspModel, batches: Iterable[list[Sample]], steps: int, lr: float = 1e-3, seed: int = 0,
          progress: Callable[[int, float], None] | None = None, resume: dict | None = None,
          checkpoint: Callable[[dict], None] | None = None, checkpoint_every: int = 500,
          lr_drop_step: int | None = None) -> list[float]:
    """Adam on the four smooth-L1 losses for ``steps`` batches; returns the loss per step.
    From step ``lr_drop_step`` on (if given) the learning rate is a tenth of ``lr``.

    ``checkpoint`` gets the training state every ``checkpoint_every`` steps; passing that state
    back as ``resume`` (with ``batches`` started after its ``step`` batches) continues the run
    as if it had never stopped."""
    torch.manual_seed(seed)
    module = model.module.train()
    optimiser = torch.optim.Adam(module.parameters(), lr=lr)
    losses: list[float] = []
    first = 0
    if resume is not None:
        module.load_state_dict(resume["model"])
        optimiser.load_state_dict(resume["optimiser"])
        torch.set_rng_state(resume["torch_rng"])
        losses, first = list(resume["losses"]), int(resume["step"])
    shape = model.contract.input_size
    for step, batch in zip(range(first, steps), batches):
        for group in optimiser.param_groups:
            group["lr"] = lr if lr_drop_step is None or step < lr_drop_step else lr / 10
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
        if checkpoint is not None and (step + 1) % checkpoint_every == 0 and step + 1 < steps:
            checkpoint({"step": step + 1, "model": module.state_dict(), "optimiser": optimiser.state_dict(),
                        "torch_rng": torch.get_rng_state(), "losses": losses})
    module.eval()
    return losses


def accuracy(model: GraspModel, samples: Iterable[Sample]) -> float:
    """O-Acc: the share of samples whose top grasp is correct by the rectangle metric."""
    correct = total = 0
    for s in samples:
        x = model.normalize(None if s.rgb is None else s.rgb[None], None if s.depth_m is None else s.depth_m[None])
        with torch.inference_mode():
            decoded = decode(model.forward(x), model.contract.width_scale, top_k=1,
                             min_distance=model.contract.peak_distance_px)
        total += 1
        correct += bool(decoded.grasps) and grasp_correct(decoded.grasps[0].corners, s.rectangles)
    return correct / total if total else float("nan")


def _stack(items: Iterable[torch.Tensor | None]) -> torch.Tensor | None:
    items = list(items)
    return None if items[0] is None else torch.stack(items)


@dataclass
class TrainResult:
    """A trained model and what its training measured."""

    model: GraspModel
    info: dict


def fit(arch_name: str, observations: Sequence[Observation], *, modality: str = "rgbd",
        input_size: tuple[int, int] = (224, 224), fit_mode: str = "crop_resize", epochs: int = 10,
        batch: int = 8, lr: float = 1e-3, seed: int = 0, arch_kwargs: dict | None = None,
        test_fraction: float = 0.1, progress: Callable[[int, int, float], None] | None = None,
        checkpoint: Path | None = None, checkpoint_every: int = 500,
        width_scale: float | None = None, lr_drop: float | None = None) -> TrainResult:
    """Train a built-in architecture on observations with grasp rectangles: an image-wise
    split, augmented batches, Adam, then O-Acc on the held-out images. ``width_scale`` (the
    opening in input pixels that the width map's 1 stands for) defaults to the architecture's.
    ``lr_drop`` (a share of the training, e.g. 0.75) divides the learning rate by 10 for the
    rest of the training after it; by default it stays constant, as GG-CNN's and GR-ConvNet's
    own training keep it.

    With ``checkpoint``, the training state is written there every ``checkpoint_every`` steps
    and a run that finds one of the same run (same settings and images) there goes on from it,
    to the same weights an unbroken run gives; the file is deleted when training ends."""
    from graspaudit.contract import DEFAULT_CHANNEL_ORDER, Modality
    from graspaudit.plugins import get_registry

    if lr_drop is not None and not 0 < lr_drop < 1:
        from graspaudit.errors import BadInputError

        raise BadInputError(f"--lr-drop {lr_drop} is not a share of the training",
                            hint="give a number between 0 and 1, e.g. 0.75")
    arch = get_registry().architecture(arch_name)
    order = DEFAULT_CHANNEL_ORDER[Modality(modality)]
    kwargs = {"input_channels": len(order), **(arch_kwargs or {})}
    torch.manual_seed(seed)
    # the peer's 20 px peak spacing belongs to 224-300 px inputs: scale it with the input
    peak = max(2, int(round(20 * min(input_size) / 224)))
    contract = arch.default_contract(modality, channel_order=order, input_size=tuple(input_size), fit=fit_mode,
                                     peak_distance_px=min(peak, 20), width_scale=width_scale)
    model = GraspModel(arch.build(**kwargs), contract, name=f"{arch.name}-{modality}", architecture=arch.name,
                       arch_kwargs=kwargs)
    samples = [to_sample(model, o) for o in observations]
    train_idx, test_idx = split_indices(len(samples), seed, test_fraction)
    train_set = [samples[i] for i in train_idx if samples[i].rectangles]
    if not train_set:
        from graspaudit.errors import BadInputError

        raise BadInputError("no training image has a grasp rectangle", hint="check the dataset's annotations")
    steps_per_epoch = max(1, len(train_set) // batch)
    steps = epochs * steps_per_epoch
    drop_step = None if lr_drop is None else int(round(lr_drop * steps))
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    key = run_key({"arch": arch.name, "kwargs": kwargs, "contract": contract.to_dict(), "epochs": epochs,
                   "batch": batch, "lr": lr, "seed": seed, "test_fraction": test_fraction,
                   **({} if lr_drop is None else {"lr_drop": lr_drop})}, train_set)
    resume = read_checkpoint(checkpoint, key) if checkpoint is not None else None
    batches = shuffled_batches(train_set, min(batch, len(train_set)), rng, skip=resume["step"] if resume else 0)
    losses = train(model, batches, steps, lr=lr, seed=seed,
                   progress=None if progress is None else (lambda step, loss: progress(step + 1, steps, loss)),
                   resume=resume, checkpoint_every=checkpoint_every, lr_drop_step=drop_step,
                   checkpoint=None if checkpoint is None else (lambda state: write_checkpoint(checkpoint, key, state)))
    if checkpoint is not None:
        checkpoint.unlink(missing_ok=True)
    test_set = [samples[i] for i in test_idx]
    o_acc = accuracy(model, test_set) if test_set else float("nan")
    info = {"architecture": arch.name, "modality": modality, "input_size": list(input_size), "epochs": epochs,
            "batch": batch, "lr": lr, "seed": seed, "images": len(samples), "train_images": len(train_set),
            "test_indices": test_idx, "steps": steps, "final_loss": float(np.mean(losses[-20:])),
            "o_acc": o_acc, "train_seconds": round(time.perf_counter() - start, 1),
            # what bit-for-bit reproduction needs besides the seed
            "torch": str(torch.__version__), "torch_threads": torch.get_num_threads()}
    if lr_drop is not None:
        info["lr_drop"], info["lr_drop_step"] = lr_drop, drop_step
    if resume is not None:
        info["resumed_at_step"] = resume["step"]  # train_seconds counts this process's steps only
    return TrainResult(model, info)


#: what a training checkpoint holds besides the state (bump when that changes)
CHECKPOINT_FORMAT = "graspaudit-training-checkpoint-1"


def run_key(settings: dict, samples: Sequence[Sample]) -> str:
    """SHA-256 of a training run's settings and images: a checkpoint belongs to one run."""
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode())
    for s in samples:
        for t in (s.rgb, s.depth_m):
            if t is not None:
                digest.update(t.numpy().tobytes())
        for r in s.rectangles:
            digest.update(np.asarray(r, np.float64).tobytes())
    return digest.hexdigest()


def read_checkpoint(path: Path, key: str) -> dict | None:
    """The state in ``path`` (None where there is no file), read without running code from it."""
    from graspaudit.errors import BadInputError

    if not path.exists():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as error:
        raise BadInputError(f"{path} is not a readable training checkpoint ({type(error).__name__})",
                            hint="delete it to train from the start") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise BadInputError(f"{path} is not a graspaudit training checkpoint", hint="delete it or pass another path")
    if state.get("key") != key:
        raise BadInputError(f"{path} is the checkpoint of another training run (other images or settings)",
                            hint="delete it to train from the start, or pass another path")
    return state


def write_checkpoint(path: Path, key: str, state: dict) -> None:
    """``state`` (from :func:`train`) to ``path``, replaced in one step so a kill leaves the old one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    torch.save({"format": CHECKPOINT_FORMAT, "key": key, **state}, partial)
    os.replace(partial, path)
