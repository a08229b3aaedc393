"""Plugin discovery and the registry of everything plugins (built-ins included) provide."""

from __future__ import annotations

import importlib
import importlib.metadata as metadata
import os
from dataclasses import dataclass, field
from typing import Any, Callable

import pluggy

from graspaudit import hookspecs
from graspaudit.errors import PluginError

ENTRY_POINT_GROUP = "graspaudit"
LOAD_ENV = "GRASPAUDIT_LOAD_PLUGINS"
DEFAULT_PLUGINS = (
    "graspaudit.default_plugins.builtin_models",
    "graspaudit.default_plugins.builtin_scenes",
    "graspaudit.default_plugins.builtin_sim",
    "graspaudit.default_plugins.builtin_datasets",
    "graspaudit.default_plugins.builtin_mcap",
    "graspaudit.default_plugins.builtin_checks",
    "graspaudit.default_plugins.builtin_redteam",
    "graspaudit.default_plugins.builtin_scan",
    "graspaudit.default_plugins.builtin_reporters",
)


@dataclass
class PluginFailure:
    """A plugin that could not be loaded: reported, then skipped."""

    name: str
    error: str


@dataclass
class PluginInfo:
    name: str
    version: str | None
    hooks: list[str]
    builtin: bool


@dataclass
class Registry:
    """What the loaded plugins registered, by kind and name."""

    architectures: dict[str, Any] = field(default_factory=dict)
    formats: dict[str, Any] = field(default_factory=dict)
    scene_sources: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, Any] = field(default_factory=dict)
    reporters: dict[str, Any] = field(default_factory=dict)

    def architecture(self, name: str):
        key = name.lower()
        if key not in self.architectures:
            raise PluginError(f"unknown architecture {name!r}",
                              hint=f"known: {', '.join(sorted(self.architectures))} ('graspaudit models')")
        return self.architectures[key]


pm = pluggy.PluginManager("graspaudit")
pm.add_hookspecs(hookspecs)
failures: list[PluginFailure] = []
_entry_point_dists: dict[str, tuple[str, str]] = {}
_loaded = False
_registry: Registry | None = None


def load_plugins() -> None:
    """Register the built-ins, then the entry-point plugins ``GRASPAUDIT_LOAD_PLUGINS`` allows
    (unset: all; empty: none; else a comma-separated list of entry-point names)."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    for module_name in DEFAULT_PLUGINS:
        pm.register(importlib.import_module(module_name), name=module_name)
    wanted = os.environ.get(LOAD_ENV)
    allowed = None if wanted is None else {n.strip() for n in wanted.split(",") if n.strip()}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if allowed is not None and ep.name not in allowed:
            continue
        if pm.get_plugin(ep.name) is not None:
            continue
        try:
            plugin = ep.load()
            pm.register(plugin, name=ep.name)
        except Exception as exc:  # noqa: BLE001 - any plugin failure is reported and skipped
            failures.append(PluginFailure(ep.name, f"{type(exc).__name__}: {exc}"))
            continue
        if ep.dist is not None:
            _entry_point_dists[ep.name] = (ep.dist.name, ep.dist.version)
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        bad = getattr(exc, "plugin", None)
        name = pm.get_name(bad) if bad is not None else "?"
        pm.unregister(bad)
        failures.append(PluginFailure(str(name), f"unknown hook: {exc}"))


def get_registry(refresh: bool = False) -> Registry:
    """The registry built from every loaded plugin's ``register_*`` hooks."""
    global _registry
    load_plugins()
    if _registry is not None and not refresh:
        return _registry
    registry = Registry()
    _collect(pm.hook.register_models, registry, _model_target(registry))
    _collect(pm.hook.register_scene_sources, registry, lambda obj, who: _put(registry.scene_sources, obj, who))
    _collect(pm.hook.register_checks, registry, lambda obj, who: _put(registry.checks, obj, who))
    _collect(pm.hook.register_reporters, registry, lambda obj, who: _put(registry.reporters, obj, who))
    _registry = registry
    return registry


def _model_target(registry: Registry) -> Callable[[Any, str], None]:
    from graspaudit.models.registry import Architecture, ModelFormat

    def add(obj: Any, who: str) -> None:
        if isinstance(obj, Architecture):
            _put(registry.architectures, obj, who)
        elif isinstance(obj, ModelFormat):
            _put(registry.formats, obj, who)
        else:
            raise PluginError(f"plugin {who} registered {type(obj).__name__}; register_models takes "
                              "Architecture or ModelFormat")
    return add


def _collect(hook: Any, registry: Registry, add: Callable[[Any, str], None]) -> None:
    for impl in hook.get_hookimpls():
        who = impl.plugin_name
        try:
            impl.function(lambda obj, _who=who: add(obj, _who))
        except Exception as exc:  # noqa: BLE001 - a broken plugin is reported and skipped
            failures.append(PluginFailure(who, f"{type(exc).__name__} in {hook.name}: {exc}"))


def _put(table: dict[str, Any], obj: Any, who: str) -> None:
    name = str(getattr(obj, "name")).lower()
    if name in table:
        failures.append(PluginFailure(who, f"{name!r} is already registered by {table[name].plugin}; skipped"))
        return
    if getattr(obj, "plugin", "graspaudit") == "graspaudit" and not who.startswith("graspaudit."):
        try:
            object.__setattr__(obj, "plugin", who)
        except AttributeError:
            pass
    table[name] = obj


def plugin_infos() -> list[PluginInfo]:
    """Name, version and hooks of every loaded plugin, built-ins first."""
    load_plugins()
    from graspaudit import __version__

    out = []
    for name, plugin in pm.list_name_plugin():
        hooks = sorted(h.name for h in pm.get_hookcallers(plugin) or [])
        builtin = name in DEFAULT_PLUGINS
        version = __version__ if builtin else _entry_point_dists.get(name, (None, None))[1]
        out.append(PluginInfo(name, version, hooks, builtin))
    return sorted(out, key=lambda p: (not p.builtin, p.name))


def reset_for_tests() -> None:
    """Forget loaded plugins so the next call loads afresh (tests and ``graspaudit.testing``)."""
    global _loaded, _registry
    for name, plugin in list(pm.list_name_plugin()):
        pm.unregister(plugin)
    failures.clear()
    _entry_point_dists.clear()
    _loaded = False
    _registry = None
