"""Commands about models: ``models``, ``inspect``, ``predict``, ``exit-codes``."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from graspaudit.cli._common import (ARCH, CHANNEL_ORDER, FIT, INPUT_SIZE, MODALITY, SIDECAR, TRUST,
                                    command_errors, load_options)
from graspaudit.exitcodes import ExitCode

BUNDLED_MODEL = "demo-ggcnn-rgbd.pt"
BUNDLED_RGB = "demo-scene-rgb.png"
BUNDLED_DEPTH = "demo-scene-depth.tiff"


def bundled(name: str) -> Path:
    """A file shipped in ``graspaudit/data``."""
    return Path(str(resources.files("graspaudit").joinpath("data", name)))


def register(app: typer.Typer) -> None:
    app.command("models")(models)
    app.command("inspect")(inspect)
    app.command("predict")(predict)
    app.command("exit-codes")(exit_codes)


def models(as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """List the architectures and model-file formats graspaudit can load."""
    from graspaudit.plugins import get_registry

    with command_errors():
        registry = get_registry()
        archs = [{"name": a.name, "description": a.description, "default_input_size": list(a.default_input_size),
                  "size_multiple": a.size_multiple, "plugin": a.plugin} for a in registry.architectures.values()]
        formats = [{"name": f.name, "description": f.description, "plugin": f.plugin}
                   for f in sorted(registry.formats.values(), key=lambda f: -f.priority)]
        if as_json:
            typer.echo(json.dumps({"architectures": archs, "formats": formats}, indent=2))
            return
        console = Console(highlight=False, soft_wrap=True)
        table = Table(title="architectures", title_justify="left")
        for col in ("name", "input", "sides multiple of", "plugin", "description"):
            table.add_column(col)
        for a in archs:
            table.add_row(a["name"], "x".join(map(str, a["default_input_size"])), str(a["size_multiple"]),
                          a["plugin"], a["description"])
        console.print(table)
        table = Table(title="model-file formats (recognised by content)", title_justify="left")
        for col in ("name", "plugin", "description"):
            table.add_column(col)
        for f in formats:
            table.add_row(f["name"], f["plugin"], f["description"])
        console.print(table)


def inspect(model: Path = typer.Argument(..., help="Model file."),
            as_json: bool = typer.Option(False, "--json", help="Print JSON."),
            arch: Optional[str] = ARCH, sidecar: Optional[Path] = SIDECAR, modality: Optional[str] = MODALITY,
            channel_order: Optional[str] = CHANNEL_ORDER, input_size: Optional[str] = INPUT_SIZE,
            fit: Optional[str] = FIT, trust_model_code: bool = TRUST) -> None:
    """Show a model file's format, contract, parameters, hash and pickle globals."""
    from graspaudit.inspection import inspect_model_file

    with command_errors():
        options = load_options(arch, sidecar, modality, channel_order, input_size, fit, trust_model_code)
        info, error = inspect_model_file(model, options)
        if as_json:
            typer.echo(json.dumps(info, indent=2))
        else:
            _print_inspection(info)
        if error is not None:
            raise error


def _print_inspection(info: dict) -> None:
    console = Console(highlight=False, soft_wrap=True)
    table = Table(show_header=False, title=str(info.get("path")), title_justify="left")
    table.add_column("field")
    table.add_column("value")
    for key in ("format", "kind", "sha256", "size_bytes", "architecture", "arch_kwargs", "parameters"):
        if info.get(key) is not None:
            table.add_row(key, json.dumps(info[key]) if isinstance(info[key], dict) else str(info[key]))
    contract = info.get("contract") or {}
    for key, value in contract.items():
        if value not in (None, {}, []):
            table.add_row(f"contract.{key}", str(value))
    if info.get("pickle_globals") is not None:
        table.add_row("pickle globals", "\n".join(info["pickle_globals"]) or "(none)")
    if info.get("refused_globals"):
        table.add_row("REFUSED", "\n".join(info["refused_globals"]))
    console.print(table)


def predict(model: Optional[Path] = typer.Argument(None, help="Model file (default: the bundled demo model)."),
            rgb: Optional[Path] = typer.Option(None, "--rgb", help="RGB image (PNG/JPEG)."),
            depth: Optional[Path] = typer.Option(None, "--depth",
                                                 help="Depth: float TIFF or .npy in metres, or 16-bit PNG in mm."),
            top: int = typer.Option(5, "--top", min=1, max=100, help="How many grasps."),
            as_json: bool = typer.Option(False, "--json", help="Print JSON."),
            out: Optional[Path] = typer.Option(None, "--out", help="Write a PNG of the quality map with the grasps."),
            arch: Optional[str] = ARCH, sidecar: Optional[Path] = SIDECAR, modality: Optional[str] = MODALITY,
            channel_order: Optional[str] = CHANNEL_ORDER, input_size: Optional[str] = INPUT_SIZE,
            fit: Optional[str] = FIT, trust_model_code: bool = TRUST) -> None:
    """Run a model on one RGB-D frame: the top grasps as a table or JSON, and a picture."""
    from graspaudit.modelfile import load_model
    from graspaudit.predict import prediction_dict, render_prediction
    from graspaudit.plugins import get_registry

    with command_errors():
        if model is None:
            model = bundled(BUNDLED_MODEL)
            if rgb is None and depth is None:
                rgb, depth = bundled(BUNDLED_RGB), bundled(BUNDLED_DEPTH)
        options = load_options(arch, sidecar, modality, channel_order, input_size, fit, trust_model_code)
        grasp_model = load_model(model, options)
        c = grasp_model.contract
        if c.uses_rgb and rgb is None:
            from graspaudit.errors import BadInputError
            raise BadInputError(f"model {grasp_model.name} reads RGB ({c.channel_order})", hint="pass --rgb FILE")
        if c.uses_depth and depth is None:
            from graspaudit.errors import BadInputError
            raise BadInputError(f"model {grasp_model.name} reads depth ({c.channel_order})", hint="pass --depth FILE")
        source = get_registry().scene_sources["files"]
        spec = {"rgb": rgb if c.uses_rgb else None, "depth": depth if c.uses_depth else None}
        observation = next(iter(source.open(spec)))
        prediction = grasp_model.predict(observation.rgb, observation.depth_m, top_k=top)
        if out is not None:
            render_prediction(prediction, observation, grasp_model, out)
        data = prediction_dict(grasp_model, prediction, spec)
        if as_json:
            typer.echo(json.dumps(data, indent=2))
        else:
            _print_prediction(data, out)


def _print_prediction(data: dict, out: Optional[Path]) -> None:
    console = Console(highlight=False, soft_wrap=True)
    table = Table(title=f"top grasps of {data['model']['name']} ({data['model']['sha256'][:12]})",
                  title_justify="left")
    for col in ("#", "quality", "row", "col", "angle (deg)", "opening (px)", "image row", "image col"):
        table.add_column(col, justify="right")
    for i, (g, ig) in enumerate(zip(data["grasps"], data["image_grasps"]), 1):
        table.add_row(str(i), f"{g['quality']:.3f}", str(g["row"]), str(g["col"]), f"{g['angle_deg']:.1f}",
                      f"{g['opening_px']:.1f}", f"{ig['row']:.1f}", f"{ig['col']:.1f}")
    console.print(table)
    if not data["grasps"]:
        console.print("no grasp: no quality peak above the 0.2 threshold")
    if out is not None:
        console.print(f"picture: {out}")


def exit_codes() -> None:
    """Print the exit codes every graspaudit command uses."""
    for code in ExitCode:
        typer.echo(f"{int(code):>3}  {code.name:<13} {_exit_doc(code)}")


def _exit_doc(code: ExitCode) -> str:
    import inspect as _inspect

    source = _inspect.getsource(ExitCode)
    for line in source.splitlines():
        if line.strip().startswith(f"{code.name} =") and "#:" in line:
            return line.split("#:", 1)[1].strip()
    return ""
