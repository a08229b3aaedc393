"""Built-in scene source: an MCAP recording (ROS 2 or Foxglove camera topics)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

from graspaudit.errors import BadInputError
from graspaudit.hookspecs import hookimpl
from graspaudit.observation import Observation, SceneSource

_TOPIC_KEYS = {"color_topic": "color", "depth_topic": "depth", "camera_info_topic": "camera_info",
               "ground_truth_topic": "ground_truth", "mask_topics": "masks"}
_KEYS = {"path", "validate", "tolerance_ms", *_TOPIC_KEYS}


def open_mcap(spec: dict[str, Any]) -> Iterator[Observation]:
    """``spec``: ``{"path": FILE}``, optionally ``color_topic``, ``depth_topic``, ``camera_info_topic``,
    ``ground_truth_topic``, ``mask_topics`` ({name: topic}), ``tolerance_ms`` and ``validate``."""
    from graspaudit.sources.mcap import DEFAULT_TOLERANCE_MS, McapTopics, read_mcap

    unknown = sorted(set(spec) - _KEYS)
    if unknown:
        raise BadInputError(f"the mcap scene source has no option {', '.join(map(repr, unknown))}",
                            hint=f"its options are {', '.join(sorted(_KEYS))}")
    if not spec.get("path"):
        raise BadInputError("the mcap scene source needs a path", hint="give the .mcap file")
    topics = McapTopics(**{field: spec[key] for key, field in _TOPIC_KEYS.items() if spec.get(key) is not None})
    tolerance = spec.get("tolerance_ms")
    return read_mcap(spec["path"], topics, validate=_flag(spec.get("validate", True)),
                     tolerance_ms=DEFAULT_TOLERANCE_MS if tolerance is None else tolerance)  # the reader checks it


def _flag(value: Any) -> bool:
    """``validate``: a bool from a plugin's spec, or ``true``/``false`` (``1``/``0``) as text."""
    if isinstance(value, str):
        if value.lower() not in ("true", "false", "1", "0"):
            raise BadInputError(f"the mcap scene source's validate is {value!r}", hint="give validate=true or false")
        return value.lower() in ("true", "1")
    return bool(value)


def claims_mcap(path: Path) -> bool:
    """An MCAP recording: the MCAP magic at the start, or a file named ``.mcap`` (so that a damaged
    recording gets the reader's account of what is wrong with it)."""
    from graspaudit.sources.mcap_read import MAGIC

    if not path.is_file():
        return False
    if path.suffix.lower() == ".mcap":
        return True
    try:
        with path.open("rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


MCAP = SceneSource("mcap", "an MCAP recording: ROS 2 sensor_msgs or Foxglove images, colour and depth "
                           "paired by timestamp (RealSense topics by default)", open_mcap, claims=claims_mcap,
                    options=("color_topic", "depth_topic", "camera_info_topic", "ground_truth_topic",
                             "tolerance_ms", "validate"))


@hookimpl
def register_scene_sources(register):
    register(MCAP)
