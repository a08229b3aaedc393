"""Resource limits on untrusted input, checked before the work they bound.

A model file, an image or a recording is chosen by whoever sent it; a few hundred bytes can
ask for gigabytes (a zip bomb, a huge memo index, a stride-0 tensor, a 100000x100000 PNG
header). Every reader of such input checks the relevant limit *before* allocating or
looping, and ends with a one-line :class:`LimitExceeded` (exit 3) that names the limit and
how to raise it. Users with legitimate giants raise a limit with
``graspaudit --limit NAME=VALUE ...`` or ``GRASPAUDIT_LIMITS="NAME=VALUE,NAME=VALUE"``.
docs/model-files.md lists the limits and the threat model.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, fields, replace
from typing import Iterator

from graspaudit.errors import BadInputError

LIMITS_ENV = "GRASPAUDIT_LIMITS"
MiB = 1 << 20


@dataclass(frozen=True)
class Limits:
    """Ceilings on what one untrusted input may make graspaudit do (defaults fit grasp models:
    the largest published ones hold a few million parameters)."""

    #: bytes of one entry of a zip archive once decompressed (data.pkl, a storage, code, metadata)
    zip_entry_bytes: int = 512 * MiB
    #: bytes of a whole model file's entries once decompressed, added up
    zip_total_bytes: int = 1024 * MiB
    #: opcodes in one pickle stream
    pickle_opcodes: int = 5_000_000
    #: the highest memo index a pickle may use, and the number of memo entries
    pickle_memo: int = 1_000_000
    #: how deeply containers may nest inside a pickle
    pickle_nesting: int = 100
    #: elements of all tensors of a model file after expansion (strides and views resolved)
    tensor_elements: int = 256_000_000
    #: pixels (width x height) of one image or depth map, read from its header before decoding
    image_pixels: int = 64_000_000
    #: bytes of one MCAP chunk or message once decompressed
    mcap_chunk_bytes: int = 256 * MiB
    #: records one MCAP file may hold (messages, schemas, channels, chunks)
    mcap_records: int = 2_000_000
    #: pixels (width x height) of a simulated camera a scene spec asks for (the renderer runs on
    #: the CPU, about 1.6 microseconds a pixel a frame: 1920x1080 takes some 3 s, 4096x4096 half a minute)
    render_pixels: int = 2_100_000
    #: CPU seconds one pass of an untrusted compiled model may take in its worker process
    model_cpu_s: int = 120
    #: times its first pass's CPU time one pass of an untrusted compiled model may take, per input element (>= 2 s)
    model_cpu_factor: int = 20
    #: bytes of memory the worker running an untrusted compiled model may add
    model_memory_bytes: int = 4096 * MiB

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def with_overrides(self, text: str, where: str = "--limit") -> "Limits":
        """These limits with ``NAME=VALUE[,NAME=VALUE...]`` applied (VALUE may use k, M, G)."""
        changes: dict[str, int] = {}
        for item in filter(None, (part.strip() for part in text.split(","))):
            name, sep, value = item.partition("=")
            name = name.strip().replace("-", "_")
            if not sep or name not in self.names():
                raise BadInputError(f"{where} {item!r} is not NAME=VALUE with a known limit",
                                    hint=f"known limits: {', '.join(self.names())}")
            changes[name] = _parse_amount(value.strip(), f"{where} {item!r}")
        return replace(self, **changes)


def _parse_amount(text: str, where: str) -> int:
    scale = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30}.get(text[-1:].lower(), 1)
    digits = text[:-1] if scale != 1 else text
    try:
        value = int(float(digits) * scale)
    except (ValueError, OverflowError):
        raise BadInputError(f"{where}: {text!r} is not a number", hint="e.g. 2G, 500M or 1000000") from None
    if value <= 0:
        raise BadInputError(f"{where}: a limit must be positive")
    return value


class LimitExceeded(BadInputError):
    """An input asks for more than a documented limit allows (exit 3)."""

    def __init__(self, what: str, limit: str, amount: int | float | None = None):
        current = getattr(current_limits(), limit)
        asked = f" ({amount:,} > {current:,})" if isinstance(amount, int) else ""
        super().__init__(f"{what} exceeds the limit {limit}{asked}",
                         hint=f"if the input is genuine, raise it with graspaudit --limit {limit}=VALUE "
                              "(docs/model-files.md)")
        self.limit = limit


_current: Limits | None = None


def current_limits() -> Limits:
    """The limits in force: the defaults, then GRASPAUDIT_LIMITS, then ``--limit`` flags."""
    global _current
    if _current is None:
        _current = Limits().with_overrides(os.environ.get(LIMITS_ENV, ""), where=LIMITS_ENV)
    return _current


def set_limits(limits: Limits | None) -> None:
    """Replace the limits in force (None: read the defaults and GRASPAUDIT_LIMITS again)."""
    global _current
    _current = limits


@contextlib.contextmanager
def limits_overridden(**changes: int) -> Iterator[Limits]:
    """Within the block, the limits in force with ``changes`` applied (for tests and callers)."""
    before = _current
    set_limits(replace(current_limits(), **changes))
    try:
        yield current_limits()
    finally:
        set_limits(before)


def check_limit(amount: int | float, limit: str, what: str) -> None:
    """Raise :class:`LimitExceeded` if ``amount`` is over the limit named ``limit``."""
    if not amount <= getattr(current_limits(), limit):  # NaN too: an amount that cannot be compared is refused
        raise LimitExceeded(what, limit, int(amount) if amount == amount and amount != float("inf") else None)
