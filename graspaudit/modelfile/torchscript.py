"""TorchScript archives carrying graspaudit metadata: models of any architecture.

The metadata is an extra file named ``graspaudit.json`` inside the archive (written with
``torch.jit.save(module, path, _extra_files={"graspaudit.json": ...})``, stored at
``<archive>/extra/graspaudit.json``)::

    {"graspaudit_metadata": 1,
     "name": "my-grasp-net",                      # optional
     "architecture": "free text",                 # optional, shown in reports
     "contract": {"channel_order": "DRGB", "input_size": [224, 224], ...}}

``contract`` takes the fields of :class:`graspaudit.contract.InputContract`.

An archive's code is the adversary's: graspaudit decides from the archive before any of it
runs (:mod:`graspaudit.modelfile.ts_archive` reads the zip within the limits and its pickles
statically, :mod:`graspaudit.modelfile.ts_code` holds every method of every class to an
allowlist of pure tensor operations), then loads and runs a rebuilt copy of the checked
entries only in a sandboxed worker process (:mod:`graspaudit.modelfile.sandbox`,
:mod:`graspaudit.modelfile.ts_remote`). ``--trust-model-code`` loads it in-process instead.
"""

from __future__ import annotations

import io
import json
import warnings
import zipfile
from pathlib import Path
from typing import Any, Mapping

import torch

from graspaudit.contract import InputContract
from graspaudit.errors import BadInputError, ModelFormatError, UnsafeModelError
from graspaudit.models.adapter import GraspModel, ModelSource
from graspaudit.modelfile.ts_archive import Archive, check_pickles, read_archive
from graspaudit.modelfile.ts_code import check_sources
from graspaudit.modelfile.ts_remote import ModelPassError, ModelRunner, RemoteModule
from graspaudit.models.registry import LoadOptions

METADATA_NAME = "graspaudit.json"
METADATA_VERSION = 1


def sniff(path: Path, head: bytes) -> bool:
    if not head.startswith(b"PK\x03\x04"):
        return False
    try:
        with zipfile.ZipFile(path) as zf:
            return any(n.endswith("/constants.pkl") or "/code/" in n for n in zf.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def read_metadata(path: Path, archive: Archive | None = None) -> dict[str, Any] | None:
    """The archive's graspaudit metadata, or None if it has none."""
    archive = archive or read_archive(path)
    raw = archive.extra(METADATA_NAME)
    if raw is None:
        return None
    try:
        meta = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadInputError(f"{path}: {METADATA_NAME} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("graspaudit_metadata") != METADATA_VERSION:
        raise BadInputError(f"{path}: {METADATA_NAME} must be an object with \"graspaudit_metadata\": "
                            f"{METADATA_VERSION}")
    return meta


def check_archive(path: Path) -> Archive:
    """The archive, read and judged statically: UnsafeModelError (exit 4) naming the first
    refused operations or methods, BadInputError (exit 3) for a damaged one."""
    archive = read_archive(path)
    try:
        report = check_sources(archive.code())
    except (SyntaxError, ValueError, RecursionError) as exc:
        raise BadInputError(f"{path} is a damaged TorchScript archive (its code does not parse: "
                            f"{str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__})") from None
    if report.refused:
        shown = "; ".join(str(f) for f in report.refused[:3])
        more = f" and {len(report.refused) - 3} more" if len(report.refused) > 3 else ""
        raise UnsafeModelError(f"{path} is TorchScript whose code graspaudit does not run: {shown}{more}",
                               hint="only pure tensor operations are allowed (docs/model-files.md)",
                               globals_=sorted({f.what for f in report.refused}))
    check_pickles(archive, report.classes)
    return archive


def load(path: Path, options: LoadOptions, registry: Any) -> GraspModel:
    archive = read_archive(path) if options.trust_code else check_archive(path)
    meta = read_metadata(path, archive)
    if meta is None and not options.contract:
        raise ModelFormatError(
            f"{path} is a TorchScript archive without graspaudit metadata ({METADATA_NAME}), so its input "
            "contract is unknown",
            hint="re-export it with graspaudit.modelfile.torchscript.export (see docs/model-files.md), "
                 "or pass the contract with --modality and --input-size")
    contract_data = {**((meta or {}).get("contract") or {}), **options.contract}
    contract = InputContract.from_dict(contract_data, where=f"{path} {METADATA_NAME}")
    name = str((meta or {}).get("name") or path.name)
    module = _load_trusted(path, archive) if options.trust_code else _load_sandboxed(path, archive, contract, name)
    source = ModelSource(str(path), "torchscript", "torchscript", None, None)
    return GraspModel(module, contract, name=name, architecture=None, source=source,
                      arch_kwargs={"described_as": (meta or {}).get("architecture")})


def _load_sandboxed(path: Path, archive: Archive, contract: InputContract, name: str) -> torch.nn.Module:
    """A RemoteModule for the checked archive, calibrated on a blank input and probed on a
    noisy one (a model that loops on real input shows it here, not mid-audit)."""
    runner = ModelRunner(archive.rebuilt(), name)
    shape = (1, contract.channels, *contract.input_size)
    blank = torch.zeros(shape)
    noisy = torch.rand(shape, generator=torch.Generator().manual_seed(0)) * 2.0 - 1.0
    try:
        for x in (blank, noisy):
            runner.run(x, grad=False)
    except ModelPassError as exc:
        runner.close()
        raise BadInputError(f"model {name} rejects a {'x'.join(map(str, shape))} input ({contract.channel_order}) "
                            f"as its contract states: {exc.message}",
                            hint="check --modality/--input-size against what the model was trained on") from None
    except BaseException:
        runner.close()
        raise
    return RemoteModule(runner)


def _load_trusted(path: Path, archive: Archive) -> torch.nn.Module:
    """torch.jit.load in this process, for --trust-model-code (the user vouches for the file)."""
    try:
        with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; users still ship it
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.load(io.BytesIO(archive.rebuilt()), map_location="cpu")
    except (RuntimeError, ValueError) as exc:
        from graspaudit.modelfile import torch_error_line

        raise BadInputError(f"{path} is a damaged TorchScript archive ({torch_error_line(exc)[:200]})") from None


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
