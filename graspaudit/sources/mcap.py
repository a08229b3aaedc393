"""MCAP recordings as a scene source: ROS 2 and Foxglove camera topics in, Observations out.

``read_mcap`` checks the whole file's structure and topics before the first frame, then
streams: one linear pass, colour and depth paired by timestamp, so only frames waiting for
their partner are in memory. Every damaged or unfit input is a one-line ``BadInputError``
saying how much was readable; nothing is dropped quietly (unpaired frames are counted in
``McapFrames.stats`` and ``mcap_info``). ``write_mcap`` records Observations as ROS 2 topics.
See docs/mcap.md.
"""

from __future__ import annotations

import json
from bisect import insort
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

from mcap.reader import NonSeekingReader

from graspaudit.errors import BadInputError
from graspaudit.observation import Observation
from graspaudit.sources import ros_msgs as rm
from graspaudit.sources.mcap_read import (MAGIC, Decoders, Recording, TopicInfo, Unreadable, damaged_error,
                                          open_recording, readable_stamps)
from graspaudit.sources.mcap_write import write_mcap
from graspaudit.sources.ros_msgs import McapTopics

__all__ = ["McapTopics", "McapFrames", "read_mcap", "mcap_info", "write_mcap", "DEFAULT_TOLERANCE_MS"]

DEFAULT_TOLERANCE_MS = 20.0
_WORDS = {"color": "colour image", "depth": "depth image", "camera_info": "camera info", "gt": "ground truth"}


# ---------------------------------------------------------------- which topic is what


@dataclass(frozen=True)
class Plan:
    """The topics a read uses, by role."""

    color: str
    depth: str
    camera_info: str | None
    masks: dict[str, str]
    ground_truth: str | None
    naming: str
    schemas: dict[str, str]

    @property
    def roles(self) -> dict[str, str]:
        roles = {self.color: "color", self.depth: "depth"}
        if self.camera_info:
            roles[self.camera_info] = "camera_info"
        roles.update({t: f"mask:{n}" for n, t in self.masks.items()})
        if self.ground_truth:
            roles[self.ground_truth] = "gt"
        return roles


def _listing(infos: dict[str, TopicInfo], only: set[str] | None = None, most: int = 8) -> str:
    rows = [f"{t} ({i.schema or i.encoding or 'no schema'})" for t, i in sorted(infos.items())
            if only is None or i.schema in only]
    if not rows:
        return "none"
    return ", ".join(rows[:most]) + (f" and {len(rows) - most} more" if len(rows) > most else "")


def resolve_topics(name: str, infos: dict[str, TopicInfo], topics: McapTopics,
                   require_messages: bool = True) -> Plan:
    """Pick each role's topic: the user's, else the realsense-ros 4.x or older names the file has."""
    flags = [(topics.color, "--color-topic"), (topics.depth, "--depth-topic"),
             (topics.camera_info, "--camera-info-topic"), (topics.ground_truth, "--ground-truth-topic")]
    flags += [(t, f"mask {n!r}") for n, t in (topics.masks or {}).items()]
    for given, flag in flags:
        if given and given not in infos:
            raise BadInputError(f"{name} has no topic {given} (from {flag}); its topics are: {_listing(infos)}",
                                hint=f"pass one of its topics as {flag}")
    color, depth, naming = topics.color, topics.depth, "given"
    if color is None or depth is None:
        found = next((n for n in rm.NAMINGS if (color or n.color) in infos and (depth or n.depth) in infos), None)
        if found is None:
            _explain_missing(name, infos, color)
        color, depth, naming = color or found.color, depth or found.depth, found.name
    info_candidates = [topics.camera_info] if topics.camera_info else [
        color.rsplit("/", 1)[0] + "/camera_info", *(n.camera_info for n in rm.NAMINGS if n.color == color)]
    camera_info = next((t for t in info_candidates if t in infos), None)
    masks = dict(topics.masks) if topics.masks is not None else {
        t[len(rm.MASK_PREFIX):]: t for t in sorted(infos) if t.startswith(rm.MASK_PREFIX) and len(t) > len(rm.MASK_PREFIX)}
    gt = topics.ground_truth or (rm.GROUND_TRUTH_TOPIC if rm.GROUND_TRUTH_TOPIC in infos else None)
    wanted = [("color", color, rm.IMAGE_SCHEMAS), ("depth", depth, rm.IMAGE_SCHEMAS),
              ("camera_info", camera_info, rm.CALIBRATION_SCHEMAS)]
    wanted += [(f"'{n}' mask", t, rm.IMAGE_SCHEMAS) for n, t in masks.items()]
    for role, topic, schemas in wanted:
        if topic is not None and infos[topic].schema not in schemas:
            raise BadInputError(f"{name}: {topic} ({_WORDS.get(role, role)} topic) carries "
                                f"{infos[topic].schema or 'messages with no schema'}, which graspaudit cannot read "
                                f"as that (it reads {', '.join(sorted(schemas))})",
                                hint="pass the right topic: " + _listing(infos, schemas))
    if gt is not None and infos[gt].schema != rm.STRING_SCHEMA and infos[gt].encoding != "json":
        raise BadInputError(f"{name}: ground-truth topic {gt} carries {infos[gt].schema}, not JSON "
                            f"(a {rm.STRING_SCHEMA} or a json channel)", hint="see docs/mcap.md")
    used = [color, depth, camera_info, gt, *masks.values()]
    used = [t for t in used if t]
    if len(set(used)) != len(used):
        raise BadInputError(f"{name}: one topic is given two roles ({', '.join(used)})",
                            hint="give colour, depth, camera info and masks different topics")
    if require_messages:
        for role, topic in (("colour", color), ("depth", depth)):
            if infos[topic].count == 0:
                raise BadInputError(f"{name} has the {role} topic {topic}, but no messages on it",
                                    hint="check the recorder subscribed to the camera")
        camera_info = camera_info if camera_info and infos[camera_info].count != 0 else None
        gt = gt if gt and infos[gt].count != 0 else None
        masks = {n: t for n, t in masks.items() if infos[t].count != 0}
    return Plan(color, depth, camera_info, masks, gt, naming, {t: infos[t].schema for t in used})


def _explain_missing(name: str, infos: dict[str, TopicInfo], color: str | None) -> None:
    color = color or next((n.color for n in rm.NAMINGS if n.color in infos), None)
    if color is None:
        raise BadInputError(f"{name} has none of the colour/depth topics graspaudit looks for "
                            f"({rm.REALSENSE_4X.color} and {rm.REALSENSE_4X.depth}, or the older "
                            f"{rm.REALSENSE_LEGACY.color} and {rm.REALSENSE_LEGACY.depth}); "
                            f"its topics are: {_listing(infos)}", hint="pass --color-topic and --depth-topic")
    unaligned = next((n.unaligned_depth for n in rm.NAMINGS if n.unaligned_depth in infos), None)
    extra = f"; {unaligned} is there, but that depth is not aligned to colour" if unaligned else ""
    raise BadInputError(f"{name} has the colour topic {color} but no colour-aligned depth topic "
                        f"({' or '.join(n.depth for n in rm.NAMINGS)}){extra}; its image topics are: "
                        f"{_listing(infos, rm.IMAGE_SCHEMAS)}",
                        hint="pass --depth-topic, or record with align_depth.enable:=true")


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


def _tolerance_ns(tolerance_ms: float) -> int:
    try:
        value = float(tolerance_ms)
    except (TypeError, ValueError):
        value = float("nan")
    if not value >= 0 or value == float("inf"):
        raise BadInputError(f"the colour/depth sync tolerance {tolerance_ms!r} ms is not a number >= 0",
                            hint="pass milliseconds, e.g. 20")
    return int(round(value * 1e6))


def _open(path: str | Path, topics: McapTopics | None, validate: bool, tolerance_ns: int) -> Recording:
    try:
        return open_recording(path, validate)
    except Unreadable as u:
        raise _salvage_error(u, topics, tolerance_ns) from None


def _salvage_error(u: Unreadable, topics: McapTopics | None, tolerance_ns: int) -> BadInputError:
    """Count the frames a linear, CRC-checked read gets before the damage, and say so."""
    infos, stamps, good = readable_stamps(u.path)
    try:
        plan = resolve_topics(u.path.name, infos, topics or McapTopics(), require_messages=False)
    except BadInputError:
        plan = None
    what = "no colour/depth frames were readable" if infos else "no messages were readable"
    if plan is not None:
        pairer = Pairer({"depth": False}, tolerance_ns)
        items = sorted([(s, "color") for s in stamps.get(plan.color, [])] +
                       [(s, "depth") for s in stamps.get(plan.depth, [])])
        frames = sum(len(pairer.push(role, Item(s, 0, None, ""))) for s, role in items) + len(pairer.finish())
        what = f"{frames} frame{'s' if frames != 1 else ''} {'were' if frames != 1 else 'was'} readable"
    before = f" before byte {good}" if infos else ""
    if u.truncated:
        return BadInputError(f"{u.path.name} is truncated at byte {u.size}: {what}{before}",
                             hint="re-copy the file; if the recorder was killed, `mcap recover` rebuilds what is left")
    return BadInputError(f"{u.path.name} is damaged: {u.problem}; {what}{before}",
                         hint="re-copy the file, or record it again; `mcap doctor FILE` shows the damage")


def _normalise(role: str, schema: str, decoded: Any, log_time: int, where: str) -> Item:
    """A decoded message as an Item: its stamp (header stamp, else log time) and payload."""
    if role == "camera_info":
        return Item(rm.stamp_ns(decoded) or log_time, 0, rm.intrinsics_msg(decoded, where), where)
    if role == "gt":
        doc = decoded
        if schema == rm.STRING_SCHEMA:
            try:
                doc = json.loads(decoded.data)
            except ValueError as exc:
                raise BadInputError(f"{where} is not valid JSON ({exc})", hint="write the ground truth as JSON") from None
        stamp, gt, pose, meta = rm.parse_ground_truth(doc, where)
        return Item(stamp or log_time, 0, (gt, pose, meta), where)
    return Item(rm.stamp_ns(decoded) or log_time, 0, rm.image_msg(schema, decoded, where), where)


class McapFrames(Iterator[Observation]):
    """The Observations of one recording, read lazily; ``stats`` counts frames and unpaired ones."""

    def __init__(self, recording: Recording, plan: Plan, validate: bool, tolerance_ns: int):
        self.recording, self.plan, self.validate, self.tolerance_ns = recording, plan, validate, tolerance_ns
        self.stats = {"frames": 0, "color_messages": 0, "depth_messages": 0, "unpaired_color": 0,
                      "unpaired_depth": 0}
        self._observations = (self._observation(c, m) for c, m in self._pairs())

    def __iter__(self) -> "McapFrames":
        return self

    def __next__(self) -> Observation:
        return next(self._observations)

    def close(self) -> None:
        self._observations.close()

    def __enter__(self) -> "McapFrames":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _pairs(self, require_frames: bool = True) -> Iterator[tuple[Item, dict[str, Item]]]:
        rec, plan, name = self.recording, self.plan, self.recording.name
        roles = plan.roles
        seen: Counter[str] = Counter()
        decoders = Decoders()
        pairer = Pairer({r: r == "camera_info" for r in roles.values() if r != "color"}, self.tolerance_ns)
        with open(rec.path, "rb") as f:
            messages = NonSeekingReader(f, validate_crcs=self.validate, record_size_limit=rec.size).iter_messages(
                topics=list(roles), log_time_order=False)
            last_good = len(MAGIC)
            while True:
                try:
                    schema, channel, message = next(messages)
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001 - a damaged file can raise anything from the parser
                    readable = self.stats["frames"] + len(pairer.finish())
                    raise damaged_error(rec, f.tell(), last_good, exc, readable,
                                        rec.topics[plan.color].count) from None
                last_good = f.tell()
                topic, role = channel.topic, roles[channel.topic]
                seen[topic] += 1
                label = f"{_WORDS.get(role) or repr(role[5:]) + ' mask'} {seen[topic]} on {topic}"
                decoded = decoders.decode(schema, channel, message.data, f"{name}: {label}")
                try:
                    item = _normalise(role, plan.schemas[topic], decoded, message.log_time, f"{name}: {label}")
                except (AttributeError, TypeError, ValueError, KeyError, OverflowError) as exc:
                    # the file's own schema decides the decoded fields: a damaged or non-standard one lacks ours
                    raise BadInputError(f"{name}: {label} lacks the fields of {plan.schemas[topic]} ({exc})",
                                        hint="its schema is damaged or not the standard one; re-copy the file") from None
                item.where = label
                for pair in pairer.push(role, item):
                    self.stats["frames"] += 1
                    yield pair
        for pair in pairer.finish():
            self.stats["frames"] += 1
            yield pair
        self.stats.update(color_messages=seen[plan.color], depth_messages=seen[plan.depth],
                          unpaired_color=pairer.unpaired_color, unpaired_depth=pairer.unpaired_depth)
        for topic in roles:
            listed = rec.topics[topic].count
            if listed is not None and listed != seen[topic]:
                raise BadInputError(f"{name} is damaged: its index lists {listed} messages on {topic}, but "
                                    f"{seen[topic]} were found", hint="re-copy the file, or record it again")
        if self.stats["frames"] == 0 and require_frames:
            miss = pairer.nearest_miss_ns
            raise BadInputError(
                f"{name}: none of its {seen[plan.color]} colour frames on {plan.color} has a depth frame on "
                f"{plan.depth} within {self.tolerance_ns / 1e6:g} ms"
                + (f" (the nearest were {miss / 1e6:.1f} ms apart)" if miss is not None else ""),
                hint="pass a larger --sync-tolerance-ms, or check both topics come from the same camera")

    def _observation(self, c: Item, matched: dict[str, Item]) -> Observation:
        rec, plan, name = self.recording, self.plan, self.recording.name
        rgb = rm.color_pixels(c.payload, f"{name}: {c.where}")
        d = matched["depth"]
        depth = rm.depth_pixels(d.payload, f"{name}: {d.where}")
        h, w = rgb.shape[:2]
        if depth.shape != (h, w):
            raise BadInputError(f"{name}: {c.where} is {w}x{h}, but {d.where} is {depth.shape[1]}x{depth.shape[0]}",
                                hint="record depth aligned to colour (aligned_depth_to_color), or pass the "
                                     "matching --depth-topic")
        intrinsics = matched["camera_info"].payload if "camera_info" in matched else None
        if intrinsics is not None:
            if not intrinsics.width or not intrinsics.height:
                intrinsics = replace(intrinsics, width=w, height=h)
            elif (intrinsics.width, intrinsics.height) != (w, h):
                raise BadInputError(f"{name}: {matched['camera_info'].where} is for {intrinsics.width}x"
                                    f"{intrinsics.height} images, but {c.where} is {w}x{h}",
                                    hint="pass the colour camera's camera_info as --camera-info-topic")
        masks = {}
        for role, item in matched.items():
            if role.startswith("mask:"):
                mask = rm.mask_pixels(item.payload, role[5:], f"{name}: {item.where}")
                if mask.shape != (h, w):
                    raise BadInputError(f"{name}: {item.where} is {mask.shape[1]}x{mask.shape[0]}, but {c.where} "
                                        f"is {w}x{h}", hint="record masks at the colour image's size")
                masks[role[5:]] = mask
        gt, pose, recorded = matched["gt"].payload if "gt" in matched else ({}, None, {})
        meta = {"source": "mcap", "path": str(rec.path), "timestamp_ns": c.stamp,
                "color_topic": plan.color, "depth_topic": plan.depth}
        if recorded:
            meta["recorded"] = recorded
        return Observation(rgb, depth, intrinsics, pose, masks, gt, meta)


def read_mcap(path: str | Path, topics: McapTopics | None = None, validate: bool = True, *,
              tolerance_ms: float = DEFAULT_TOLERANCE_MS) -> McapFrames:
    """The Observations of an MCAP recording, lazily. Checks the file and its topics now
    (``BadInputError``), then reads frame by frame; ``validate`` checks chunk and index CRCs."""
    tolerance_ns = _tolerance_ns(tolerance_ms)
    topics = topics or McapTopics()
    recording = _open(path, topics, validate, tolerance_ns)
    plan = resolve_topics(recording.name, recording.topics, topics)
    return McapFrames(recording, plan, validate, tolerance_ns)


def mcap_info(path: str | Path, topics: McapTopics | None = None, validate: bool = True, *,
              tolerance_ms: float = DEFAULT_TOLERANCE_MS) -> dict[str, Any]:
    """A summary of a recording: channels, message counts, time range, the topics a read would use
    and how many colour/depth pairs it gets (one pass over those topics, no pixels decoded)."""
    tolerance_ns = _tolerance_ns(tolerance_ms)
    topics = topics or McapTopics()
    rec = _open(path, topics, validate, tolerance_ns)
    span = (rec.end_ns - rec.start_ns) / 1e9 if rec.start_ns is not None else None
    info: dict[str, Any] = {
        "path": str(rec.path), "bytes": rec.size, "library": rec.library, "profile": rec.profile,
        "indexed": rec.indexed, "message_count": rec.message_count, "start_time_ns": rec.start_ns,
        "end_time_ns": rec.end_ns, "duration_s": span, "chunks": len(rec.chunks),
        "compression": sorted({c for _, _, c in rec.chunks}),
        "channels": [{"topic": t, "schema": i.schema, "message_encoding": i.encoding, "message_count": i.count}
                     for t, i in sorted(rec.topics.items())],
        "tolerance_ms": tolerance_ns / 1e6}
    try:
        plan = resolve_topics(rec.name, rec.topics, topics)
    except BadInputError as exc:
        info.update(naming=None, color_topic=None, depth_topic=None, frames=None, problem=exc.one_line())
        return info
    info.update(naming=plan.naming, color_topic=plan.color, depth_topic=plan.depth,
                camera_info_topic=plan.camera_info, mask_topics=dict(plan.masks), ground_truth_topic=plan.ground_truth)
    frames = McapFrames(rec, plan, validate, tolerance_ns)
    for _ in frames._pairs(require_frames=False):
        pass
    info.update(frames.stats)
    return info
