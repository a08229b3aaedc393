"""TorchScript archives carrying graspaudit metadata: models of any architecture.

The metadata is an extra file named ``graspaudit.json`` inside the archive (written with
``torch.jit.save(module, path, _extra_files={"graspaudit.json": ...})``, stored at
``<archive>/extra/graspaudit.json``)::

    {"graspaudit_metadata": 1,
     "name": "my-grasp-net",                      # optional
     "architecture": "free text",                 # optional, shown in reports
     "contract": {"channel_order": "DRGB", "input_size": [224, 224], ...}}

``contract`` takes the fields of :class:`graspaudit.contract.InputContract`. TorchScript
is compiled by torch's own interpreter from the archive: no Python code from the file
runs, and the graph is checked to hold only ``aten::`` and ``prim::`` operators.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from pathlib import Path
from typing import Any, Mapping

import torch

from graspaudit.contract import InputContract
from graspaudit.errors import BadInputError, ModelFormatError, UnsafeModelError
from graspaudit.models.adapter import GraspModel, ModelSource
from graspaudit.models.registry import LoadOptions

METADATA_NAME = "graspaudit.json"
METADATA_VERSION = 1
ALLOWED_NAMESPACES = ("aten::", "prim::")


def sniff(path: Path, head: bytes) -> bool:
    if not head.startswith(b"PK\x03\x04"):
        return False
    try:
        with zipfile.ZipFile(path) as zf:
            return any(n.endswith("/constants.pkl") or "/code/" in n for n in zf.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def read_metadata(path: Path) -> dict[str, Any] | None:
    """The archive's graspaudit metadata, or None if it has none."""
    try:
        with zipfile.ZipFile(path) as zf:
            hits = [n for n in zf.namelist() if n.endswith(f"/extra/{METADATA_NAME}")]
            if not hits:
                return None
            text = zf.read(hits[0]).decode("utf-8")
    except (zipfile.BadZipFile, OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"{path} is a damaged TorchScript archive ({exc})") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInputError(f"{path}: {METADATA_NAME} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("graspaudit_metadata") != METADATA_VERSION:
        raise BadInputError(f"{path}: {METADATA_NAME} must be an object with \"graspaudit_metadata\": "
                            f"{METADATA_VERSION}")
    return meta


def load(path: Path, options: LoadOptions, registry: Any) -> GraspModel:
    meta = read_metadata(path)
    if meta is None and not options.contract:
        raise ModelFormatError(
            f"{path} is a TorchScript archive without graspaudit metadata ({METADATA_NAME}), so its input "
            "contract is unknown",
            hint="re-export it with graspaudit.modelfile.torchscript.export (see docs/model-files.md), "
                 "or pass the contract with --modality and --input-size")
    contract_data = {**((meta or {}).get("contract") or {}), **options.contract}
    contract = InputContract.from_dict(contract_data, where=f"{path} {METADATA_NAME}")
    try:
        with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; users still ship it
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError) as exc:
        from graspaudit.modelfile import torch_error_line

        raise BadInputError(f"{path} is a damaged TorchScript archive ({torch_error_line(exc)[:200]})") from None
    foreign = sorted({n.kind() for n in module.inlined_graph.nodes()
                      if not n.kind().startswith(ALLOWED_NAMESPACES)})
    if foreign:
        raise UnsafeModelError(f"{path} calls operators outside aten/prim ({', '.join(foreign[:5])}), "
                               "which graspaudit does not run", globals_=foreign)
    source = ModelSource(str(path), "torchscript", "torchscript", None, None)
    name = str((meta or {}).get("name") or path.name)
    return GraspModel(module, contract, name=name, architecture=None, source=source,
                      arch_kwargs={"described_as": (meta or {}).get("architecture")})


def inspect(path: Path, registry: Any) -> dict[str, Any]:
    try:
        meta = read_metadata(path)
    except BadInputError as exc:
        return {"kind": "torchscript", "error": exc.one_line()}
    return {"kind": "torchscript", "metadata": meta}


def export(module: torch.nn.Module, contract: InputContract, path: str | Path, *, name: str | None = None,
           architecture: str | None = None, example: torch.Tensor | None = None) -> Path:
    """Save ``module`` as TorchScript with graspaudit metadata (scripted, or traced on ``example``)."""
    module = module.eval()
    warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated", category=DeprecationWarning)
    try:
        scripted = torch.jit.script(module) if example is None else torch.jit.trace(module, example)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds here
        raise BadInputError(f"cannot convert the model to TorchScript ({exc})",
                            hint="pass an example input to trace it instead") from None
    meta: Mapping[str, Any] = {"graspaudit_metadata": METADATA_VERSION, "name": name,
                               "architecture": architecture, "contract": contract.to_dict()}
    path = Path(path)
    torch.jit.save(scripted, str(path), _extra_files={METADATA_NAME: json.dumps(meta, indent=1)})
    return path
