"""Grasp datasets on disk: Cornell, Jacquard and OCID-grasp readers, and a Cornell writer.

``open_dataset(DIR)`` recognises the layout from the files it holds (never from folder
names above it) and returns a lazy :class:`GraspDataset` of Observations whose
``ground_truth["grasp_rectangles"]`` are 4×2 (row, col) corners. See docs/datasets.md.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from graspaudit.datasets import cornell, jacquard, ocid
from graspaudit.datasets.base import BadSample, GraspDataset, Sample, walk
from graspaudit.datasets.cornell import CornellDataset, write_cornell
from graspaudit.datasets.jacquard import JacquardDataset
from graspaudit.datasets.ocid import OCIDDataset
from graspaudit.errors import BadInputError

#: the readers by format name, in the order detection reports them
READERS: dict[str, type[GraspDataset]] = {"cornell": CornellDataset, "jacquard": JacquardDataset, "ocid": OCIDDataset}
FORMATS = tuple(READERS)
ALIASES = {"ocid-grasp": "ocid", "ocid_grasp": "ocid", "ocidgrasp": "ocid"}
#: the formats ``graspaudit dataset synth --format`` can write
WRITERS = {"cornell": write_cornell}
LOOKED_FOR = ("Cornell (pcdNNNNcpos.txt beside pcdNNNNr.png), Jacquard (ID_grasps.txt beside ID_RGB.png), "
              "OCID-grasp (a folder with Annotations/*.txt and rgb/)")

__all__ = ["ALIASES", "FORMATS", "READERS", "WRITERS", "BadSample", "CornellDataset", "GraspDataset",
           "JacquardDataset", "OCIDDataset", "Sample", "detect_format", "open_dataset", "write_cornell"]


def open_dataset(path: str | Path, format: str | None = None, *, strict: bool = True,
                 **options: Any) -> GraspDataset:
    """The dataset in folder ``path``: its layout detected from its files, or ``format``
    (``cornell``, ``jacquard``, ``ocid``). Lists files only; images are read when iterated.
    ``options`` go to the reader (Jacquard: ``depth="perfect"|"stereo"``)."""
    root = _folder(path)
    name = detect_format(root) if format is None else canonical_format(format)
    reader = READERS[name]
    unknown = sorted(set(options) - set(reader.options))
    if unknown:
        known = ", ".join(reader.options) or "none"
        raise BadInputError(f"the {reader.title} reader has no option {unknown[0]!r}", hint=f"its options: {known}")
    return reader(root, strict=strict, **options)


def canonical_format(format: str) -> str:
    key = str(format).strip().lower()
    key = ALIASES.get(key, key)
    if key not in READERS:
        raise BadInputError(f"unknown dataset format {format!r}", hint=f"use one of: {', '.join(FORMATS)}")
    return key


def detect_format(path: str | Path) -> str:
    """The layout of the dataset in ``path`` from the files below it; BadInputError when it
    matches none (naming what was looked for and what was found) or more than one."""
    root = _folder(path)
    evidence: dict[str, Path] = {}
    extensions: Counter[str] = Counter()
    files = folders = 0
    for folder, dirnames, filenames in walk(root):
        folders += 1
        files += len(filenames)
        extensions.update(Path(n).suffix.lower() or "(none)" for n in filenames)
        for name, hit in (("cornell", cornell.signature(folder, filenames)),
                          ("jacquard", jacquard.signature(folder, filenames)),
                          ("ocid", ocid.signature(folder, dirnames))):
            if hit is not None:
                evidence.setdefault(name, hit)
    if len(evidence) == 1:
        return next(iter(evidence))
    if evidence:
        seen = "; ".join(f"{READERS[k].title} ({v})" for k, v in evidence.items())
        raise BadInputError(f"{root} holds files of more than one dataset layout: {seen}",
                            hint=f"name the format ({', '.join(FORMATS)}) or point at one dataset's folder")
    common = ", ".join(f"{n} {ext}" for ext, n in extensions.most_common(5))
    found = f"{files} file{'s' * (files != 1)} in {folders} folder{'s' * (folders != 1)}"
    if files:
        found += f" ({common})"
    raise BadInputError(f"{root} matches no grasp dataset layout: looked for {LOOKED_FOR}; found {found}",
                        hint=f"point at the dataset's root folder, or name the format ({', '.join(FORMATS)})")


def _folder(path: str | Path) -> Path:
    root = Path(path).expanduser()
    if not root.exists():
        raise BadInputError(f"dataset folder {root} does not exist", hint="check the path")
    if not root.is_dir():
        raise BadInputError(f"{root} is a file, not a dataset folder", hint="give the folder that holds the dataset")
    return root
