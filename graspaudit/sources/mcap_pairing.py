"""Pairing colour frames with depth, camera info, masks and ground truth by time stamp."""

from __future__ import annotations

from bisect import insort
from dataclasses import dataclass, field
from typing import Any


# ---------------------------------------------------------------- pairing by timestamp


@dataclass(order=True)
class Item:
    """One decoded message waiting to be paired: its stamp (ns) and what it carries."""

    stamp: int
    seq: int
    payload: Any = field(compare=False)
    where: str = field(compare=False)


@dataclass
class _Stream:
    latest_only: bool  # camera info: the nearest one, shared by frames; others: used once
    items: list[Item] = field(default_factory=list)
    newest: int | None = None
    done: bool = False


class Pairer:
    """Pairs each colour frame, in time order, with the nearest unused message of every other
    stream within the tolerance (camera info: the nearest, whatever its distance).

    A colour frame is decided once every stream has a message later than it by more than the
    tolerance (or has ended, or the colour stream is ``horizon`` ahead), so memory holds only
    frames still waiting. A colour frame without depth is skipped and counted, as is depth
    no colour frame took.
    """

    def __init__(self, streams: dict[str, bool], tolerance_ns: int, horizon_ns: int | None = None):
        self.tolerance = tolerance_ns
        self.horizon = horizon_ns if horizon_ns is not None else max(1_000_000_000, 10 * tolerance_ns)
        self.streams = {role: _Stream(latest) for role, latest in streams.items()}
        self.pending: list[Item] = []
        self.color_newest: int | None = None
        self.unpaired_color = self.unpaired_depth = 0
        self.nearest_miss_ns: int | None = None
        self._seq = 0

    def push(self, role: str, item: Item) -> list[tuple[Item, dict[str, Item]]]:
        self._seq += 1
        item.seq = self._seq
        if role == "color":
            insort(self.pending, item)
            self.color_newest = item.stamp if self.color_newest is None else max(self.color_newest, item.stamp)
        else:
            s = self.streams[role]
            insort(s.items, item)
            s.newest = item.stamp if s.newest is None else max(s.newest, item.stamp)
            if not self.pending:  # nothing to pair with yet: keep only the last horizon
                floor = s.newest - self.horizon
                self._prune(role, s, floor if self.color_newest is None else max(floor, self.color_newest))
        return self._drain()

    def finish(self) -> list[tuple[Item, dict[str, Item]]]:
        for s in self.streams.values():
            s.done = True
        out = self._drain()
        if "depth" in self.streams:
            self.unpaired_depth += len(self.streams["depth"].items)
            self.streams["depth"].items.clear()
        return out

    def _ready(self, c: Item) -> bool:
        if self.color_newest - c.stamp > self.horizon:
            return True
        for s in self.streams.values():
            if s.done:
                continue
            if (not s.items) if s.latest_only else (s.newest is None or s.newest <= c.stamp + self.tolerance):
                return False
        return True

    def _drain(self) -> list[tuple[Item, dict[str, Item]]]:
        out = []
        while self.pending and self._ready(self.pending[0]):
            c = self.pending.pop(0)
            matched = {}
            for role, s in self.streams.items():
                near = [m for m in s.items if s.latest_only or abs(m.stamp - c.stamp) <= self.tolerance]
                if near:
                    best = min(near, key=lambda m: (abs(m.stamp - c.stamp), m.stamp))
                    matched[role] = best
                    if not s.latest_only:
                        s.items.remove(best)
                elif role == "depth" and s.items:
                    miss = min(abs(m.stamp - c.stamp) for m in s.items)
                    self.nearest_miss_ns = miss if self.nearest_miss_ns is None else min(self.nearest_miss_ns, miss)
            if "depth" in matched or "depth" not in self.streams:
                out.append((c, matched))
            else:
                self.unpaired_color += 1
            for role, s in self.streams.items():
                self._prune(role, s, c.stamp)
        return out

    def _prune(self, role: str, s: _Stream, stamp: int) -> None:
        """Drop what no later colour frame (none older than ``stamp``) can take."""
        if s.latest_only:
            older = [m for m in s.items if m.stamp <= stamp]
            if len(older) > 1:
                s.items = s.items[len(older) - 1:]
            return
        keep = [m for m in s.items if m.stamp >= stamp - self.tolerance]
        if role == "depth":
            self.unpaired_depth += len(s.items) - len(keep)
        s.items = keep


# ---------------------------------------------------------------- reading
