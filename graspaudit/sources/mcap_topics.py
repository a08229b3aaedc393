"""Which topics of an MCAP recording carry colour, depth, camera info, masks and ground truth."""

from __future__ import annotations

from dataclasses import dataclass

from graspaudit.errors import BadInputError
from graspaudit.sources import ros_msgs as rm
from graspaudit.sources.mcap_read import TopicInfo
from graspaudit.sources.ros_msgs import McapTopics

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
