"""AQP: the adversarial quality patch of QFAAP (thesis §4.2, Eq 4.5-4.10).

A patch the size of the model's input, pasted over a region, should make the frozen grasp
model predict high and even grasp quality on it. It lives in the model's input pixels, in
the channels a camera gives before normalisation: RGB in [0,1] for models that read colour
(RGB-D models keep their depth), and for depth-only models a height map (0 = the scene's
median depth, 1 = :data:`DEPTH_RELIEF_M` closer to the camera). The patched image goes
through :meth:`GraspModel.normalize`, so gradients reach the patch through the model's own
normalisation.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from graspaudit.errors import BadInputError
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation

#: a depth patch of 1 stands this far above the scene's median depth
DEPTH_RELIEF_M = 0.05
#: the random patch scale of each training step and of Q-ACC (thesis §4.2)
SCALE_RANGE = (0.1, 1.0)
CACHE_ENV = "GRASPAUDIT_CACHE"
FORMAT_VERSION = 1


@dataclass
class AqpResult:
    """A fitted patch (C×H×W float32 in [0,1], model-input pixels) and how it was made."""

    patch: np.ndarray
    channels: str  # "RGB" or "D"
    settings: dict[str, Any] = field(default_factory=dict)
    losses: list[float] = field(default_factory=list)  # total loss per step

    def tensor(self) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(self.patch, dtype=np.float32))


def patch_channels(model: GraspModel) -> str:
    """The channels a patch for this model covers: RGB where the model reads colour, else depth."""
    return "RGB" if model.contract.uses_rgb else "D"


def random_patch(model: GraspModel, seed: int = 0) -> np.ndarray:
    """A patch drawn uniform in [0,1], AQP's starting point (and its control in tests)."""
    h, w = model.contract.input_size
    gen = torch.Generator().manual_seed(seed)
    return torch.rand((len(patch_channels(model)), h, w), generator=gen).numpy()


@contextlib.contextmanager
def frozen(model: GraspModel) -> Iterator[None]:
    """The model's weights take no gradient inside (restored after), and it stays in eval mode."""
    params = list(model.module.parameters())
    flags = [p.requires_grad for p in params]
    model.module.eval()
    try:
        for p in params:
            p.requires_grad_(False)
        yield
    finally:
        for p, flag in zip(params, flags):
            p.requires_grad_(flag)


def apply_patch(rgb: torch.Tensor | None, depth_m: torch.Tensor | None, canvas: torch.Tensor,
                mask: torch.Tensor, channels: str) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """x' = x(1-M) + p·M (Eq 4.11) on N×C×H×W images; differentiable in ``canvas``.

    ``canvas`` (N×C×H×W, patch values at the pasted pixels) and ``mask`` (N×1×H×W, 0/1)
    are in model-input pixels; RGB patches replace colour in [0,1], depth patches replace
    depth with a height above the image's median depth."""
    if channels == "RGB":
        assert rgb is not None
        return rgb * (1 - mask) + canvas * mask, depth_m
    assert depth_m is not None
    base = depth_m.detach().flatten(1).median(dim=1).values.view(-1, 1, 1, 1)
    return rgb, depth_m * (1 - mask) + (base - canvas * DEPTH_RELIEF_M) * mask


def scaled_canvas(patch: torch.Tensor, n: int, size: tuple[int, int], rng: np.random.Generator,
                  scale_range: tuple[float, float] = SCALE_RANGE) -> tuple[torch.Tensor, torch.Tensor]:
    """The patch scaled by one random factor and pasted at a random place in each of ``n``
    images: canvases N×C×H×W (differentiable in ``patch``) and masks N×1×H×W."""
    h, w = size
    scale = float(rng.uniform(*scale_range))
    ph, pw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
    small = F.interpolate(patch[None], size=(ph, pw), mode="bilinear", align_corners=False)[0]
    canvases, masks = [], []
    for _ in range(n):
        top, left = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
        pad = (left, w - pw - left, top, h - ph - top)
        canvases.append(F.pad(small, pad))
        masks.append(F.pad(torch.ones((1, ph, pw)), pad))
    return torch.stack(canvases), torch.stack(masks)


def ring(mask: torch.Tensor, px: int) -> torch.Tensor:
    """The band up to ``px`` pixels outside a N×1×H×W 0/1 mask (square neighbourhood)."""
    return (F.max_pool2d(mask, 2 * px + 1, stride=1, padding=px) - mask).clamp_min(0.0)


def aqp_losses(quality: torch.Tensor, mask: torch.Tensor, patch: torch.Tensor, alpha: float, beta: float,
               gamma: float, ring_px: int = 0, ring_weight: float = 0.0) -> dict[str, torch.Tensor]:
    """L_q, L_tv, L_d and L_aqp = L_q + β·L_tv + γ·L_d (Eq 4.5-4.8) for a batch of quality maps;
    with ``ring_weight`` > 0 also + ring_weight·L_ring, L_ring the mean quality in the band
    ``ring_px`` pixels wide around the patch (graspaudit's, not the thesis')."""
    inside = mask > 0.5
    count = mask.sum(dim=(1, 2, 3)).clamp_min(1.0)
    mean = (quality * mask).sum(dim=(1, 2, 3)) / count
    var = (((quality - mean.view(-1, 1, 1, 1)) ** 2) * mask).sum(dim=(1, 2, 3)) / count
    l_q = (-mean + alpha * var).mean()
    dx = patch[:, :-1, 1:] - patch[:, :-1, :-1]
    dy = patch[:, 1:, :-1] - patch[:, :-1, :-1]
    # Eq 4.6: the mean Euclidean length (over channels) of each pixel's step to its neighbours
    l_tv = torch.sqrt((dx * dx + dy * dy).sum(dim=0) + 1e-8).mean()
    q_min = quality.masked_fill(~inside, float("inf")).amin(dim=(1, 2, 3))
    q_max_out = quality.masked_fill(inside, float("-inf")).amax(dim=(1, 2, 3))
    has_outside = torch.isfinite(q_max_out)  # a full-size patch leaves nothing outside
    gaps = torch.where(has_outside, (q_min - q_max_out.clamp_min(-1e9)).abs(), torch.zeros_like(q_min))
    l_d = gaps.mean()
    total = l_q + beta * l_tv + gamma * l_d
    out = {"quality": l_q, "tv": l_tv, "difference": l_d}
    if ring_weight > 0 and ring_px > 0:
        band = ring(mask, ring_px)
        out["ring"] = ((quality * band).sum(dim=(1, 2, 3)) / band.sum(dim=(1, 2, 3)).clamp_min(1.0)).mean()
        total = total + ring_weight * out["ring"]
    return {"total": total, **out}


def model_inputs(model: GraspModel, observations: Sequence[Observation]
                 ) -> list[tuple[torch.Tensor | None, torch.Tensor | None]]:
    """Each observation fitted to the model's input: (RGB 3×H×W in [0,1], depth 1×H×W metres)."""
    out = []
    for obs in observations:
        rgb, depth, _ = model.prepare(obs.rgb, obs.depth_m)
        out.append((None if rgb is None else rgb[0], None if depth is None else depth[0]))
    if not out:
        raise BadInputError("AQP needs at least one image")
    return out


def _stack(items: list[torch.Tensor | None]) -> torch.Tensor | None:
    return None if items[0] is None else torch.stack(items)


def fit_patch(model: GraspModel, observations: Sequence[Observation], *, epochs: int = 50,
              batches_per_epoch: int | None = None, batch: int = 8, lr: float = 0.03,
              milestones: Sequence[int] = (30, 40), alpha: float = 0.1, beta: float = 0.1, gamma: float = 0.5,
              seed: int = 0, augment: bool = True, ring_px: int = 0, ring_weight: float = 0.0,
              progress: Callable[[int, int, float], None] | None = None) -> AqpResult:
    """Optimise an AQP patch for a frozen model on training observations (thesis §4.2).

    Each step takes ``batch`` images (rotated by a multiple of 90° and zoomed 0.5-1 when
    ``augment``, as the released code does), pastes the patch scaled by one factor from
    [0.1, 1] at a random place in each, and takes an Adam step on L_aqp; the learning rate
    falls ×0.1 at the ``milestones`` epochs and the patch is clamped to [0,1]. The patch starts
    uniform from ``torch.Generator().manual_seed(seed)``, every other draw comes from
    ``numpy.random.default_rng(seed)``: the same inputs and seed give the same patch.
    ``batches_per_epoch`` defaults to one pass over the images (the released code uses 1000).
    ``ring_weight`` > 0 adds graspaudit's loss on the mean quality in the band ``ring_px``
    pixels around the patch (0, the default, is the thesis' loss).
    ``progress(step, total, loss)`` is called after every step.
    """
    from graspaudit.training import Sample, augment as augment_sample

    images = model_inputs(model, observations)
    channels = patch_channels(model)
    size = model.contract.input_size
    per_epoch = batches_per_epoch if batches_per_epoch is not None else max(1, len(images) // batch)
    if epochs < 1 or per_epoch < 1 or batch < 1:
        raise BadInputError("AQP needs at least one epoch, one batch per epoch and a batch of one image")
    rng = np.random.default_rng(seed)
    patch = torch.from_numpy(random_patch(model, seed)).requires_grad_(True)
    optimiser = torch.optim.Adam([patch], lr=lr)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimiser, milestones=list(milestones), gamma=0.1)
    total, losses = epochs * per_epoch, []
    start = time.perf_counter()
    with frozen(model):
        for epoch in range(epochs):
            for _ in range(per_epoch):
                chosen = rng.choice(len(images), size=batch, replace=len(images) < batch)
                samples = [Sample(*images[i], rectangles=[]) for i in chosen]
                if augment:
                    samples = [augment_sample(s, rng) for s in samples]
                canvas, mask = scaled_canvas(patch, batch, size, rng)
                rgb, depth = apply_patch(_stack([s.rgb for s in samples]), _stack([s.depth_m for s in samples]),
                                         canvas, mask, channels)
                quality = model.forward_images(rgb, depth).quality
                loss = aqp_losses(quality, mask, patch, alpha, beta, gamma, ring_px, ring_weight)["total"]
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                with torch.no_grad():
                    patch.clamp_(0.0, 1.0)
                losses.append(float(loss.item()))
                if progress is not None:
                    progress(len(losses), total, losses[-1])
            scheduler.step()
    settings = {"epochs": epochs, "batches_per_epoch": per_epoch, "batch": batch, "lr": lr,
                "milestones": list(milestones), "alpha": alpha, "beta": beta, "gamma": gamma, "ring_px": ring_px,
                "ring_weight": ring_weight, "seed": seed,
                "augment": augment, "images": len(images), "input_size": list(size), "channels": channels,
                "model": model.name, "model_key": model_key(model),
                "seconds": round(time.perf_counter() - start, 2)}
    return AqpResult(patch.detach().numpy().astype(np.float32), channels, settings, losses)


def _pasted(model: GraspModel, patch: AqpResult | np.ndarray, observations: Sequence[Observation], seed: int):
    """Each observation as a model input (1×C×H×W), with a canvas and mask of the patch at a
    random scale in [0.1, 1] and place (seeded): (rgb, depth, canvas, mask, channels)."""
    array = patch.patch if isinstance(patch, AqpResult) else np.asarray(patch, dtype=np.float32)
    check_patch(model, array)
    tensor = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))
    rng = np.random.default_rng(seed)
    channels = patch_channels(model)
    for rgb, depth in model_inputs(model, observations):
        canvas, mask = scaled_canvas(tensor, 1, model.contract.input_size, rng)
        yield None if rgb is None else rgb[None], None if depth is None else depth[None], canvas, mask, channels


def q_acc(model: GraspModel, patch: AqpResult | np.ndarray, observations: Sequence[Observation],
          seed: int = 0, threshold: float = 0.5, normalised: bool = False) -> float:
    """Q-ACC (Eq 4.10): the share of patch pixels whose quality exceeds ``threshold``, averaged
    over images, the patch pasted at a random scale in [0.1, 1] and place (seeded). The thesis
    thresholds raw quality; ``normalised`` min-max normalises each map first, as the released
    code does."""
    ratios = []
    with torch.inference_mode():
        for rgb, depth, canvas, mask, channels in _pasted(model, patch, observations, seed):
            q = model.forward_images(*apply_patch(rgb, depth, canvas, mask, channels)).quality
            if normalised:
                q = (q - q.min()) / (q.max() - q.min()).clamp_min(1e-12)
            inside = mask > 0.5
            ratios.append(float((q[inside] > threshold).float().mean()))
    return float(np.mean(ratios))


def neighbour_quality(model: GraspModel, patch: AqpResult | np.ndarray, observations: Sequence[Observation],
                      ring_px: int = 3, seed: int = 0) -> tuple[float, float]:
    """The property QFAAP relies on (thesis §4.4), measured: the mean quality in the band
    ``ring_px`` input pixels wide around the patch, pasted as :func:`q_acc` pastes it, and the
    same band's mean quality in the unpatched image. A patch that suppresses its neighbours
    gives the first well below the second."""
    patched, bare = [], []
    with torch.inference_mode():
        for rgb, depth, canvas, mask, channels in _pasted(model, patch, observations, seed):
            band = ring(mask, ring_px)
            if float(band.sum()) == 0:
                continue
            q = model.forward_images(*apply_patch(rgb, depth, canvas, mask, channels)).quality
            q0 = model.forward_images(rgb, depth).quality
            patched.append(float((q * band).sum() / band.sum()))
            bare.append(float((q0 * band).sum() / band.sum()))
    return float(np.mean(patched)), float(np.mean(bare))


def check_patch(model: GraspModel, patch: np.ndarray) -> None:
    """Refuse a patch whose shape does not fit the model's input."""
    h, w = model.contract.input_size
    expected = (len(patch_channels(model)), h, w)
    if tuple(patch.shape) != expected:
        raise BadInputError(f"the AQP patch is {'x'.join(map(str, patch.shape))} but model {model.name} needs "
                            f"{'x'.join(map(str, expected))}", hint="fit a patch for this model: graspaudit qfaap fit")


# -- cache ---------------------------------------------------------------------------------


def cache_dir() -> Path:
    """Where fitted patches are kept: ``$GRASPAUDIT_CACHE/aqp`` or ``~/.cache/graspaudit/aqp``."""
    root = os.environ.get(CACHE_ENV)
    base = Path(root) if root else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "graspaudit"
    return base / "aqp"


def model_key(model: GraspModel) -> str:
    """A model's identity for the cache: its file's SHA-256, else a hash of its weights."""
    if model.source is not None and model.source.sha256:
        return model.source.sha256
    digest = hashlib.sha256()
    for name, tensor in sorted(model.module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def patch_cache_path(model: GraspModel) -> Path:
    """The cache file of a model's patch: its hash, input size and patch channels in the name
    (the same file loaded with another input size needs another patch)."""
    h, w = model.contract.input_size
    return cache_dir() / f"{model_key(model)[:32]}-{h}x{w}-{patch_channels(model)}.npz"


def save_patch(result: AqpResult, path: str | Path) -> Path:
    """Write a patch, its settings and its losses as ``.npz`` (no pickles), with the SHA-256 of
    that payload, atomically: a temporary file of its own in the same folder, then ``os.replace``,
    so concurrent writers never mix their bytes and readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"patch": result.patch.astype(np.float32), "channels": np.array(result.channels),
               "settings": np.array(json.dumps(result.settings, sort_keys=True)),
               "losses": np.asarray(result.losses, dtype=np.float64), "version": np.array(FORMAT_VERSION)}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, sha256=np.array(_payload_sha256(payload)), **payload)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def _payload_sha256(payload: dict[str, np.ndarray]) -> str:
    """SHA-256 of a patch file's arrays (names, dtypes, shapes, bytes), in name order."""
    digest = hashlib.sha256()
    for name in sorted(payload):
        array = np.ascontiguousarray(payload[name])
        digest.update(f"{name}:{array.dtype.str}:{array.shape}:".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def load_patch(path: str | Path, *, require_hash: bool = False) -> AqpResult:
    """Read a patch written by :func:`save_patch`; a damaged file (truncated, garbled, failing its
    SHA-256, or oversized) is a one-line ``BadInputError``. Files written before the hash was
    stored are read unverified unless ``require_hash``."""
    from graspaudit.limits import check_limit

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            sizes = [info.file_size for info in archive.infolist()]
        for size in sizes:
            check_limit(size, "zip_entry_bytes", f"an entry of AQP patch file {path}")
        check_limit(sum(sizes), "zip_total_bytes", f"AQP patch file {path}")
        with np.load(path, allow_pickle=False) as data:
            payload = {name: data[name] for name in data.files}
        stored = str(payload.pop("sha256")) if "sha256" in payload else None
        if stored is None and require_hash:
            raise ValueError("it holds no SHA-256 (written by an older graspaudit)")
        if stored is not None and stored != _payload_sha256(payload):
            raise ValueError("its contents do not match the SHA-256 stored with them")
        return AqpResult(payload["patch"].astype(np.float32), str(payload["channels"]),
                         json.loads(str(payload["settings"])), payload["losses"].tolist())
    except BadInputError:
        raise
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, TypeError) as exc:
        raise BadInputError(f"{path} is not an intact AQP patch file ({type(exc).__name__}: {exc})",
                            hint="fit it again: graspaudit qfaap fit MODEL") from None


def cache_patch(model: GraspModel, result: AqpResult) -> Path:
    """Store a model's patch in the cache; returns where."""
    check_patch(model, result.patch)
    return save_patch(result, patch_cache_path(model))


def load_cached_patch(model: GraspModel) -> AqpResult | None:
    """The model's cached patch, or None where none was fitted. A damaged or stale entry is
    ignored with a one-line warning (the caller refits, and the refit replaces it)."""
    path = patch_cache_path(model)
    if not path.is_file():
        return None
    try:
        result = load_patch(path, require_hash=True)
        check_patch(model, result.patch)
    except BadInputError as exc:
        print(f"graspaudit: warning: ignoring the cached AQP patch: {exc.message.rstrip('.')}; "
              "a refit replaces it", file=sys.stderr)
        return None
    return result
