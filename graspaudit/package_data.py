"""graspaudit's package data (graspaudit/data/) as files on disk, however the package is installed."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

_extracted: Path | None = None


def package_file(*parts: str) -> Path:
    """A file of graspaudit's package data as a path on disk: the file itself where the package
    is a folder (a checkout, a wheel installed), else (a zip on ``sys.path``) a copy of it under
    one temporary folder of this process, with the file's name kept, so that a sidecar copied
    the same way sits beside its model."""
    global _extracted
    item = resources.files("graspaudit").joinpath(*parts)
    if isinstance(item, Path):
        return item
    if _extracted is None:
        import atexit
        import shutil
        import tempfile

        _extracted = Path(tempfile.mkdtemp(prefix="graspaudit-data-"))
        atexit.register(shutil.rmtree, _extracted, ignore_errors=True)
    target = _extracted.joinpath(*parts)
    if not target.is_file() and item.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(item.read_bytes())
    return target
