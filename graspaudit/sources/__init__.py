"""Scene sources that read recordings (MCAP) into Observations, and write them back."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence


def recorded(path: str | Path) -> Sequence[Any]:
    """The Observations of an MCAP recording (a list) or of a grasp dataset folder (the
    dataset itself: indexable, read image by image), whichever ``path`` is."""
    path = Path(path)
    if path.suffix.lower() == ".mcap":
        from graspaudit.sources.mcap import read_mcap

        return list(read_mcap(path))
    from graspaudit.datasets import open_dataset

    return open_dataset(path)
