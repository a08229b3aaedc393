"""One path from a named source of scenes to Observations, for every audit.

``open_scenes(source, n, seed)`` is how the scan (and so the gate), ``qfaap fit``, scenarios and
the red team's injection get their scenes, through the scene sources plugins register
(``register_scene_sources``, the built-ins included). ``source`` is resolved in this order
(docs/scenes.md):

1. ``NAME:REST`` where NAME is a registered scene source (``sim:train_tabletop``,
   ``mcap:run.mcap``, ``dataset:cornell``, a plugin's ``NAME:...``): that source, REST its
   ``path``; a bare ``NAME`` opens that source with no path. REST may end in
   ``?key=value&...``: options the source declares (``SceneSource.options``; the MCAP
   source's topics, ``mcap:run.mcap?color_topic=/cam/color``), where REST is not itself an
   existing path. :func:`with_options` adds options (a command's ``--color-topic``) to any
   source a user names, in this form;
2. an existing file or folder: the first registered source whose ``claims(path)`` is true,
   plugins' sources before the built-ins (the built-ins claim an MCAP recording, a folder for
   the dataset reader, a scene spec for the simulator);
3. the name of a bundled scene spec (``graspaudit scene list``): the simulator.

A source that ``generates`` scenes (the simulator) makes ``n`` of them, scene ``i`` with seed
``seed + i``; a source that reads frames gives ``n`` of them, a seeded choice kept in recorded
order where it holds more, every frame where ``n`` is None.
"""

from __future__ import annotations

import contextlib
import re
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping
from urllib.parse import parse_qsl, urlencode

import numpy as np

from graspaudit.errors import BadInputError, GraspauditError, PluginError, shown
from graspaudit.observation import Observation, SceneSource

#: ``NAME:REST``: a scene source's name (as registered, any case), a colon, its path
_URI = re.compile(r"^([A-Za-z][A-Za-z0-9_.+-]*):(.*)$", re.DOTALL)

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class ResolvedSource:
    """A source a user named, resolved to a registered scene source and the spec its ``open`` gets."""

    source: SceneSource
    spec: dict[str, Any] = field(default_factory=dict)
    label: str = ""  #: what the user gave, as given
    how: str = ""  #: ``uri``, ``name``, ``path`` or ``bundled spec``

    @property
    def name(self) -> str:
        return self.source.name

    @property
    def generated(self) -> bool:
        """Whether the source makes scenes from a seed (the simulator) rather than reading frames."""
        return bool(self.source.generates)

    @property
    def file(self) -> Path | None:
        """The file the frames come from, where they come from one (for its hash in a report)."""
        path = self.spec.get("path")
        return Path(path) if path is not None and path_exists(path) and Path(path).is_file() else None

    @contextlib.contextmanager
    def frames(self, count: int | None = None, seed: int | None = None) -> Iterator[Iterator[Observation]]:
        """The source's frames, one at a time, closed after the block; ``count`` and ``seed``
        go to a generating source (scene ``i`` from ``seed + i``)."""
        spec = dict(self.spec)
        if self.generated:
            if count is None:
                raise ValueError(f"scene source {self.name} generates scenes: it needs a count")
            spec["count"] = int(count)
            if seed is not None:
                spec["seed"] = int(seed)
        opened = self._guard(lambda: self.source.open(spec))
        try:
            yield self._checked(opened)
        finally:
            close = getattr(opened, "close", None)
            if callable(close):
                self._guard(close)

    def observations(self, n: int | None, seed: int, progress: Progress | None = None) -> list[Observation]:
        """``n`` observations (every recorded frame where ``n`` is None): generated from seeds
        ``seed .. seed + n - 1``, or a seeded choice of the recorded frames, in their order."""
        if n is not None and n < 0:
            raise ValueError(f"a negative number of scenes ({n})")
        tick = progress or (lambda done, total: None)
        if self.generated:
            if n is None:
                raise ValueError(f"scene source {self.name} generates scenes: it needs a count")
            out: list[Observation] = []
            with self.frames(n, seed) as frames:
                for obs in islice(frames, n):
                    out.append(obs)
                    tick(len(out), n)
            return out
        opened = self._guard(lambda: self.source.open(dict(self.spec)))
        try:
            if _indexable(opened):  # a dataset: read only the chosen images
                total = self._guard(lambda: len(opened))
                chosen = _choice(total, n, seed)
                out = []
                for i in chosen:
                    out.append(self._observation(self._guard(lambda: opened[int(i)])))
                    tick(len(out), len(chosen))
                return out
            every = []
            for obs in self._checked(opened):
                every.append(obs)
                tick(len(every), 0)
            return [every[int(i)] for i in _choice(len(every), n, seed)]
        finally:
            close = getattr(opened, "close", None)
            if callable(close):
                self._guard(close)

    # -- a plugin's failure is a plugin error (exit 6), a built-in's a bug of graspaudit (exit 70)

    def _guard(self, call: Callable[[], Any]) -> Any:
        try:
            return call()
        except (GraspauditError, MemoryError, KeyboardInterrupt, StopIteration):
            raise
        except Exception as exc:  # noqa: BLE001 - only a plugin's failure is turned into an error here
            if self.source.plugin == "graspaudit":
                raise
            raise PluginError(f"scene source {self.name} (plugin {self.source.plugin}) failed on "
                              f"{self.label or self.name}: {type(exc).__name__}: {exc}",
                              hint="report it to the plugin's authors ('graspaudit plugins')") from None

    def _checked(self, opened: Any) -> Iterator[Observation]:
        iterator = self._guard(lambda: iter(opened))
        while True:
            try:
                obs = self._guard(lambda: next(iterator))
            except StopIteration:
                return
            yield self._observation(obs)

    def _observation(self, obs: Any) -> Observation:
        if not isinstance(obs, Observation):
            raise PluginError(f"scene source {self.name} (plugin {self.source.plugin}) gave a "
                              f"{type(obs).__name__}, not an Observation")
        return obs


def path_exists(text: str | Path) -> bool:
    """Whether ``text`` names an existing file or folder; a name no file can have (longer than
    the system allows, a NUL byte in it) names none, rather than raising."""
    try:
        return Path(text).expanduser().exists()
    except (OSError, ValueError):
        return False


def resolve_source(source: str | Path, *, where: str = "--data") -> ResolvedSource:
    """The registered scene source that reads ``source`` (the order is in the module's docstring);
    ``where`` names the option or key in the one-line error when none does."""
    from graspaudit.plugins import get_registry

    sources = get_registry().scene_sources
    label = str(source)
    if not label:
        raise BadInputError(f"{where} is empty", hint=_hint(sources))
    uri = _URI.match(label) if isinstance(source, str) or not path_exists(label) else None
    if uri and uri.group(1).lower() in sources:
        found = sources[uri.group(1).lower()]
        rest, options = uri.group(2), {}
        if "?" in rest and not path_exists(rest):
            rest, query = rest.rsplit("?", 1)
            options = _options(found, query, f"{where} {shown(label)}")
        spec = {"path": rest} if rest else {}
        return ResolvedSource(found, {**spec, **options}, label, "uri")
    if label.lower() in sources and not path_exists(label):
        return ResolvedSource(sources[label.lower()], {}, label, "name")
    path = Path(label).expanduser()
    if path_exists(label):
        for candidate in sorted(sources.values(), key=lambda s: s.plugin == "graspaudit"):
            claims = getattr(candidate, "claims", None)
            if claims is not None and ResolvedSource(candidate, label=label)._guard(lambda: claims(path)):
                return ResolvedSource(candidate, {"path": str(path)}, label, "path")
        kind = "folder" if path.is_dir() else "file"
        raise BadInputError(f"{where} {shown(label)}: no scene source can read this {kind}", hint=_hint(sources))
    from graspaudit.sim.spec import bundled_specs

    if label in bundled_specs() and "sim" in sources:
        return ResolvedSource(sources["sim"], {"path": label}, label, "bundled spec")
    if uri:
        raise BadInputError(f"{where} {shown(label)}: there is no scene source {shown(uri.group(1))!r}, and no "
                            "such file",
                            hint=_hint(sources))
    raise BadInputError(f"{where} {shown(label)} does not exist, and no scene source or bundled scene spec has "
                        "that name",
                        hint=_hint(sources))


def with_options(source: str | Path | None, options: Mapping[str, Any], *, where: str = "--data",
                 flags: Mapping[str, str] | None = None) -> str | Path | None:
    """``source`` with scene-source options added (``None`` values left out), as
    ``NAME:PATH?key=value&...``; ``source`` itself where there are none. This is how a command's
    ``--color-topic`` reaches the MCAP source, through every audit and into the forked checks:
    the result is a source string like any other. ``flags`` names each option as the user gave
    it (``{"color_topic": "--color-topic"}``) in the one-line error where the source takes no
    such option (a scene spec given ``--color-topic``) or there is no source (no ``--data``)."""
    given = {key: str(value) for key, value in options.items() if value is not None}
    if not given:
        return source
    named = " and ".join((flags or {}).get(key, key) for key in given)
    if source is None:
        verb = "names" if len(given) == 1 else "name"
        raise BadInputError(f"{named} {verb} what to read from recorded scenes, and no {where} was given",
                            hint=f"give the recording as {where} FILE.mcap")
    resolved = resolve_source(source, where=where)
    unknown = [key for key in given if key not in resolved.source.options]
    if unknown:
        raise BadInputError(f"{' and '.join((flags or {}).get(k, k) for k in unknown)} does not apply to {where} "
                            f"{resolved.label}: the {resolved.name} scene source reads it, and "
                            f"{_takes(resolved.source)}",
                            hint=f"give {where} a recording the option applies to (an MCAP file for the topics)")
    spec = {**resolved.spec, **given}
    path = spec.pop("path", "")
    return f"{resolved.name}:{path}?{urlencode(sorted(spec.items()), safe='/')}"


def _options(source: SceneSource, query: str, what: str) -> dict[str, str]:
    """The ``key=value&...`` after a source's path: keys the source declares, each once."""
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=True)
    except ValueError:
        raise BadInputError(f"{what}: {query!r} after '?' is not key=value&key=value",
                            hint=f"the {source.name} scene source takes "
                                 f"{', '.join(source.options) or 'no options'}") from None
    out: dict[str, str] = {}
    for key, value in pairs:
        if key not in source.options:
            raise BadInputError(f"{what}: the {source.name} scene source has no option {key!r}; {_takes(source)}",
                                hint="options go after the path as ?key=value&key=value (docs/scenes.md)")
        if key in out:
            raise BadInputError(f"{what}: option {key!r} is given twice", hint="give each option once")
        if not value:
            raise BadInputError(f"{what}: option {key!r} is empty", hint=f"give {key}=VALUE, or leave it out")
        out[key] = value
    return out


def _takes(source: SceneSource) -> str:
    return f"it takes {', '.join(source.options)}" if source.options else "it takes no options"


def open_scenes(source: str | Path, n: int | None, seed: int, *, where: str = "--data",
                progress: Progress | None = None) -> list[Observation]:
    """``n`` Observations of ``source`` (a registered source's ``NAME:PATH`` or name, a file or
    folder a source claims, a bundled scene spec): generated from seeds ``seed ..``, or a seeded
    choice of recorded frames (all of them where ``n`` is None)."""
    return resolve_source(source, where=where).observations(n, seed, progress)


def split_scenes(source: str | Path, n_train: int, n_test: int, seed: int, *, where: str = "--data",
                 train: bool = True, progress: Callable[[str, int, int], None] | None = None
                 ) -> tuple[list[Observation], list[Observation]]:
    """Scenes to fit on and held-out scenes to test on. Generated: ``n_train`` from ``seed``, then
    ``n_test`` from ``seed + n_train``; recorded: every frame shuffled by ``seed``, the test frames
    from the end (at most a fifth of them, at least one), the training frames from the start.
    ``train=False`` leaves the training scenes out (a cached fit needs only the test)."""
    resolved = resolve_source(source, where=where)

    def stage(label: str) -> Progress | None:
        return None if progress is None else (lambda done, total: progress(label, done, total))

    if resolved.generated:
        fit = resolved.observations(n_train, seed, stage("rendering")) if train else []
        return fit, resolved.observations(n_test, seed + n_train, stage("held out"))
    frames = resolved.observations(None, seed, stage("reading"))
    if len(frames) < 2:
        raise BadInputError(f"{where} {resolved.label} holds {len(frames)} frame(s); fitting needs some to fit on "
                            "and some to test on")
    order = np.random.default_rng(seed).permutation(len(frames)).tolist()
    test_n = min(n_test, max(1, len(frames) // 5))
    train_n = min(n_train, len(frames) - test_n)
    fit = [frames[i] for i in order[:train_n]] if train else []
    return fit, [frames[i] for i in order[len(frames) - test_n:]]


def _indexable(opened: Any) -> bool:
    """A sequence of frames (a list, a dataset), not a mapping or a stream."""
    return hasattr(opened, "__len__") and hasattr(opened, "__getitem__") and not isinstance(opened, Mapping)


def _choice(total: int, n: int | None, seed: int) -> list[int]:
    """Which of ``total`` frames to take: all where ``n`` is None or not less, else a seeded
    choice of ``n`` in recorded order."""
    if n is None or total <= n:
        return list(range(total))
    return [int(i) for i in np.sort(np.random.default_rng(seed).choice(total, n, replace=False))]


def _hint(sources: dict[str, SceneSource]) -> str:
    from graspaudit.sim.spec import bundled_specs

    return (f"give a bundled scene spec ({', '.join(sorted(bundled_specs()))}), a file or folder a scene source "
            f"reads, or NAME:PATH of a registered scene source ({', '.join(sorted(sources))})")
