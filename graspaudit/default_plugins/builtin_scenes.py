"""Built-in scene source: an RGB image file and a depth file."""

from __future__ import annotations

from typing import Any, Iterator

from graspaudit.errors import BadInputError
from graspaudit.hookspecs import hookimpl
from graspaudit.imaging import read_depth, read_rgb
from graspaudit.observation import Observation, SceneSource


def open_files(spec: dict[str, Any]) -> Iterator[Observation]:
    """``spec``: ``{"rgb": PATH or None, "depth": PATH or None}``, at least one of them."""
    if not (spec.get("rgb") or spec.get("depth")):
        raise BadInputError("the files scene source reads an RGB file and a depth file, not one path",
                            hint="graspaudit predict MODEL --rgb FILE --depth FILE")
    rgb = read_rgb(spec["rgb"]) if spec.get("rgb") else None
    depth = read_depth(spec["depth"]) if spec.get("depth") else None
    yield Observation(rgb, depth, meta={"source": "files", **{k: str(v) for k, v in spec.items() if v}})


FILES = SceneSource("files", "an RGB image (PNG/JPEG) and a depth image (float TIFF in m, 16-bit PNG in mm, .npy)",
                    open_files)


@hookimpl
def register_scene_sources(register):
    register(FILES)
