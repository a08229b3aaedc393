"""The torch-pickle model formats: graspaudit's own files, state dicts, whole-model pickles.

All three are read by the restricted unpickler (zip or legacy container alike); which
one a file is follows from what it holds, never from its name.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping

import torch

from graspaudit.contract import InputContract, contract_data, modality_of
from graspaudit.errors import BadInputError, ModelFormatError
from graspaudit.modelfile.safepickle import TRUST_HINT, ModuleRecord
from graspaudit.modelfile.torchpickle import PickleContents, is_legacy_pickle, load_torch_pickle, zip_data_pkl
from graspaudit.modelfile.torchcheck import check_same_weights
from graspaudit.models.adapter import GraspModel, ModelSource
from graspaudit.models.registry import Architecture, LoadOptions

NATIVE_KEY = "graspaudit_model"
NATIVE_VERSION = 1
CHECKPOINT_KEYS = ("state_dict", "model_state_dict", "model", "net", "weights")


def sniff(path: Path, head: bytes) -> bool:
    if head.startswith(b"PK\x03\x04"):
        try:
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
        except (zipfile.BadZipFile, OSError):
            return True  # a damaged zip: let the loader say what is wrong with it
        is_script = any(n.endswith("/constants.pkl") or "/code/" in n for n in names)
        return zip_data_pkl(names) is not None and not is_script
    return is_legacy_pickle(head)


def module_classes(registry: Any) -> frozenset[str]:
    names: set[str] = set()
    for arch in registry.architectures.values():
        names.update(arch.legacy_classes)
        names.update(arch.legacy_helpers)
    return frozenset(names)


def read(path: Path, registry: Any) -> PickleContents:
    """The file's contents by graspaudit's bounded reading, refused unless torch.load reads the
    same tensors (graspaudit.modelfile.torchcheck)."""
    classes = module_classes(registry)
    contents = load_torch_pickle(str(path), classes)
    check_same_weights(str(path), contents.obj, classes)
    return contents


def classify(obj: Any) -> str:
    """``native``, ``whole-model`` or ``state_dict``: what a torch pickle holds."""
    if isinstance(obj, dict) and obj.get(NATIVE_KEY) is not None:
        return "native"
    if isinstance(obj, ModuleRecord):
        return "whole-model"
    if _state_dict_of(obj) is not None:
        return "state_dict"
    return "unknown"


def load(path: Path, options: LoadOptions, registry: Any) -> GraspModel:
    if options.trust_code:
        return _load_trusted(path, options, registry)
    contents = read(path, registry)
    kind = classify(contents.obj)
    if kind == "native":
        arch_name, kwargs, contract_data, state = _native_fields(contents.obj, path)
        arch = registry.architecture(arch_name)
        contract = InputContract.from_dict({**contract_data, **options.contract}, where=str(path))
        name = str(contents.obj.get("name") or path.name)
    elif kind == "whole-model":
        record: ModuleRecord = contents.obj
        arch = _arch_for_class(record.qualname, registry, path)
        state = record.state_dict()
        kwargs = arch.infer_kwargs(state, record)
        contract = _default_contract(arch, kwargs, options)
        name = path.name
    elif kind == "state_dict":
        state = _state_dict_of(contents.obj)
        arch_name, sidecar = _arch_from_options(path, options)
        arch = registry.architecture(arch_name)
        kwargs = {**arch.infer_kwargs(state, None), **sidecar.get("arch_kwargs", {}), **options.arch_kwargs}
        contract_data = {**sidecar.get("contract", {}), **options.contract}
        contract = _default_contract(arch, kwargs, LoadOptions(contract=contract_data))
        name = path.name
    else:
        raise ModelFormatError(f"{path} is a torch pickle but holds {type(contents.obj).__name__}, "
                               "not a model, a state dict or a graspaudit model file")
    module = _build(arch, kwargs, state, path)
    source = ModelSource(str(path), f"torch-pickle ({contents.container})", kind, None, None,
                         pickle_globals=tuple(contents.globals))
    return GraspModel(module, contract, name=name, architecture=arch.name, arch_kwargs=kwargs, source=source)


def inspect(path: Path, registry: Any) -> dict[str, Any]:
    """What the file holds, read as :func:`load` reads it; a refusal raises."""
    contents = read(path, registry)
    info: dict[str, Any] = {"kind": classify(contents.obj), "container": contents.container,
                            "pickle_globals": contents.globals}
    if isinstance(contents.obj, ModuleRecord):
        info["class"] = contents.obj.qualname
    return info


def save_native(model: GraspModel, path: str | Path, info: Mapping[str, Any] | None = None) -> Path:
    """Save a built-in-architecture model in graspaudit's own format (a torch zip of
    plain data: tensors, numbers and strings, loadable with ``weights_only=True``)."""
    if model.architecture is None:
        raise BadInputError(f"model {model.name} has no built-in architecture; export it as TorchScript instead")
    path = Path(path)
    torch.save({NATIVE_KEY: NATIVE_VERSION, "name": model.name, "architecture": model.architecture,
                "arch_kwargs": dict(model.arch_kwargs), "contract": model.contract.to_dict(),
                "info": dict(info or {}), "state_dict": model.module.state_dict()}, path)
    return path


def _native_fields(obj: dict, path: Path) -> tuple[str, dict, dict, Mapping[str, Any]]:
    if obj.get(NATIVE_KEY) != NATIVE_VERSION:
        raise ModelFormatError(f"{path} is graspaudit model format v{obj.get(NATIVE_KEY)}; this graspaudit "
                               f"reads v{NATIVE_VERSION}", hint="upgrade graspaudit")
    for key in ("architecture", "contract", "state_dict"):
        if key not in obj:
            raise ModelFormatError(f"{path} is a graspaudit model file without {key!r} (damaged?)")
    return str(obj["architecture"]), dict(obj.get("arch_kwargs") or {}), dict(obj["contract"]), obj["state_dict"]


def _state_dict_of(obj: Any) -> Mapping[str, torch.Tensor] | None:
    if isinstance(obj, dict) and obj and all(isinstance(k, str) for k in obj):
        if all(isinstance(v, torch.Tensor) for v in obj.values()):
            return obj
        for key in CHECKPOINT_KEYS:
            inner = obj.get(key)
            if isinstance(inner, dict) and inner and all(isinstance(v, torch.Tensor) for v in inner.values()):
                return inner
    return None


def _arch_for_class(qualname: str, registry: Any, path: Path) -> Architecture:
    for arch in registry.architectures.values():
        if qualname in arch.legacy_classes:
            return arch
    raise ModelFormatError(f"{path} is a whole-model pickle of {qualname}, which is a part, not a whole model")


def _arch_from_options(path: Path, options: LoadOptions) -> tuple[str, dict[str, Any]]:
    sidecar: dict[str, Any] = {}
    candidates = [options.sidecar] if options.sidecar else [path.with_name(path.name + ".json")]
    for candidate in candidates:
        if candidate is not None and Path(candidate).is_file():
            try:
                sidecar = json.loads(Path(candidate).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise BadInputError(f"sidecar {candidate} is not valid JSON ({exc})") from None
            sidecar = _checked_sidecar(sidecar, f"sidecar {candidate}")
        elif options.sidecar:
            raise BadInputError(f"sidecar {candidate} does not exist")
    arch = options.architecture or sidecar.get("architecture")
    if not arch:
        raise BadInputError(f"{path} is a bare state dict: graspaudit cannot tell its architecture",
                            hint=f"pass --arch NAME (see 'graspaudit models') or write {path.name}.json "
                                 "with an 'architecture' key")
    return str(arch), sidecar


def _checked_sidecar(sidecar: Any, where: str) -> dict[str, Any]:
    """A sidecar's JSON as the loader uses it, its types checked (it comes with the model file)."""
    hint = "a sidecar is a JSON object with architecture (a name), arch_kwargs (an object) and contract (an object)"
    if not isinstance(sidecar, dict):
        raise BadInputError(f"{where} is not a JSON object", hint=hint)
    unknown = set(sidecar) - {"architecture", "arch_kwargs", "contract"}
    if unknown:
        raise BadInputError(f"{where} has unknown key(s) {', '.join(sorted(map(str, unknown)))[:200]}", hint=hint)
    arch = sidecar.get("architecture")
    if arch is not None and not isinstance(arch, str):
        raise BadInputError(f"{where}: architecture must be a name, not {type(arch).__name__}", hint=hint)
    kwargs = sidecar.get("arch_kwargs", {})
    if kwargs is None:
        kwargs = {}
    if not isinstance(kwargs, dict):
        raise BadInputError(f"{where}: arch_kwargs must be a JSON object, not {type(kwargs).__name__}", hint=hint)
    for key, value in kwargs.items():
        if not _plain_value(value) and not (isinstance(value, list) and len(value) <= 64
                                            and all(_plain_value(v) for v in value)):
            raise BadInputError(f"{where}: arch_kwargs.{str(key)[:60]} must be a finite number, a string, true, "
                                f"false, null or a short list of them, not {type(value).__name__} {str(value)[:40]}",
                                hint=hint)
    return {**sidecar, "arch_kwargs": dict(kwargs),
            "contract": contract_data(sidecar.get("contract"), f"{where}'s contract")}


def _plain_value(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, str)) or (isinstance(value, float) and math.isfinite(value))


def _default_contract(arch: Architecture, kwargs: Mapping[str, Any], options: LoadOptions) -> InputContract:
    order = {1: "D", 3: "RGB", 4: "DRGB"}.get(int(kwargs.get("input_channels", 0)))
    overrides = dict(options.contract)
    if "channel_order" not in overrides and "modality" not in overrides and order:
        overrides["channel_order"] = order
    if "modality" not in overrides:
        overrides["modality"] = modality_of(overrides.get("channel_order", order or "DRGB")).value
    fields = {"input_size": list(arch.default_input_size), **arch.default_contract_fields, **overrides}
    return InputContract.from_dict(fields, where=f"contract for {arch.name}")


def _build(arch: Architecture, kwargs: dict[str, Any], state: Mapping[str, torch.Tensor], path: Path):
    try:
        module = arch.build(**kwargs)
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"cannot build {arch.name} with {kwargs} ({exc})") from None
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = [k for k, v in state.items() if k in expected and tuple(expected[k].shape) != tuple(v.shape)]
    if missing or unexpected or wrong:
        detail = "; ".join(part for part in (
            f"missing {', '.join(missing[:4])}" if missing else "",
            f"unexpected {', '.join(unexpected[:4])}" if unexpected else "",
            f"wrong shape {', '.join(wrong[:4])}" if wrong else "") if part)
        raise BadInputError(f"the weights in {path} do not fit architecture {arch.name} ({detail})",
                            hint="check --arch and the architecture's options")
    module.load_state_dict(OrderedDict(state), strict=True)
    return module


def _load_trusted(path: Path, options: LoadOptions, registry: Any) -> GraspModel:
    """The explicit opt-in: ``torch.load(weights_only=False)``, which runs the file's code."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except ModuleNotFoundError as exc:
        raise BadInputError(f"{path} needs the Python module {exc.name!r} to load with --trust-model-code",
                            hint="install the project that defined the model, or load without the flag") from None
    if not isinstance(obj, torch.nn.Module):
        raise BadInputError(f"{path} did not unpickle to a torch module but to {type(obj).__name__}")
    order = {1: "D", 3: "RGB", 4: "DRGB"}.get(_first_conv_in_channels(obj), "DRGB")
    contract = InputContract.from_dict({"channel_order": order, "input_size": [224, 224], **options.contract},
                                       where=str(path))
    source = ModelSource(str(path), "torch-pickle (trusted)", "whole-model", None, None,
                         findings=({"severity": "warning", "message": "loaded with --trust-model-code: "
                                    "the file's code ran"},))
    return GraspModel(obj, contract, name=path.name, source=source)


def _first_conv_in_channels(module: torch.nn.Module) -> int:
    for m in module.modules():
        if isinstance(m, torch.nn.Conv2d):
            return m.in_channels
    return 0


__all__ = ["sniff", "load", "inspect", "save_native", "TRUST_HINT"]


def model_info(path: str | Path) -> dict[str, Any]:
    """The ``info`` a graspaudit model file carries (training settings, held-out images);
    empty for any other file. Read with the restricted unpickler."""
    from graspaudit.plugins import get_registry

    try:
        contents = read(Path(path), get_registry())
    except Exception:  # noqa: BLE001 - no info is not an error
        return {}
    obj = contents.obj
    return dict(obj.get("info") or {}) if isinstance(obj, dict) and obj.get(NATIVE_KEY) else {}
