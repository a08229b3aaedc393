"""MCAP records read under the limits: chunk sizes checked before decompressing, records counted.

The mcap library decompresses a chunk into whatever size its header declares and then walks
every record inside it; 16 KB of zstd can declare gigabytes of zeros, which it would allocate
and then walk as hundreds of millions of empty records. Here each chunk's declared size is
checked against ``Limits.mcap_chunk_bytes`` *before* it is decompressed, the real output is
capped at that declared size (a header may lie), and every record, inside chunks or out, is
counted against ``Limits.mcap_records``. Over a limit: :class:`~graspaudit.limits.LimitExceeded`
(exit 3). Damage (a chunk that does not decompress, a record that runs past its chunk) raises
:class:`~mcap.exceptions.McapError`, which the readers report with what was readable.
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import IO, Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from graspaudit.limits import LimitExceeded, check_limit, current_limits

#: decompressed output is taken in pieces this big, so a lying header costs at most one piece
PIECE = 1 << 20
_OPCODE_LENGTH = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def iter_messages(f: IO[bytes], size: int, name: str, validate: bool,
                  topics: Iterable[str] | None = None) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """The messages of an MCAP in file order, as ``(schema, channel, message)``, like the mcap
    library's ``NonSeekingReader.iter_messages(log_time_order=False)``, under the limits."""
    wanted = set(topics) if topics is not None else None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    count = _Count(current_limits().mcap_records, name)
    # records outside chunks are read whole: bounded by the file's size, as a damaged length must be
    reader = StreamReader(f, emit_chunks=True, validate_crcs=validate, record_size_limit=size)
    for record in reader.records:
        if isinstance(record, Chunk):
            inner: Iterable[object] = _chunk_records(record, name, validate, count)
        else:
            count.add(1)
            inner = (record,)
        for item in inner:
            if isinstance(item, Schema):
                schemas[item.id] = item
            elif isinstance(item, Channel):
                if item.schema_id != 0 and item.schema_id not in schemas:
                    raise McapError(f"no schema record found with id {item.schema_id}")
                channels[item.id] = item
            elif isinstance(item, Message):
                check_limit(len(item.data), "mcap_chunk_bytes", f"{name}: a message of {len(item.data):,} bytes")
                channel = channels.get(item.channel_id)
                if channel is None:
                    raise McapError(f"no channel record found with id {item.channel_id}")
                if wanted is None or channel.topic in wanted:
                    yield (schemas[channel.schema_id] if channel.schema_id else None), channel, item


class _Count:
    """Records read so far, against ``Limits.mcap_records``."""

    def __init__(self, most: int, name: str):
        self.left, self.most, self.name = most, most, name

    def add(self, n: int) -> None:
        self.left -= n
        if self.left < 0:
            raise LimitExceeded(f"{self.name} (more than {self.most:,} records)", "mcap_records")


def _chunk_records(chunk: Chunk, name: str, validate: bool, count: _Count) -> Iterator[object]:
    """The schema, channel and message records of one chunk, decompressed under the limit."""
    check_limit(chunk.uncompressed_size, "mcap_chunk_bytes",
                f"{name}: a {chunk.compression or 'uncompressed'} chunk of {chunk.uncompressed_size:,} bytes "
                "once decompressed")
    data = decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
    if validate and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=zlib.crc32(data), record=chunk)
    return _parse(data, count)


def decompress(compression: str, data: bytes, declared: int) -> bytes | bytearray:
    """A chunk's records: at most ``declared`` bytes come out, whatever the compressed stream holds."""
    if compression in ("", "none"):
        return data
    if compression == "zstd":
        import zstandard

        try:
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
            pieces = _capped(reader.read, declared)
        except zstandard.ZstdError as exc:
            raise McapError(f"zstd chunk does not decompress ({exc})") from None
    elif compression == "lz4":
        import lz4.frame

        decompressor = lz4.frame.LZ4FrameDecompressor()
        fed = [False]

        def read(n: int) -> bytes:
            if decompressor.eof:
                return b""
            piece = decompressor.decompress(b"" if fed[0] else data, max_length=n)
            fed[0] = True
            if not piece and decompressor.needs_input:
                raise McapError("lz4 chunk does not decompress (it ends early)")
            return piece

        try:
            pieces = _capped(read, declared)
        except RuntimeError as exc:
            raise McapError(f"lz4 chunk does not decompress ({exc})") from None
    else:
        raise McapError(f"unsupported compression type {compression}")
    if len(pieces) != declared:
        raise McapError(f"{compression} chunk decompresses to {len(pieces):,} bytes, not the "
                        f"{declared:,} its header declares")
    return pieces


def _capped(read, declared: int) -> bytearray:
    out = bytearray()
    while True:
        piece = read(min(PIECE, declared + 1 - len(out)) or 1)
        if not piece:
            return out
        out += piece
        if len(out) > declared:
            raise McapError(f"chunk decompresses to more than the {declared:,} bytes its header declares")


def _parse(data: bytes | bytearray, count: _Count) -> Iterator[object]:
    """The schema, channel and message records of decompressed chunk data, each record (kept or
    skipped) counted before it is read."""
    view = memoryview(data)
    pos, end = 0, len(data)
    unpack = _OPCODE_LENGTH.unpack_from
    wanted = (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL)
    left = count.left
    while pos < end:
        if pos + 9 > end:
            raise McapError("a record in a chunk is cut off (its header runs past the chunk)")
        opcode, length = unpack(data, pos)
        left -= 1
        if left < 0:
            count.add(count.left + 1)  # raises: the limit is reached
        body = pos + 9
        pos = body + length
        if pos > end:
            raise McapError(f"a record in a chunk claims {length:,} bytes, past the end of its chunk")
        if opcode in wanted:
            count.left = left
            if opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEAD.size:
                    raise McapError(f"a message record in a chunk is {length} bytes, shorter than its header")
                channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, body)
                yield Message(channel_id=channel_id, sequence=sequence, log_time=log_time, publish_time=publish_time,
                              data=bytes(view[body + _MESSAGE_HEAD.size:pos]))
                left = count.left
                continue
            stream = ReadDataStream(io.BytesIO(view[body:pos]))
            if opcode == Opcode.SCHEMA:
                yield Schema.read(stream)
            else:
                yield Channel.read(stream)
            left = count.left
    count.left = left
