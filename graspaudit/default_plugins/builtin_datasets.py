"""Built-in scene source: a grasp dataset folder (Cornell, Jacquard, OCID-grasp)."""

from __future__ import annotations

from typing import Any, Iterator

from graspaudit.hookspecs import hookimpl
from graspaudit.observation import Observation, SceneSource


def open_dataset_source(spec: dict[str, Any]) -> Iterator[Observation]:
    """``spec``: ``{"path": DIR, "format": None or a format name, "strict": bool (default True),
    any reader option (e.g. Jacquard's "depth")}``; yields the samples one at a time."""
    from graspaudit.datasets import open_dataset

    options = {k: v for k, v in spec.items() if k not in ("path", "format", "strict") and v is not None}
    dataset = open_dataset(spec["path"], spec.get("format"), strict=spec.get("strict", True), **options)
    yield from dataset


DATASET = SceneSource(
    "dataset",
    "a grasp dataset folder: Cornell, Jacquard or OCID-grasp, its layout detected from its files",
    open_dataset_source)


@hookimpl
def register_scene_sources(register):
    register(DATASET)
