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
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterator

from graspaudit.errors import BadInputError
from graspaudit.limits import LimitExceeded
from graspaudit.observation import Observation
from graspaudit.sources import ros_msgs as rm
from graspaudit.sources.mcap_read import (MAGIC, Decoders, Recording, Unreadable, damaged_error,
                                          open_recording, readable_stamps)
from graspaudit.sources.mcap_pairing import Item, Pairer
from graspaudit.sources.mcap_records import iter_messages
from graspaudit.sources.mcap_topics import _WORDS, Plan, resolve_topics
from graspaudit.sources.mcap_write import write_mcap
from graspaudit.sources.ros_msgs import McapTopics

__all__ = ["McapTopics", "McapFrames", "read_mcap", "mcap_info", "write_mcap", "DEFAULT_TOLERANCE_MS"]

DEFAULT_TOLERANCE_MS = 20.0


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
            messages = iter_messages(f, rec.size, name, self.validate, topics=list(roles))
            last_good = len(MAGIC)
            while True:
                try:
                    schema, channel, message = next(messages)
                except StopIteration:
                    break
                except LimitExceeded:
                    raise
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
