"""The structure of an MCAP file: is it one, is it whole, what it holds, and its damage in words.

A file is checked before its first message is read: magic, footer, index (and the index's
CRC), channels and message counts. Damage is reported as :class:`Unreadable` (so the caller
can count the frames still readable) or, for what is not an MCAP at all, ``BadInputError``.
"""

from __future__ import annotations

import contextlib
import io
import json
import struct
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from mcap.reader import SeekingReader
from mcap.stream_reader import CRCValidationError

from graspaudit.errors import BadInputError
from graspaudit.limits import LimitExceeded, check_limit
from graspaudit.sources import ros_msgs as rm
from graspaudit.sources.mcap_records import iter_messages

MAGIC = b"\x89MCAP0\r\n"
_SIGNATURES = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image", None), (b"\xff\xd8\xff", "a JPEG image", None),
    (b"II*\x00", "a TIFF image", None), (b"MM\x00*", "a TIFF image", None),
    (b"\x93NUMPY", "a NumPy .npy file", None),
    (b"#ROSBAG", "a ROS 1 bag", "convert it with `mcap convert FILE.bag FILE.mcap`"),
    (b"SQLite format 3\x00", "an SQLite file (a ROS 2 .db3 bag?)",
     "convert it with `mcap convert FILE.db3 FILE.mcap` or record with `ros2 bag record -s mcap`"),
    (b"PK\x03\x04", "a zip archive", "unpack it first"), (b"\x1f\x8b", "a gzip file", "unpack it first"),
)
RECOPY = "re-copy the file, or record it again"


@dataclass(frozen=True)
class TopicInfo:
    """A topic as the file describes it; ``count`` is None where the file has no index."""

    schema: str
    encoding: str
    count: int | None


class Unreadable(Exception):
    """The MCAP at ``path`` is damaged (``problem``), or ends early (``truncated``)."""

    def __init__(self, problem: str, path: Path, size: int, truncated: bool = False):
        super().__init__(problem)
        self.problem, self.path, self.size, self.truncated = problem, path, size, truncated


@dataclass
class Recording:
    """What the file's structure says, before any message is read.

    Records are read with a size limit of the file's size: a damaged length field then fails
    at once instead of asking for gigabytes.
    """

    path: Path
    name: str
    size: int
    library: str
    profile: str
    topics: dict[str, TopicInfo]
    chunks: list[tuple[int, int, str]]  # start, end, compression
    message_count: int | None
    start_ns: int | None
    end_ns: int | None
    indexed: bool


def _locate(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():  # a rosbag2 folder: metadata.yaml and one .mcap per split
        found = sorted(p.glob("*.mcap"))
        if len(found) == 1:
            return found[0]
        if not found:
            raise BadInputError(f"{p} is a folder with no .mcap file in it", hint="pass the .mcap file")
        raise BadInputError(f"{p} holds {len(found)} .mcap files ({', '.join(f.name for f in found[:3])}, ...)",
                            hint="pass one of them")
    if not p.is_file():
        raise BadInputError(f"{p}: no such file", hint="check the path")
    return p


def _check_magic(path: Path, size: int) -> None:
    if size == 0:
        raise BadInputError(f"{path.name} is empty (0 bytes), not an MCAP recording", hint=RECOPY)
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError as exc:
        raise BadInputError(f"{path.name} cannot be read ({exc.strerror or exc})",
                            hint="check the file's permissions") from None
    if head.startswith(MAGIC) or MAGIC.startswith(head):
        if size < 2 * len(MAGIC) + 9:
            raise BadInputError(f"{path.name} is truncated: it is {size} bytes, not even a complete MCAP "
                                "header; no frames were readable", hint=RECOPY)
        return
    what, hint = next(((w, h) for sig, w, h in _SIGNATURES if head.startswith(sig)), (None, None))
    if what is None:
        raise BadInputError(f"{path.name} is not an MCAP recording: its {size} bytes do not start with the "
                            "MCAP magic", hint=f"pass the .mcap file the recorder wrote; {RECOPY}")
    raise BadInputError(f"{path.name} is {what}, not an MCAP recording",
                        hint=hint or "pass the .mcap file the recorder wrote (ros2 bag record -s mcap)")


def _describe(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def open_recording(path: str | Path, validate: bool) -> Recording:
    """Check a file is a whole MCAP and read its channels from its index (or one linear pass).

    Raises BadInputError for what is not an MCAP at all, and :class:`Unreadable` for an MCAP
    that is truncated or damaged, so the caller can count what was still readable.
    """
    p = _locate(path)
    size = p.stat().st_size
    _check_magic(p, size)
    with open(p, "rb") as f:
        f.seek(max(0, size - len(MAGIC) - 29))  # the footer record is 29 bytes, then the magic
        footer = f.read(29 + len(MAGIC))
        if len(footer) < 29 + len(MAGIC) or footer[-len(MAGIC):] != MAGIC:
            raise Unreadable("truncated", p, size, truncated=True)
        f.seek(0)
        try:
            reader = SeekingReader(f, validate_crcs=validate, record_size_limit=size)
            header = reader.get_header()
            summary = reader.get_summary()
        except LimitExceeded:
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged file can raise anything from the parser
            raise Unreadable(f"its footer or index cannot be read ({_describe(exc)})", p, size) from None
        _, _, summary_start, _, summary_crc = struct.unpack("<BQQQI", footer[:29])
        if validate and summary is not None and summary_crc:
            f.seek(summary_start)
            if zlib.crc32(f.read(size - len(MAGIC) - 4 - summary_start)) != summary_crc:
                raise Unreadable("its index (summary section) fails its CRC check", p, size)
    if summary is None or summary.statistics is None or not summary.channels:
        return _scan(p, size, header.library, header.profile, validate)
    st = summary.statistics
    check_limit(st.message_count + len(summary.channels) + len(summary.schemas) + len(summary.chunk_indexes),
                "mcap_records", f"{p.name} (its index lists {st.message_count:,} messages)")
    for c in summary.chunk_indexes:
        check_limit(c.uncompressed_size, "mcap_chunk_bytes",
                    f"{p.name}: its index lists a chunk of {c.uncompressed_size:,} bytes once decompressed")
    counts: Counter[str] = Counter()
    infos: dict[str, TopicInfo] = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        counts[ch.topic] += st.channel_message_counts.get(cid, 0)
        infos[ch.topic] = TopicInfo(rm.schema_key(schema.name) if schema else "", ch.message_encoding, 0)
    infos = {t: TopicInfo(i.schema, i.encoding, counts[t]) for t, i in infos.items()}
    chunks = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length, c.compression)
              for c in summary.chunk_indexes]
    return Recording(p, p.name, size, header.library, header.profile, infos, chunks, st.message_count,
                     st.message_start_time if st.message_count else None,
                     st.message_end_time if st.message_count else None, True)


def _scan(p: Path, size: int, library: str, profile: str, validate: bool) -> Recording:
    """A file without an index: one linear pass for its channels and message counts."""
    infos: dict[str, TopicInfo] = {}
    counts: Counter[str] = Counter()
    first = last = None
    with open(p, "rb") as f:
        try:
            for schema, channel, message in iter_messages(f, size, p.name, validate):
                counts[channel.topic] += 1
                infos.setdefault(channel.topic, TopicInfo(rm.schema_key(schema.name) if schema else "",
                                                          channel.message_encoding, 0))
                first = message.log_time if first is None else min(first, message.log_time)
                last = message.log_time if last is None else max(last, message.log_time)
        except LimitExceeded:
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged file can raise anything from the parser
            raise Unreadable(_describe(exc), p, size) from None
    infos = {t: TopicInfo(i.schema, i.encoding, counts[t]) for t, i in infos.items()}
    return Recording(p, p.name, size, library, profile, infos, [], sum(counts.values()), first, last, False)


# ---------------------------------------------------------------- decoding


class Decoders:
    """One decoding function per channel: CDR (ROS 2), JSON (Foxglove) or protobuf (Foxglove)."""

    def __init__(self) -> None:
        self._by_channel: dict[int, Callable[[bytes], Any]] = {}
        self._ros: Any = None
        self._protobuf: Any = None

    def decode(self, schema: Any, channel: Any, data: bytes, where: str) -> Any:
        fn = self._by_channel.get(channel.id)
        if fn is None:
            fn = self._by_channel[channel.id] = self._make(schema, channel, where)
        try:
            return fn(data)
        except Exception as exc:  # noqa: BLE001 - bytes a decoder cannot parse: the file is damaged
            raise BadInputError(f"{where} cannot be decoded ({_describe(exc)})",
                                hint="the recording is damaged; " + RECOPY) from None

    def _make(self, schema: Any, channel: Any, where: str) -> Callable[[bytes], Any]:
        encoding = channel.message_encoding
        if encoding == "json":
            return json.loads
        try:
            if encoding == "cdr" and schema is not None and schema.encoding == "ros2msg":
                if self._ros is None:
                    from mcap_ros2.decoder import DecoderFactory
                    self._ros = DecoderFactory()
                with contextlib.redirect_stderr(io.StringIO()):  # its parser prints "Error with: ..." itself
                    fn = self._ros.decoder_for(encoding, schema)
            elif encoding == "protobuf" and schema is not None:
                if self._protobuf is None:
                    try:
                        from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
                    except ImportError:
                        raise BadInputError(f"{where} is protobuf-encoded, and mcap-protobuf-support is "
                                            "not installed", hint="pip install mcap-protobuf-support") from None
                    self._protobuf = ProtobufFactory()
                fn = self._protobuf.decoder_for(encoding, schema)
            else:
                fn = None
        except BadInputError:
            raise
        except Exception as exc:  # noqa: BLE001 - a schema the decoder library cannot parse
            raise BadInputError(f"{where}: its schema cannot be parsed ({_describe(exc)})",
                                hint="the recording is damaged") from None
        if fn is None:
            kind = getattr(schema, "encoding", "no schema")
            raise BadInputError(f"{where} is {encoding!r} with schema encoding {kind!r}, which graspaudit "
                                "cannot decode (it reads cdr/ros2msg, json and protobuf)",
                                hint="record with ros2 bag record -s mcap, or Foxglove's json/protobuf schemas")
        return fn


# ---------------------------------------------------------------- damage


def _chunk_at(rec: Recording | None, position: int) -> tuple[int, str] | None:
    for start, end, compression in (rec.chunks if rec else []):
        if start < position <= end:
            return start, compression
    return None


def _damage(exc: BaseException, where_byte: int, compression: str | None) -> str:
    module = type(exc).__module__ or ""
    if isinstance(exc, CRCValidationError):
        return f"the chunk at byte {where_byte} fails its CRC check"
    if "zstd" in module or "lz4" in module or (compression not in (None, "", "none") and "compress" in str(exc)):
        return f"the {compression or ''} chunk at byte {where_byte} does not decompress ({_describe(exc)})"
    return f"the record at byte {where_byte} cannot be read ({_describe(exc)})"


def damaged_error(rec: Recording, position: int, last_good: int, exc: BaseException, readable: int,
                  total: int | None) -> BadInputError:
    """The error for damage met mid-read, with how many frames were readable before it."""
    chunk = _chunk_at(rec, position)
    byte = chunk[0] if chunk else last_good
    of = f" of {total}" if total is not None else ""
    return BadInputError(f"{rec.name} is damaged: {_damage(exc, byte, chunk[1] if chunk else None)}; "
                         f"{readable}{of} frames were readable before byte {byte}",
                         hint=f"{RECOPY}; `mcap doctor FILE` shows the damage")


def readable_stamps(p: Path) -> tuple[dict[str, TopicInfo], dict[str, list[int]], int]:
    """What a linear, CRC-checked read gets before the damage: topics, image stamps, last good byte."""
    stamps: dict[str, list[int]] = {}
    infos: dict[str, TopicInfo] = {}
    decoders = Decoders()
    good = len(MAGIC)
    with open(p, "rb") as f:
        try:
            for schema, channel, message in iter_messages(f, p.stat().st_size, p.name, True):
                name = rm.schema_key(schema.name) if schema else ""
                infos.setdefault(channel.topic, TopicInfo(name, channel.message_encoding, None))
                if name in rm.IMAGE_SCHEMAS:
                    decoded = decoders.decode(schema, channel, message.data, channel.topic)
                    stamps.setdefault(channel.topic, []).append(rm.stamp_ns(decoded) or message.log_time)
                good = f.tell()
        except LimitExceeded:
            raise
        except Exception:  # noqa: BLE001 - the damage itself: we only count what came before it
            pass
    return infos, stamps, good
