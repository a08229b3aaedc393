"""Torch zip archives read one way only: the way torch's own reader reads them, or not at all.

``torch.load`` reads a zip archive with miniz (``PyTorchStreamReader``), graspaudit with
Python's :mod:`zipfile`, and the two resolve some archives differently: miniz takes the first
of two entries with one name and zipfile the last; zipfile cuts a name at a NUL byte and
miniz does not; miniz trusts the entry count of the end record and zipfile the size of the
central directory; miniz reads data where the central directory says and zipfile refuses a
local header whose name differs. A file built on such a difference is audited as one set of
weights while the robot runs another. :class:`TorchZip` therefore refuses (exit 4) every
archive whose entries could be read two ways — names with NUL bytes, backslashes, control
characters, ``.``/``..`` or empty parts, undeclared non-ASCII, names equal but for case,
several top-level folders (torch reads only the first entry's), an end record that is not the
file's last 22 bytes, a count or directory offset that disagrees with the entries — and
reads each entry with its declared and actual size capped (``zip_entry_bytes``,
``zip_total_bytes``).
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from pathlib import Path
from typing import Callable

from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.limits import check_limit

_EOCD = struct.Struct("<4sHHHHIIH")
_ZIP64_LOCATOR = struct.Struct("<4sIQI")
_ZIP64_EOCD = struct.Struct("<4sQHHIIQQQQ")
_LOCAL = struct.Struct("<4sHHHHHIIIHH")
_UTF8_FLAG = 0x800
_CHUNK = 1 << 20
AMBIGUOUS_HINT = "torch.load and graspaudit would read different weights from it; re-save the model with torch.save"


def _ambiguous(path: str, why: str) -> UnsafeModelError:
    return UnsafeModelError(f"{path} is a zip archive whose {why}", hint=AMBIGUOUS_HINT)


class TorchZip:
    """A torch zip archive whose entries every zip reader resolves alike (else refused)."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self._fh = open(self.path, "rb")
        try:
            count, cd_offset = self._check_end_records()
            self._zf = zipfile.ZipFile(self._fh)
            self.infos = self._check_entries(count, cd_offset)
        except BaseException:
            self._fh.close()
            raise
        self._read_total = 0

    def close(self) -> None:
        self._zf.close()
        self._fh.close()

    def __enter__(self) -> "TorchZip":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ structure

    def _check_end_records(self) -> tuple[int, int]:
        fh = self._fh
        size = fh.seek(0, 2)
        if size < _EOCD.size:
            raise BadInputError(f"{self.path} is too short to be a zip archive")
        fh.seek(size - _EOCD.size)
        sig, disk, cd_disk, n_disk, n_total, cd_size, cd_offset, comment = _EOCD.unpack(fh.read(_EOCD.size))
        if sig != b"PK\x05\x06" or comment:
            self._refuse_tail(size)
        if disk or cd_disk or n_disk != n_total:
            raise BadInputError(f"{self.path} is a multi-part zip archive, which torch cannot read")
        cd_end = size - _EOCD.size
        if size >= _EOCD.size + _ZIP64_LOCATOR.size:
            fh.seek(size - _EOCD.size - _ZIP64_LOCATOR.size)
            lsig, _, z64_offset, _ = _ZIP64_LOCATOR.unpack(fh.read(_ZIP64_LOCATOR.size))
            if lsig == b"PK\x06\x07":
                cd_end = size - _EOCD.size - _ZIP64_LOCATOR.size - _ZIP64_EOCD.size
                fh.seek(max(cd_end, 0))
                record = fh.read(_ZIP64_EOCD.size)
                if z64_offset != cd_end or len(record) != _ZIP64_EOCD.size:
                    raise _ambiguous(self.path, "zip64 end record is not where its locator points")
                zsig, _, _, _, _, _, zn_disk, zn_total, zcd_size, zcd_offset = _ZIP64_EOCD.unpack(record)
                if zsig != b"PK\x06\x06" or zn_disk != zn_total:
                    raise _ambiguous(self.path, "zip64 end record is damaged")
                for small, big, mark in ((n_total, zn_total, 0xFFFF), (cd_size, zcd_size, 0xFFFFFFFF),
                                         (cd_offset, zcd_offset, 0xFFFFFFFF)):
                    if small not in (big, mark):
                        raise _ambiguous(self.path, "two end records disagree about its entries")
                n_total, cd_size, cd_offset = zn_total, zcd_size, zcd_offset
        if cd_offset + cd_size != cd_end:
            raise _ambiguous(self.path, "central directory is not where its end record says (data before or "
                                        "between its parts, which readers skip differently)")
        return n_total, cd_offset

    def _refuse_tail(self, size: int) -> None:
        """The end record is not the last 22 bytes: a cut-off file, or data after the archive."""
        tail_start = max(0, size - (1 << 16) - _EOCD.size)
        self._fh.seek(tail_start)
        tail = self._fh.read()
        at = tail.rfind(b"PK\x05\x06")
        while at >= 0 and at + _EOCD.size > len(tail):  # a signature too near the end is not the record
            at = tail.rfind(b"PK\x05\x06", 0, at)
        if at >= 0:
            raise _ambiguous(self.path, "end record is not its last 22 bytes (a comment or data after the "
                                        "archive, where readers look for the end in different places)")
        raise BadInputError(f"{self.path} is a damaged zip archive (truncated: its end record is missing)",
                            hint="re-export or re-download the model file")

    def _check_entries(self, count: int, cd_offset: int) -> list[zipfile.ZipInfo]:
        infos = self._zf.infolist()
        if len(infos) != count:
            raise _ambiguous(self.path, f"end record counts {count} entries where its central directory "
                                        f"holds {len(infos)} (torch reads the first {count})")
        if getattr(self._zf, "start_dir", cd_offset) != cd_offset:
            raise _ambiguous(self.path, "entries are offset from where its directory says")
        prefix = None
        seen: dict[str, str] = {}
        declared = 0
        for info in infos:
            name = info.orig_filename
            self._check_name(info, name)
            top = name.split("/", 1)[0]
            if prefix is None:
                if "/" not in name:
                    raise BadInputError(f"{self.path}: the first entry {name!r} is not in a folder; "
                                        "this is not a torch model file")
                prefix = top
            elif top != prefix:
                raise _ambiguous(self.path, f"entries sit in more than one top-level folder ({prefix!r} and "
                                            f"{top!r}; torch reads only the first)")
            folded = name.casefold()
            if folded in seen:
                same = "the same name" if seen[folded] == name else "names equal but for case"
                raise _ambiguous(self.path, f"entries {seen[folded]!r} and {name!r} have {same} (readers pick "
                                            "different ones)")
            seen[folded] = name
            self._check_local_header(info, name)
            if info.flag_bits & 0x1:
                raise BadInputError(f"{self.path}: entry {name!r} is encrypted")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise BadInputError(f"{self.path}: entry {name!r} uses a compression torch cannot read")
            check_limit(info.file_size, "zip_entry_bytes", f"entry {name!r} of {self.path} (declared size)")
            declared += info.file_size
        check_limit(declared, "zip_total_bytes", f"the entries of {self.path} (declared sizes, added up)")
        self.prefix = prefix or ""
        return infos

    def _check_name(self, info: zipfile.ZipInfo, name: str) -> None:
        if "\x00" in name:
            raise _ambiguous(self.path, f"entry name {name!r} holds a NUL byte (zipfile cuts the name there, "
                                        "torch does not)")
        if not info.flag_bits & _UTF8_FLAG and not name.isascii():
            raise _ambiguous(self.path, f"entry name {name!r} is not ASCII and not marked UTF-8 (readers decode "
                                        "it differently)")
        if "\\" in name or any(ord(c) < 0x20 or ord(c) == 0x7F for c in name):
            raise _ambiguous(self.path, f"entry name {name!r} holds a backslash or a control character")
        if any(part in ("", ".", "..") for part in name.split("/")):
            raise _ambiguous(self.path, f"entry name {name!r} has an empty, '.' or '..' part")

    def _check_local_header(self, info: zipfile.ZipInfo, name: str) -> None:
        self._fh.seek(info.header_offset)
        head = self._fh.read(_LOCAL.size)
        if len(head) != _LOCAL.size or head[:4] != b"PK\x03\x04":
            raise BadInputError(f"{self.path} is a damaged zip archive (no local header for {name!r})",
                                hint="re-export or re-download the model file")
        name_len = _LOCAL.unpack(head)[9]
        local = self._fh.read(name_len)
        encoding = "utf-8" if info.flag_bits & _UTF8_FLAG else "cp437"
        if local != name.encode(encoding):
            raise _ambiguous(self.path, f"entry {name!r} is named {local!r} in its local header (readers use "
                                        "different ones)")

    # ------------------------------------------------------------ reading

    def has(self, name: str) -> bool:
        """Whether the archive holds ``<prefix>/name``."""
        return f"{self.prefix}/{name}" in self._zf.NameToInfo

    def read(self, name: str, watch: Callable[[bytearray], None] | None = None) -> bytes | bytearray:
        """The bytes of ``<prefix>/name``, decompressed under the zip limits; ``watch`` sees the
        bytes so far after each chunk (and may raise to stop)."""
        full = f"{self.prefix}/{name}"
        info = self._zf.NameToInfo.get(full)
        if info is None:
            raise BadInputError(f"{self.path} has no entry {full!r} (a damaged or incomplete torch file)",
                                hint="re-export or re-download the model file")
        out = bytearray()
        got = 0
        try:
            with self._zf.open(info) as stream:
                while True:
                    chunk = stream.read(_CHUNK)
                    if not chunk:
                        break
                    got += len(chunk)
                    check_limit(got, "zip_entry_bytes", f"entry {full!r} of {self.path} (decompressed)")
                    check_limit(self._read_total + got, "zip_total_bytes", f"the entries of {self.path} (decompressed)")
                    out += chunk
                    if watch is not None:
                        watch(out)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError) as exc:
            raise BadInputError(f"{self.path} is a damaged torch zip archive ({str(exc)[:160]})",
                                hint="re-export or re-download the model file") from None
        self._read_total += got
        return bytes(out) if got < _CHUNK else out  # a big entry is not copied again
