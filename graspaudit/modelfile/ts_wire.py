"""The frames between graspaudit and a sandboxed worker: a JSON header and raw tensor bytes.

Nothing from the worker is unpickled (it may run hostile code): a frame's sizes, dtypes and
shapes are checked, and its length against a ceiling, before its bytes are read.
"""

from __future__ import annotations

import json
import math
import select
import socket
import struct
import time
from typing import Any

import torch

_FRAME = struct.Struct("<QI")
_HEADER_MAX = 1 << 20
_DTYPES = {str(d).removeprefix("torch."): d for d in (
    torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64, torch.int32, torch.int16,
    torch.int8, torch.uint8, torch.bool)}


def send_frame(sock: socket.socket, header: dict[str, Any], tensors: list[torch.Tensor]) -> None:
    tensors = [t.detach().contiguous().cpu() for t in tensors]
    header = {**header, "tensors": [[str(t.dtype).removeprefix("torch."), list(t.shape)] for t in tensors]}
    head = json.dumps(header).encode()
    payload = [t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"" for t in tensors]
    sock.sendall(_FRAME.pack(len(head) + sum(len(p) for p in payload), len(head)) + head)
    for part in payload:
        sock.sendall(part)


def recv_frame(sock: socket.socket, max_bytes: int, deadline: float | None = None
               ) -> tuple[dict[str, Any], list[torch.Tensor]] | None:
    """One frame, or None if the other side closed; ValueError for a malformed frame."""
    prefix = _recv_exact(sock, _FRAME.size, deadline, allow_eof=True)
    if prefix is None:
        return None
    total, head_len = _FRAME.unpack(prefix)
    if head_len > min(total, _HEADER_MAX) or total > max_bytes + _HEADER_MAX:
        raise ValueError(f"a frame of {total} bytes")
    header = json.loads(_recv_exact(sock, head_len, deadline) or b"")
    if not isinstance(header, dict) or not isinstance(header.get("tensors", []), list):
        raise ValueError("a frame header that is not an object")
    layout = []
    for item in header.pop("tensors", []):
        if (not isinstance(item, list) or len(item) != 2 or item[0] not in _DTYPES
                or not isinstance(item[1], list) or len(item[1]) > 8
                or not all(isinstance(n, int) and 0 <= n < 1 << 40 for n in item[1])):
            raise ValueError("a malformed tensor description")
        dtype = _DTYPES[item[0]]
        layout.append((dtype, item[1], math.prod(item[1]) * dtype.itemsize))
    if sum(n for _, _, n in layout) != total - head_len:
        raise ValueError("tensor sizes that do not add up to the frame")
    tensors = []
    for dtype, shape, nbytes in layout:
        raw = bytearray(_recv_exact(sock, nbytes, deadline) or b"") if nbytes else bytearray()
        flat = torch.frombuffer(raw, dtype=torch.uint8) if nbytes else torch.empty(0, dtype=torch.uint8)
        tensors.append(flat.view(dtype).reshape(shape) if nbytes else torch.empty(shape, dtype=dtype))
    return header, tensors


def _recv_exact(sock: socket.socket, n: int, deadline: float | None, allow_eof: bool = False) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([sock], [], [], left)[0]:
                raise TimeoutError
        chunk = sock.recv(min(n - got, 1 << 22))
        if not chunk:
            if allow_eof and got == 0:
                return None
            raise EOFError("the worker closed its socket mid-frame")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)
