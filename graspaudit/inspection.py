"""What ``graspaudit inspect`` and the file-safety check know about a model file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from graspaudit.errors import GraspauditError, UnsafeModelError
from graspaudit.modelfile import check_file, detect_format, load_model, sha256_file
from graspaudit.models.registry import LoadOptions
from graspaudit.plugins import get_registry

#: what refused_globals lists for a refusal that names no global
NO_GLOBAL = "<no global: the file's reading was refused>"


def inspect_model_file(path: str | Path, options: LoadOptions | None = None
                       ) -> tuple[dict[str, Any], GraspauditError | None]:
    """Static facts first (format, hash, pickle globals), then what loading adds (contract,
    parameters); a refusal or load error is returned beside whatever was learnt before it
    (a file the format's own inspection refuses is not read a second time)."""
    info, _, error = inspect_and_load(path, options)
    return info, error


def inspect_and_load(path: str | Path, options: LoadOptions | None = None
                     ) -> tuple[dict[str, Any], Any, GraspauditError | None]:
    """As :func:`inspect_model_file`, and the loaded GraspModel (None where loading failed)."""
    registry = get_registry()
    path = check_file(path)
    fmt = detect_format(path, registry)
    info: dict[str, Any] = {"path": str(path), "format": fmt.name, "sha256": sha256_file(path),
                            "size_bytes": path.stat().st_size}
    try:
        if fmt.inspect is not None:
            info.update(fmt.inspect(path, registry))
        model = load_model(path, options or LoadOptions(), registry)
    except UnsafeModelError as exc:
        # a refusal that names no global (an ambiguous archive, torch reading other weights) is
        # still a refusal for whoever reads refused_globals (the gate's file_safety check)
        named = exc.globals or [NO_GLOBAL]
        info["refused_globals"] = sorted(set(info.get("refused_globals", []) + named))
        info["kind"] = "refused"
        info["error"] = exc.one_line()
        return info, None, exc
    except GraspauditError as exc:
        info["error"] = exc.one_line()
        return info, None, exc
    info.update({"format": model.source.format if model.source else fmt.name,
                 "kind": model.source.kind if model.source else info.get("kind"),
                 "name": model.name, "architecture": model.architecture, "arch_kwargs": model.arch_kwargs,
                 "parameters": model.parameter_count, "contract": model.contract.to_dict(),
                 "trusted": bool(options and options.trust_code)})
    if model.source is not None:
        info["pickle_globals"] = list(model.source.pickle_globals) or info.get("pickle_globals", [])
        info["findings"] = list(model.source.findings)
    return info, model, None
