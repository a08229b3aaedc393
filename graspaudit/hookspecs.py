"""The plugin hooks: every built-in feature is registered through these too."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import pluggy

if TYPE_CHECKING:
    import typer

    from graspaudit.models.registry import Architecture, ModelFormat
    from graspaudit.observation import SceneSource
    from graspaudit.qfaap.policies import GraspPolicy
    from graspaudit.qfaap.segment import HandSegmenter
    from graspaudit.results import Check, Reporter

__all__ = ["hookimpl", "hookspec", "register_checks", "register_commands", "register_grasp_policies",
           "register_models", "register_reporters", "register_scene_sources", "register_segmenters"]

hookspec = pluggy.HookspecMarker("graspaudit")
hookimpl = pluggy.HookimplMarker("graspaudit")


@hookspec
def register_models(register: Callable[[Architecture | ModelFormat], Any]) -> None:
    """Register model architectures and model-file formats: ``register(Architecture | ModelFormat)``."""


@hookspec
def register_scene_sources(register: Callable[[SceneSource], Any]) -> None:
    """Register scene sources that yield Observations: ``register(SceneSource)``."""


@hookspec
def register_checks(register: Callable[[Check], Any]) -> None:
    """Register audit checks that measure a model and judge it with conditions: ``register(Check)``."""


@hookspec
def register_reporters(register: Callable[[Reporter], Any]) -> None:
    """Register report writers (console, JSON, ...): ``register(Reporter)``."""


@hookspec
def register_grasp_policies(register: Callable[[GraspPolicy], Any]) -> None:
    """Register grasp policies that pick a grasp while a hand is in view: ``register(GraspPolicy)``."""


@hookspec
def register_segmenters(register: Callable[[HandSegmenter], Any]) -> None:
    """Register hand segmenters that map a frame to a hand mask: ``register(HandSegmenter)``."""


@hookspec
def register_commands(cli: typer.Typer) -> None:
    """Add commands or command groups to the ``graspaudit`` typer app ``cli``."""
