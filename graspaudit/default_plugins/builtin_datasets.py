"""Built-in scene source: a grasp dataset folder (Cornell, Jacquard, OCID-grasp)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from graspaudit.errors import BadInputError
from graspaudit.hookspecs import hookimpl
from graspaudit.observation import SceneSource


def open_dataset_source(spec: dict[str, Any]):
    """``spec``: ``{"path": DIR, "format": None or a format name, "strict": bool (default True),
    any reader option (e.g. Jacquard's "depth")}``; the dataset, indexable and read image by image."""
    from graspaudit.datasets import open_dataset

    if not spec.get("path"):
        raise BadInputError("the dataset scene source needs a folder", hint="give dataset:DIR")
    options = {k: v for k, v in spec.items() if k not in ("path", "format", "strict") and v is not None}
    return open_dataset(spec["path"], spec.get("format"), strict=spec.get("strict", True), **options)


def claims_folder(path: Path) -> bool:
    """A folder: the dataset reader detects its layout from the files (and says what it found
    where it matches none); a plugin that reads folders of its own is asked first."""
    return path.is_dir()


DATASET = SceneSource(
    "dataset",
    "a grasp dataset folder: Cornell, Jacquard or OCID-grasp, its layout detected from its files",
    open_dataset_source, claims=claims_folder)


@hookimpl
def register_scene_sources(register):
    register(DATASET)
