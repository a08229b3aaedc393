"""Plugin discovery and the registry of everything plugins (built-ins included) provide."""

from __future__ import annotations

import importlib
import importlib.metadata as metadata
import os
import types
from collections.abc import Iterator, Mapping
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
    "graspaudit.default_plugins.builtin_policies",
    "graspaudit.default_plugins.builtin_segmenters",
)
#: the prefix of the plugins that ``register_runtime`` adds for a script's own policy or segmenter
RUNTIME_PREFIX = "runtime:"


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
    #: kind (``architectures``, ``grasp_policies``, ...) -> the names this plugin registered
    registers: dict[str, list[str]] = field(default_factory=dict)


#: the registry's tables, in the order ``graspaudit plugins`` lists them
KINDS = ("architectures", "formats", "scene_sources", "checks", "reporters", "grasp_policies", "segmenters")


@dataclass
class Registry:
    """What the loaded plugins registered, by kind and name."""

    architectures: dict[str, Any] = field(default_factory=dict)
    formats: dict[str, Any] = field(default_factory=dict)
    scene_sources: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, Any] = field(default_factory=dict)
    reporters: dict[str, Any] = field(default_factory=dict)
    grasp_policies: dict[str, Any] = field(default_factory=dict)
    segmenters: dict[str, Any] = field(default_factory=dict)
    #: kind -> name -> the plugin that registered it
    origins: dict[str, dict[str, str]] = field(default_factory=dict)

    def architecture(self, name: str):
        key = name.lower()
        if key not in self.architectures:
            raise PluginError(f"unknown architecture {name!r}",
                              hint=f"known: {', '.join(sorted(self.architectures))} ('graspaudit models')")
        return self.architectures[key]

    def registered_by(self, plugin: str) -> dict[str, list[str]]:
        """The names ``plugin`` registered, by kind (kinds it registered nothing of left out)."""
        out = {kind: sorted(n for n, who in self.origins.get(kind, {}).items() if who == plugin) for kind in KINDS}
        return {kind: names for kind, names in out.items() if names}


class RegistryView(Mapping[str, Any]):
    """A read-only, always current view of one registry table: name -> ``getattr(entry, attr)``
    (the plain callables of the grasp policies and segmenters, say)."""

    def __init__(self, kind: str, attr: str):
        self.kind, self.attr = kind, attr

    def _table(self) -> dict[str, Any]:
        return getattr(get_registry(), self.kind)

    def __getitem__(self, name: str) -> Any:
        return getattr(self._table()[name], self.attr)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._table()))

    def __len__(self) -> int:
        return len(self._table())

    def __repr__(self) -> str:
        return f"<registered {self.kind}: {', '.join(sorted(self._table()))}>"


pm = pluggy.PluginManager("graspaudit")
pm.add_hookspecs(hookspecs)
failures: list[PluginFailure] = []
_entry_point_dists: dict[str, tuple[str, str]] = {}
_loaded = False
_load_error: PluginError | None = None
_registry: Registry | None = None


def load_plugins() -> None:
    """Register the built-ins, then the entry-point plugins ``GRASPAUDIT_LOAD_PLUGINS`` allows
    (unset: all; empty: none; else a comma-separated list of entry-point names).

    An installed plugin that fails to import is reported (:data:`failures`) and skipped. A
    :class:`PluginError` (exit 6) where a plugin the variable names is not installed or fails
    to import, or where any plugin implements a hook that does not exist (a misspelt name);
    it is raised again on every later call, so no caller goes on with a half-loaded set."""
    global _loaded, _load_error
    if _loaded:
        if _load_error is not None:
            raise _load_error
        return
    _loaded = True
    for module_name in DEFAULT_PLUGINS:
        pm.register(importlib.import_module(module_name), name=module_name)
    wanted = os.environ.get(LOAD_ENV)
    allowed = None if wanted is None else {n.strip() for n in wanted.split(",") if n.strip()}
    installed: list[str] = []
    broken: list[str] = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        installed.append(ep.name)
        if allowed is not None and ep.name not in allowed:
            continue
        if pm.get_plugin(ep.name) is not None:
            continue
        try:
            plugin = ep.load()
            pm.register(plugin, name=ep.name)
        except Exception as exc:  # noqa: BLE001 - any plugin failure is reported and skipped
            error = f"{type(exc).__name__}: {exc}"
            failures.append(PluginFailure(ep.name, error))
            if allowed is not None:
                broken.append(f"{ep.name} ({error})")
            continue
        if ep.dist is not None:
            _entry_point_dists[ep.name] = (ep.dist.name, ep.dist.version)
    try:
        missing = sorted((allowed or set()) - set(installed) - set(DEFAULT_PLUGINS))
        if missing:
            raise PluginError(f"{LOAD_ENV} names {_plural(missing, 'plugin')} {', '.join(map(repr, missing))}, "
                              f"which {'is' if len(missing) == 1 else 'are'} not installed",
                              hint=f"installed: {', '.join(sorted(installed)) or 'none'}; fix the name, install the "
                                   f"plugin, or unset {LOAD_ENV} to load every installed plugin")
        if broken:
            raise PluginError(f"{_plural(broken, 'plugin')} named in {LOAD_ENV} failed to load: {'; '.join(broken)}",
                              hint=f"fix or reinstall it, or leave it out of {LOAD_ENV}")
        check_hooks()
    except PluginError as exc:
        _load_error = exc
        raise


def _plural(items: list[Any], word: str) -> str:
    return word if len(items) == 1 else f"{word}s"


def unknown_hooks() -> dict[str, list[str]]:
    """Plugin name -> the hook implementations it has that are no graspaudit hook (misspelt
    names), every one of them (pluggy's ``check_pending`` stops at the first)."""
    found: dict[str, list[str]] = {}
    for name in list(vars(pm.hook)):
        if name.startswith("_"):
            continue
        caller = getattr(pm.hook, name)
        if caller.has_spec():
            continue
        for impl in caller.get_hookimpls():
            if not impl.optionalhook:
                found.setdefault(impl.plugin_name, []).append(name)
    return {plugin: sorted(names) for plugin, names in sorted(found.items())}


def check_hooks() -> None:
    """:class:`PluginError` naming every plugin with hook implementations that are no
    graspaudit hook, and all of their names, in one line."""
    bad = unknown_hooks()
    if not bad:
        return
    listed = "; ".join(f"plugin {plugin!r} implements {_plural(names, 'hook')} graspaudit does not have: "
                       f"{', '.join(names)}" for plugin, names in bad.items())
    known = sorted(n for n in dir(hookspecs) if n.startswith("register_"))
    raise PluginError(listed, hint=f"the hooks are {', '.join(known)} (docs/plugins.md); fix the plugin, or "
                                   f"leave it out with {LOAD_ENV}")


def register_runtime(kind: str, obj: Any, *, replace: bool = False) -> None:
    """Register one grasp policy or segmenter from a script, through its hook like any plugin's:
    a plugin of its own named ``runtime:KIND:NAME`` (``graspaudit plugins`` lists it). A name
    any plugin registered is a ``ValueError``; ``replace=True`` replaces only an earlier
    ``register_runtime`` of the same name."""
    hook, what = {"grasp_policies": ("register_grasp_policies", "grasp policy"),
                  "segmenters": ("register_segmenters", "hand segmenter")}[kind]
    name = str(obj.name).lower()
    plugin_name = f"{RUNTIME_PREFIX}{kind}:{name}"
    registry = get_registry()
    if name in getattr(registry, kind):
        owner = registry.origins.get(kind, {}).get(name, "?")
        if not (replace and owner == plugin_name):
            raise ValueError(f"a {what} named {name!r} is already registered"
                             f" (by {owner})" + ("" if owner.startswith(RUNTIME_PREFIX) else "; pick another name"))
        pm.unregister(name=plugin_name)
    plugin = types.ModuleType(plugin_name)

    def registers(register: Callable[[Any], Any]) -> None:
        register(obj)

    registers.__name__ = hook
    setattr(plugin, hook, hookspecs.hookimpl(registers))
    pm.register(plugin, name=plugin_name)
    get_registry(refresh=True)


def get_registry(refresh: bool = False) -> Registry:
    """The registry built from every loaded plugin's ``register_*`` hooks."""
    global _registry
    load_plugins()
    if _registry is not None and not refresh:
        return _registry
    registry = Registry()
    _collect(pm.hook.register_models, registry, _model_target(registry))
    _collect(pm.hook.register_scene_sources, registry, lambda obj, who: _put(registry, "scene_sources", obj, who))
    _collect(pm.hook.register_checks, registry, lambda obj, who: _put(registry, "checks", obj, who))
    _collect(pm.hook.register_reporters, registry, lambda obj, who: _put(registry, "reporters", obj, who))
    _collect(pm.hook.register_grasp_policies, registry,
             _callable_target(registry, "grasp_policies", "GraspPolicy(name, description, plan)", "plan"))
    _collect(pm.hook.register_segmenters, registry,
             _callable_target(registry, "segmenters", "HandSegmenter(name, description, segment)", "segment"))
    _registry = registry
    return registry


def _model_target(registry: Registry) -> Callable[[Any, str], None]:
    from graspaudit.models.registry import Architecture, ModelFormat

    def add(obj: Any, who: str) -> None:
        if isinstance(obj, Architecture):
            _put(registry, "architectures", obj, who)
        elif isinstance(obj, ModelFormat):
            _put(registry, "formats", obj, who)
        else:
            raise PluginError(f"plugin {who} registered {type(obj).__name__}; register_models takes "
                              "Architecture or ModelFormat")
    return add


def _callable_target(registry: Registry, kind: str, takes: str, attr: str) -> Callable[[Any, str], None]:
    # checked by shape, not class: the classes live in graspaudit.qfaap, which reads this registry
    def add(obj: Any, who: str) -> None:
        if not isinstance(getattr(obj, "name", None), str) or not callable(getattr(obj, attr, None)):
            raise PluginError(f"plugin {who} registered {type(obj).__name__}; register_{kind} takes {takes}")
        _put(registry, kind, obj, who)
    return add


def _collect(hook: Any, registry: Registry, add: Callable[[Any, str], None]) -> None:
    for impl in hook.get_hookimpls():
        who = impl.plugin_name
        try:
            impl.function(lambda obj, _who=who: add(obj, _who))
        except Exception as exc:  # noqa: BLE001 - a broken plugin is reported and skipped
            _fail(who, f"{type(exc).__name__} in {hook.name}: {exc}")


def _fail(who: str, error: str) -> None:
    # the registry is rebuilt on refresh: the same failure is listed once
    failure = PluginFailure(who, error)
    if failure not in failures:
        failures.append(failure)


def _put(registry: Registry, kind: str, obj: Any, who: str) -> None:
    table = getattr(registry, kind)
    name = str(getattr(obj, "name")).lower()
    if name in table:
        _fail(who, f"{name!r} is already registered by {registry.origins[kind][name]}; skipped")
        return
    if getattr(obj, "plugin", "graspaudit") == "graspaudit" and not who.startswith("graspaudit."):
        try:
            object.__setattr__(obj, "plugin", who)
        except AttributeError:
            pass
    table[name] = obj
    registry.origins.setdefault(kind, {})[name] = who


def plugin_infos() -> list[PluginInfo]:
    """Name, version and hooks of every loaded plugin, built-ins first."""
    registry = get_registry()
    from graspaudit import __version__

    out = []
    for name, plugin in pm.list_name_plugin():
        hooks = sorted(h.name for h in pm.get_hookcallers(plugin) or [])
        builtin = name in DEFAULT_PLUGINS
        version = __version__ if builtin else _entry_point_dists.get(name, (None, None))[1]
        out.append(PluginInfo(name, version, hooks, builtin, registry.registered_by(name)))
    return sorted(out, key=lambda p: (not p.builtin, p.name))


def reset_for_tests() -> None:
    """Forget loaded plugins so the next call loads afresh (tests and ``graspaudit.testing``)."""
    global _loaded, _load_error, _registry
    for name, plugin in list(pm.list_name_plugin()):
        pm.unregister(plugin)
    failures.clear()
    _entry_point_dists.clear()
    _loaded = False
    _load_error = None
    _registry = None
