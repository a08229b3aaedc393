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


def iter_messages(f: IO[bytes], size: int, name: str, validate: bool,
                  topics: Iterable[str] | None = None) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """The messages of an MCAP in file order, as ``(schema, channel, message)``, like the mcap
    library's ``NonSeekingReader.iter_messages(log_time_order=False)``, under the limits."""
    wanted = set(topics) if topics is not None else None
    most = current_limits().mcap_records
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    count = 0
    # records outside chunks are read whole: bounded by the file's size, as a damaged length must be
    reader = StreamReader(f, emit_chunks=True, validate_crcs=validate, record_size_limit=size)
    for record in reader.records:
        inner = _chunk_records(record, name, validate) if isinstance(record, Chunk) else (record,)
        for item in inner:
            count += 1
            if count > most:
                raise LimitExceeded(f"{name} (more than {most:,} records)", "mcap_records")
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


def _chunk_records(chunk: Chunk, name: str, validate: bool) -> Iterator[object]:
    """The schema, channel and message records of one chunk, decompressed under the limit."""
    check_limit(chunk.uncompressed_size, "mcap_chunk_bytes",
                f"{name}: a {chunk.compression or 'uncompressed'} chunk of {chunk.uncompressed_size:,} bytes "
                "once decompressed")
    data = decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
    if validate and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CRCValidationError(expected=chunk.uncompressed_crc, actual=zlib.crc32(data), record=chunk)
    return _parse(data)


def decompress(compression: str, data: bytes, declared: int) -> bytes:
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
    return bytes(pieces)


def _capped(read, declared: int) -> bytearray:
    out = bytearray()
    while True:
        piece = read(min(PIECE, declared + 1 - len(out)) or 1)
        if not piece:
            return out
        out += piece
        if len(out) > declared:
            raise McapError(f"chunk decompresses to more than the {declared:,} bytes its header declares")


def _parse(data: bytes) -> Iterator[object]:
    """Schema, channel and message records of decompressed chunk data; other records as None
    (counted by the caller, not kept)."""
    view = memoryview(data)
    pos, end = 0, len(data)
    while pos < end:
        if pos + 9 > end:
            raise McapError("a record in a chunk is cut off (its header runs past the chunk)")
        opcode, length = _OPCODE_LENGTH.unpack_from(data, pos)
        body = pos + 9
        if body + length > end:
            raise McapError(f"a record in a chunk claims {length:,} bytes, past the end of its chunk")
        pos = body + length
        if opcode == Opcode.MESSAGE:
            yield Message.read(ReadDataStream(io.BytesIO(view[body:pos])), length)
        elif opcode == Opcode.SCHEMA:
            yield Schema.read(ReadDataStream(io.BytesIO(view[body:pos])))
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(ReadDataStream(io.BytesIO(view[body:pos])))
        else:
            yield None
