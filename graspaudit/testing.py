"""Helpers for plugin authors' tests: register a plugin for one test, run the CLI, check a model.

    from graspaudit.testing import plugin_registered, run_cli, check_grasp_model

    def test_my_format(tmp_path):
        with plugin_registered(my_plugin_module):
            result = run_cli(["predict", str(model_file), "--depth", str(depth_file), "--json"])
        assert result.exit_code == 0
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from graspaudit import plugins
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation


@contextlib.contextmanager
def plugin_registered(plugin: Any, name: str | None = None) -> Iterator[plugins.Registry]:
    """Register ``plugin`` (a module or object with hookimpls) for the duration of the block,
    then unregister it, whatever happens; yields the refreshed registry."""
    plugins.load_plugins()
    name = name or getattr(plugin, "__name__", None) or repr(plugin)
    plugins.pm.register(plugin, name=name)
    try:
        plugins.check_hooks()  # a misspelt hook name is a PluginError naming every one
        yield plugins.get_registry(refresh=True)
    finally:
        plugins.pm.unregister(name=name)
        plugins.get_registry(refresh=True)


def run_cli(args: Sequence[str]) -> Any:
    """Invoke ``graspaudit ARGS`` in-process (typer's CliRunner); returns the click Result."""
    from typer.testing import CliRunner

    # through the entry point, as ``python -m graspaudit`` runs it: the library does not import the CLI
    from graspaudit.__main__ import build_app

    return CliRunner().invoke(build_app(), list(args))


def synthetic_frame(seed: int = 0) -> Observation:
    """A seeded 640x480 RGB-D frame with ground-truth grasp rectangles."""
    from graspaudit.synthetic import make_scene

    return make_scene(np.random.default_rng(seed))


def check_grasp_model(model: GraspModel, frame: Observation | None = None) -> None:
    """Assert the model honours the contract: four maps of the input's size, and gradients
    reach the input pixels (which the audits need)."""
    frame = frame or synthetic_frame()
    rgb, depth, _ = model.prepare(frame.rgb, frame.depth_m)
    pixels = [t.requires_grad_(True) for t in (rgb, depth) if t is not None]
    maps = model.forward_images(rgb, depth)
    size = tuple(model.contract.input_size)
    for name, t in maps._asdict().items():
        assert tuple(t.shape) == (1, 1, *size), f"{name} map is {tuple(t.shape)}, expected (1, 1, *{size})"
    maps.quality.mean().backward()
    assert any(p.grad is not None and torch.isfinite(p.grad).all() for p in pixels), "no gradient reaches the input"
    prediction = model.predict(frame.rgb, frame.depth_m, top_k=1)
    assert prediction.maps.quality.shape == size
