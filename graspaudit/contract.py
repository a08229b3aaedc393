"""The input contract a grasp model declares: what it reads and how its input is built."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from enum import Enum
from typing import Any, Mapping

from graspaudit.errors import BadInputError
from graspaudit.limits import check_limit


class Modality(str, Enum):
    """Which sensor channels a model reads."""

    RGBD = "rgbd"
    RGB = "rgb"
    DEPTH = "depth"

    @property
    def channels(self) -> int:
        return {"rgbd": 4, "rgb": 3, "depth": 1}[self.value]


#: default channel order per modality (skumra/robotic-grasping puts depth first)
DEFAULT_CHANNEL_ORDER = {Modality.RGBD: "DRGB", Modality.RGB: "RGB", Modality.DEPTH: "D"}

RGB_NORMS = ("image_mean", "dataset", "unit")
DEPTH_NORMS = ("image_mean_clip", "dataset", "raw")
FITS = ("center_crop", "resize", "crop_resize")
QUALITY_ACTIVATIONS = ("none", "sigmoid")
OUTPUT_LAYOUTS = ("tuple4", "stacked")
MISSING_DEPTH = ("inpaint", "zero")


@dataclass(frozen=True)
class InputContract:
    """How raw RGB (uint8) and depth (metres) become the tensor a model reads, and back.

    - ``channel_order``: letters D, R, G, B in tensor order, e.g. ``"DRGB"``.
    - ``input_size``: (height, width) of the network input.
    - ``rgb_norm``: ``image_mean`` (rgb/255 minus one scalar mean over the image, as
      GR-ConvNet does), ``dataset`` (per-channel (rgb/255 - mean)/std) or ``unit`` (rgb/255).
    - ``depth_norm``: ``image_mean_clip`` (clip(depth - mean, -clip, clip)), ``dataset``
      ((depth - mean)/std) or ``raw`` (metres).
    - ``width_scale``: the width map times this is the jaw opening in pixels (150 in
      GR-ConvNet and GG-CNN).
    - ``fit``: how a camera image of another size becomes ``input_size``: ``center_crop``
      (GR-ConvNet's camera path), ``resize``, or ``crop_resize`` (largest centred
      region of the input's aspect ratio, then resize).
    - ``quality_activation``: applied to the raw quality output (``none`` or ``sigmoid``).
    - ``output_layout``: the module returns four N×1×H×W tensors (``tuple4``, in the order
      quality, cos 2θ, sin 2θ, width) or one N×4×H×W tensor (``stacked``).
    - ``missing_depth``: how a depth pixel the camera could not measure (0, NaN) reaches the
      network: ``inpaint`` (filled from around it, as GG-CNN's and GR-ConvNet's camera paths
      do) or ``zero`` (0 m, as the camera recorded it, for models trained on raw RealSense
      depth). The scan pastes its depth-hole candidates the same way, so a trigger over a
      hole is not inpainted away for a model that sees holes.
    - ``peak_distance_px``: the minimum distance between quality peaks, which also keeps
      peaks that far from the border (20 in GR-ConvNet and GG-CNN at 224-300 px; models
      trained here at smaller sizes scale it down).
    """

    modality: Modality
    channel_order: str
    input_size: tuple[int, int]
    rgb_norm: str = "image_mean"
    depth_norm: str = "image_mean_clip"
    depth_clip: float = 1.0
    rgb_mean: tuple[float, float, float] | None = None
    rgb_std: tuple[float, float, float] | None = None
    depth_mean: float | None = None
    depth_std: float | None = None
    width_scale: float = 150.0
    fit: str = "center_crop"
    quality_activation: str = "none"
    output_layout: str = "tuple4"
    peak_distance_px: int = 20
    missing_depth: str = "inpaint"
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        order = self.channel_order.upper()
        object.__setattr__(self, "channel_order", order)
        object.__setattr__(self, "modality", Modality(self.modality))
        object.__setattr__(self, "input_size", tuple(int(v) for v in self.input_size))
        _check(sorted(order) == sorted(set(order)) and set(order) <= set("DRGB"),
               f"channel_order {order!r} must use each of the letters D, R, G, B at most once")
        expected = {Modality.RGBD: set("DRGB"), Modality.RGB: set("RGB"), Modality.DEPTH: {"D"}}
        _check(set(order) == expected[self.modality],
               f"channel_order {order!r} does not match modality {self.modality.value!r}")
        _check(len(self.input_size) == 2 and min(self.input_size) > 0,
               f"input_size {self.input_size!r} must be two positive integers (height, width)")
        for name, value, allowed in (("rgb_norm", self.rgb_norm, RGB_NORMS),
                                     ("depth_norm", self.depth_norm, DEPTH_NORMS),
                                     ("fit", self.fit, FITS),
                                     ("quality_activation", self.quality_activation, QUALITY_ACTIVATIONS),
                                     ("output_layout", self.output_layout, OUTPUT_LAYOUTS),
                                     ("missing_depth", self.missing_depth, MISSING_DEPTH)):
            _check(value in allowed, f"{name} {value!r} is not one of {', '.join(allowed)}")
        if self.uses_rgb and self.rgb_norm == "dataset":
            _check(self.rgb_mean is not None and self.rgb_std is not None,
                   "rgb_norm 'dataset' needs rgb_mean and rgb_std")
        if self.uses_depth and self.depth_norm == "dataset":
            _check(self.depth_mean is not None and self.depth_std is not None,
                   "depth_norm 'dataset' needs depth_mean and depth_std")
        _check(_finite(self.width_scale) and self.width_scale > 0, "width_scale must be a finite positive number")
        _check(_finite(self.depth_clip) and self.depth_clip > 0, "depth_clip must be a finite positive number")
        for name in ("depth_mean", "depth_std"):
            value = getattr(self, name)
            _check(value is None or _finite(value), f"{name} must be a finite number")
        for name in ("rgb_mean", "rgb_std"):
            value = getattr(self, name)
            _check(value is None or (len(value) == 3 and all(_finite(v) for v in value)),
                   f"{name} must be three finite numbers")
        for name in ("rgb_std", "depth_std"):
            value = getattr(self, name)
            _check(value is None or min(value if isinstance(value, tuple) else (value,)) > 0,
                   f"{name} must be positive")
        check_limit(self.input_size[0] * self.input_size[1], "image_pixels",
                    f"input_size {self.input_size[0]}x{self.input_size[1]}")
        _check(isinstance(self.peak_distance_px, int) and self.peak_distance_px >= 1,
               "peak_distance_px must be a positive integer")
        _check(2 * self.peak_distance_px < min(self.input_size),
               f"peak_distance_px {self.peak_distance_px} leaves no room for a peak in a "
               f"{self.input_size[0]}x{self.input_size[1]} input")

    @property
    def channels(self) -> int:
        return len(self.channel_order)

    @property
    def uses_rgb(self) -> bool:
        return "R" in self.channel_order

    @property
    def uses_depth(self) -> bool:
        return "D" in self.channel_order

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["modality"] = self.modality.value
        data["input_size"] = list(self.input_size)
        data["extra"] = dict(self.extra)
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "contract") -> "InputContract":
        """Build a contract from JSON-like data; unknown keys, wrong types and bad values are
        one-line errors naming the key (a contract comes from an untrusted file)."""
        if not isinstance(data, Mapping):
            raise BadInputError(f"{where}: the contract must be a JSON object, not {_kind(data)}")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(map(str, data)) - known)
        if unknown:
            raise BadInputError(f"{where}: unknown contract key(s) {', '.join(unknown)}",
                                hint=f"known keys: {', '.join(sorted(known))}")
        values = {key: _typed(key, value, where) for key, value in data.items()}
        if "modality" not in values and "channel_order" in values:
            values["modality"] = modality_of(values["channel_order"]).value
        if "modality" in values and "channel_order" not in values:
            values["channel_order"] = DEFAULT_CHANNEL_ORDER[_modality(values["modality"], where)]
        for key in ("modality", "input_size"):
            if key not in values:
                raise BadInputError(f"{where}: the contract lacks {key!r}")
        values["modality"] = _modality(values["modality"], where)
        try:
            return cls(**values)
        except BadInputError as exc:
            raise BadInputError(f"{where}: {exc.message}", hint=exc.hint) from None
        except (TypeError, ValueError) as exc:
            raise BadInputError(f"{where}: {exc}") from None

    def with_overrides(self, **changes: Any) -> "InputContract":
        changes = {k: v for k, v in changes.items() if v is not None}
        if "modality" in changes and "channel_order" not in changes:
            changes["channel_order"] = DEFAULT_CHANNEL_ORDER[Modality(changes["modality"])]
        return replace(self, **changes) if changes else self


def contract_data(value: Any, where: str) -> dict[str, Any]:
    """A contract read from an untrusted file (sidecar, metadata) as a dict to merge overrides
    into: null is empty, anything but a JSON object is a one-line error naming ``where``."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise BadInputError(f"{where}: the contract must be a JSON object, not {_kind(value)}",
                            hint="see docs/model-files.md for the contract's keys")
    return dict(value)


def modality_of(channel_order: str) -> Modality:
    """The modality a channel order implies."""
    if not isinstance(channel_order, str):
        raise BadInputError(f"channel_order must be a string of the letters D, R, G, B, not {_kind(channel_order)} "
                            f"{channel_order!r:.60}")
    order = set(channel_order.upper())
    if order == {"D"}:
        return Modality.DEPTH
    if order == set("RGB"):
        return Modality.RGB
    return Modality.RGBD


def _modality(value: Any, where: str) -> Modality:
    try:
        return Modality(str(value).lower().replace("-", ""))
    except ValueError:
        raise BadInputError(f"{where}: modality {value!r} is not one of rgbd, rgb, depth") from None


_ENUMS = {"rgb_norm": RGB_NORMS, "depth_norm": DEPTH_NORMS, "fit": FITS,
          "quality_activation": QUALITY_ACTIVATIONS, "output_layout": OUTPUT_LAYOUTS, "missing_depth": MISSING_DEPTH}
_NUMBERS = ("depth_clip", "width_scale", "depth_mean", "depth_std")


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null",
            int: "a number", float: "a number"}.get(type(value), type(value).__name__)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value: Any) -> bool:
    return _is_number(value) and math.isfinite(value)


def _typed(key: str, value: Any, where: str) -> Any:
    """One contract value with its JSON type checked (and lists made tuples)."""
    def wrong(expected: str) -> BadInputError:
        return BadInputError(f"{where}: contract key {key} must be {expected}, not {_kind(value)} {value!r:.60}")

    if key in ("modality", "channel_order") or key in _ENUMS:
        if not isinstance(value, (str, Modality)):
            raise wrong("a string")
        if key in _ENUMS and value not in _ENUMS[key]:
            raise BadInputError(f"{where}: contract key {key} = {value!r:.60} is not one of {', '.join(_ENUMS[key])}")
        return value
    if key == "input_size":
        if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(_is_number(v) for v in value)
                and all(float(v).is_integer() and v > 0 for v in value)):
            raise wrong("two positive integers [height, width]")
        return tuple(int(v) for v in value)
    if key == "peak_distance_px":
        if not (_is_number(value) and float(value).is_integer() and value >= 1):
            raise wrong("a positive integer")
        return int(value)
    if key in _NUMBERS:
        if value is None and key in ("depth_mean", "depth_std"):
            return None
        if not _finite(value):
            raise wrong("a finite number")
        return float(value)
    if key in ("rgb_mean", "rgb_std"):
        if value is None:
            return None
        if not (isinstance(value, (list, tuple)) and len(value) == 3 and all(_finite(v) for v in value)):
            raise wrong("three finite numbers")
        return tuple(float(v) for v in value)
    if key == "extra":
        if not isinstance(value, Mapping):
            raise wrong("an object")
        return dict(value)
    return value


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise BadInputError(message)
