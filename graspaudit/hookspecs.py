"""The plugin hooks: every built-in feature is registered through these too."""

import pluggy

hookspec = pluggy.HookspecMarker("graspaudit")
hookimpl = pluggy.HookimplMarker("graspaudit")


@hookspec
def register_models(register):
    """Register model architectures and model-file formats: ``register(Architecture | ModelFormat)``."""


@hookspec
def register_scene_sources(register):
    """Register scene sources that yield Observations: ``register(SceneSource)``."""


@hookspec
def register_checks(register):
    """Register audit checks that measure a model and judge it with conditions: ``register(Check)``."""


@hookspec
def register_reporters(register):
    """Register report writers (console, JSON, ...): ``register(Reporter)``."""


@hookspec
def register_commands(cli):
    """Add commands or command groups to the ``graspaudit`` typer app ``cli``."""
