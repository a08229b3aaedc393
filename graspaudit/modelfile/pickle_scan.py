"""One bounded static pass over a pickle stream, before any unpickler sees it.

The C unpickler trusts the stream: a ``LONG_BINPUT`` index grows its memo to that index, a
``BINBYTES8`` length is allocated before it is read, and a tuple built from two references to
another tuple, a few dozen times over, takes longer than the universe to hash as a dict key.
:func:`scan_pickle` walks every opcode once with a shadow stack (literal strings and what made
each object; nothing is constructed), and checks the limits ``pickle_opcodes``,
``pickle_memo`` and ``pickle_nesting`` and every declared length against the bytes that are
really there. It also refuses ``BUILD`` on anything but a module record or an
``OrderedDict`` (the only two things torch pickles set state on), so a file cannot set
attributes on graspaudit's own stand-ins. What it returns is the sorted list of globals the
stream names, however they are spelt.

It is one module of about 400 lines on purpose: the pass is one loop over the opcode table,
and every opcode's shadow-stack effect and limit check sit beside each other, so an opcode
cannot be handled in one place and forgotten in another.
"""

from __future__ import annotations

import io
import pickletools
import re
from typing import Any, Callable

from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.limits import LimitExceeded, current_limits

#: argument kinds of each opcode byte: (kind, size); kind 1 fixed size, 2 counted (size = bytes
#: of the little-endian count), 3 text line(s) read with pickletools' own reader
_FIXED, _COUNTED, _LINE = 1, 2, 3
_OPS: dict[int, tuple[pickletools.OpcodeInfo, int, int]] = {}
for _op in pickletools.opcodes:
    _n = _op.arg.n if _op.arg is not None else 0
    if _n == 0:
        _kind = (0, 0)
    elif _n > 0:
        _kind = (_FIXED, _n)
    elif _n == pickletools.UP_TO_NEWLINE:
        _kind = (_LINE, 0)
    else:
        _kind = (_COUNTED, {pickletools.TAKEN_FROM_ARGUMENT1: 1, pickletools.TAKEN_FROM_ARGUMENT4: 4,
                            pickletools.TAKEN_FROM_ARGUMENT4U: 4, pickletools.TAKEN_FROM_ARGUMENT8U: 8}[_n])
    _OPS[ord(_op.code.encode("latin-1"))] = (_op, *_kind)

_PAIR_LINES = {ord("c"), ord("i")}  # GLOBAL and INST: module and name, a line each
_STOP = ord(".")
_SKIP = [(_OPS[c][1], _OPS[c][2]) if c in _OPS else (-1, 0) for c in range(256)]
_SIGNED = {ord("T"), ord("\x8b")}  # BINSTRING and LONG4 count in signed 4 bytes
_POP = ord("0")

#: a run of argument-less opcodes other than STOP: each byte of it is one opcode
_NO_ARG_RUN = re.compile(b"[" + b"".join(re.escape(bytes([c])) for c, (_, kind, _) in sorted(_OPS.items())
                                         if kind == 0 and c != ord(".")) + b"]*")

#: opcodes that push one number, None or a bool (or POP), with the size of their fixed argument
_FAST = {c: size for c, (op, kind, size) in _OPS.items()
         if op.name in ("NONE", "NEWTRUE", "NEWFALSE", "BININT", "BININT1", "BININT2", "BINFLOAT", "POP")}
_TEXT_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "SHORT_BINSTRING", "BINSTRING"}
_MAX_TEXT = 1000  # longer strings are never module or class names


class _S:
    """What the shadow stack knows of one object: what made it, how deep it nests, how many
    elements hashing it would visit, and its text if it is a literal string."""

    __slots__ = ("tag", "depth", "size", "text", "items")

    def __init__(self, tag: str, depth: int = 0, size: int = 1, text: str | None = None,
                 items: tuple = ()):
        self.tag, self.depth, self.size, self.text, self.items = tag, depth, size, text, items


_SCALAR = _S("scalar")


class OpcodeCounter:
    """Counts a pickle stream's opcodes as its bytes arrive (``feed`` the growing buffer), so
    a zip-bombed data.pkl is refused after a few megabytes, not after decompressing it all."""

    def __init__(self, source: str = "model file", start: int = 0):
        self.source, self.pos, self.count, self.done = source, start, 0, False
        self.limit = current_limits().pickle_opcodes
        self._line_from, self._newlines = start, []  # how far an unfinished text line was searched

    def feed(self, data: bytes | bytearray) -> None:
        pos, count, end, limit, skip = self.pos, self.count, len(data), self.limit, _SKIP
        while pos < end and not self.done:
            run = _NO_ARG_RUN.match(data, pos).end() - pos
            if run:  # counted at C speed: a zip bomb of NONE/POP is refused in milliseconds
                count += run
                pos += run
                if count > limit:
                    raise LimitExceeded(f"the pickle in {self.source}", "pickle_opcodes", count)
                continue
            code = data[pos]
            kind, size = skip[code]
            if kind == 0:
                nxt = pos + 1
            elif kind == _FIXED:
                nxt = pos + 1 + size
            elif kind == _COUNTED:
                if pos + 1 + size > end:
                    break
                length = int.from_bytes(data[pos + 1:pos + 1 + size], "little", signed=code in _SIGNED)
                if length < 0:
                    break  # malformed: the full scan says where
                nxt = pos + 1 + size + length
            elif kind == _LINE:  # one line, or two for GLOBAL and INST; searched once however it arrives
                lines_needed = 2 if code in _PAIR_LINES else 1
                while len(self._newlines) < lines_needed:
                    newline = data.find(b"\n", max(pos + 1, self._line_from,
                                                   self._newlines[-1] + 1 if self._newlines else 0))
                    if newline < 0:
                        break
                    self._newlines.append(newline)
                if len(self._newlines) < lines_needed:
                    self._line_from = end
                    break
                nxt = self._newlines[lines_needed - 1] + 1
                self._newlines, self._line_from = [], 0
            else:
                break  # an unknown opcode: the full scan says where
            if nxt > end:
                break
            count += 1
            if count > limit:
                raise LimitExceeded(f"the pickle in {self.source}", "pickle_opcodes", count)
            self.done = code == _STOP
            pos = nxt
        self.pos, self.count = pos, count


def scan_pickle(data: bytes, *, is_module: Callable[[str], bool] = lambda q: False,
                source: str = "model file", start: int = 0, names: set[str] | None = None,
                check_build: bool = True) -> tuple[list[str], int]:
    """The globals one pickle stream of ``data`` (from ``start``) names, and where it ends.

    Raises :class:`LimitExceeded` over a limit, :class:`UnsafeModelError` for ``BUILD`` on
    a stand-in, :class:`BadInputError` for a stream no unpickler could read as it claims."""
    OpcodeCounter(source, start).feed(data)  # cheap, and bounds the full walk below
    limits = current_limits()
    max_ops, max_memo, max_depth = limits.pickle_opcodes, limits.pickle_memo, limits.pickle_nesting
    names = set() if names is None else names
    stack: list[Any] = []
    marks: list[int] = []
    memo: dict[int, Any] = {}
    view = memoryview(data)
    end = len(data)
    pos, hashed = start, 0
    reader = None
    fast = _FAST

    def bad(why: str) -> BadInputError:
        return BadInputError(f"{source} holds a damaged or truncated pickle ({why} at byte {pos})",
                             hint="re-download or re-save the model file")

    def deeper(depth: int) -> int:
        if depth > max_depth:
            raise LimitExceeded(f"the container nesting of the pickle in {source}", "pickle_nesting", depth)
        return depth

    def pop_mark() -> list[Any]:
        if not marks:
            raise bad("an opcode needs a MARK that is not there")
        at = marks.pop()
        items = stack[at:]
        del stack[at:]
        return items

    def pop(n: int) -> list[Any]:
        if len(stack) - (marks[-1] if marks else 0) < n:
            raise bad("the stack runs empty")
        items = stack[len(stack) - n:]
        del stack[len(stack) - n:]
        return items

    def hash_cost(items: list[Any]) -> None:
        nonlocal hashed
        hashed += sum(1 if item is None else item.size for item in items)
        if hashed > max_ops:
            raise LimitExceeded(f"hashing the keys of the pickle in {source}",
                                "pickle_opcodes", hashed)

    def put(index: int) -> None:
        if index > max_memo:
            raise LimitExceeded(f"memo index {index:,} of the pickle in {source}", "pickle_memo", index)
        if not stack or len(stack) == (marks[-1] if marks else 0):
            raise bad("a memo store with an empty stack")
        memo[index] = stack[-1]
        if len(memo) > max_memo:
            raise LimitExceeded(f"the memo entries of the pickle in {source}", "pickle_memo", len(memo))

    while True:
        if pos >= end:
            raise bad("the stream ends without STOP")
        code = data[pos]
        size = fast.get(code)
        if size is not None:  # the commonest opcodes: a number, None or a bool, or POP
            pos += 1 + size
            if pos > end:
                pos -= 1 + size
                raise bad("an opcode is cut off")
            if code != _POP:
                stack.append(_SCALAR)
                continue
            if marks and marks[-1] == len(stack):
                marks.pop()  # POP of a MARK, as the C unpickler allows
            else:
                pop(1)
            continue
        entry = _OPS.get(code)
        if entry is None:
            raise bad(f"unknown opcode 0x{code:02x}")
        op, kind, size = entry
        name = op.name
        pos += 1
        arg: Any = None
        if kind == _FIXED:
            if pos + size > end:
                raise bad(f"{name} is cut off")
            arg = int.from_bytes(view[pos:pos + size], "little") if name != "BINFLOAT" else None
            pos += size
        elif kind == _COUNTED:
            if pos + size > end:
                raise bad(f"{name} is cut off")
            length = int.from_bytes(view[pos:pos + size], "little", signed=code in _SIGNED)
            pos += size
            if length < 0 or pos + length > end:
                raise bad(f"{name} declares {length:,} bytes where {end - pos:,} remain")
            if name in _TEXT_OPS and length <= _MAX_TEXT * 4:
                try:
                    arg = bytes(view[pos:pos + length]).decode("utf-8" if "UNICODE" in name else "ascii")
                except UnicodeDecodeError:
                    arg = None
            pos += length
        elif kind == _LINE:
            if reader is None:
                reader = io.BytesIO(data)
            reader.seek(pos)
            try:
                arg = op.arg.reader(reader)
            except (ValueError, UnicodeDecodeError) as exc:
                raise bad(f"{name}: {str(exc)[:80]}") from None
            pos = reader.tell()

        if name == "STOP":
            if len(stack) != 1 or marks:
                raise bad("STOP with the stack not holding exactly one object")
            return sorted(names), pos
        if name in ("PROTO", "FRAME"):
            if name == "FRAME" and pos + arg > end:
                raise bad(f"FRAME declares {arg:,} bytes where {end - pos:,} remain")
            continue
        if name in ("PUT", "BINPUT", "LONG_BINPUT"):
            put(int(arg))
            continue
        if name == "MEMOIZE":
            put(len(memo))
            continue
        if name in ("GET", "BINGET", "LONG_BINGET"):
            if int(arg) not in memo:
                raise bad(f"{name} of memo index {arg} that was never stored")
            stack.append(memo[int(arg)])
            continue
        if name == "MARK":
            marks.append(len(stack))
            deeper(len(marks))
            continue
        if name in ("GLOBAL", "INST"):
            qual = str(arg).replace(" ", ".", 1)
            names.add(qual)
            if name == "GLOBAL":
                stack.append(_S("global", text=qual))
            else:
                items = pop_mark()
                stack.append(_S("module" if is_module(qual) else "object", _depth(items)))
            continue
        if name == "STACK_GLOBAL":
            module, qual = pop(2)
            if not (isinstance(module, _S) and isinstance(qual, _S) and module.tag == qual.tag == "str"
                    and module.text is not None and qual.text is not None):
                raise bad("STACK_GLOBAL of a computed name")
            text = f"{module.text}.{qual.text}"
            names.add(text)
            stack.append(_S("global", text=text))
            continue
        if name in ("EXT1", "EXT2", "EXT4"):
            names.add(f"<copyreg extension {arg}>")
            stack.append(_S("global", text=None))
            continue
        if name in ("NEXT_BUFFER", "READONLY_BUFFER"):
            raise bad("out-of-band buffers")
        if name in _TEXT_OPS or name in ("UNICODE", "STRING"):
            text = arg if isinstance(arg, str) and len(arg) <= _MAX_TEXT else None
            stack.append(_S("str", text=text))
            continue
        if name in ("EMPTY_LIST", "EMPTY_DICT", "EMPTY_SET"):
            stack.append(_S(name[6:].lower(), 1))
            continue
        if name in ("LIST", "DICT", "TUPLE", "FROZENSET"):
            items = pop_mark()
            if name == "DICT":
                hash_cost(items[0::2])
            elif name == "FROZENSET":
                hash_cost(items)
            stack.append(_container(name.lower(), items, deeper))
            continue
        if name == "EMPTY_TUPLE":
            stack.append(_S("tuple", 1))
            continue
        if name in ("TUPLE1", "TUPLE2", "TUPLE3"):
            stack.append(_container("tuple", pop(int(name[-1])), deeper))
            continue
        if name in ("APPEND", "APPENDS", "SETITEM", "SETITEMS", "ADDITEMS"):
            items = pop_mark() if name.endswith("S") else pop(1 if name == "APPEND" else 2)
            if not stack or len(stack) == (marks[-1] if marks else 0):
                raise bad(f"{name} without a container")
            target = stack[-1]
            if name.startswith("SETITEM"):
                hash_cost(items[0::2])
            elif name == "ADDITEMS":
                hash_cost(items)
            if isinstance(target, _S) and target is not _SCALAR:
                target.depth = deeper(max(target.depth, _depth(items)))
            continue
        if name in ("REDUCE", "NEWOBJ", "NEWOBJ_EX", "OBJ"):
            if name == "OBJ":
                items = pop_mark()
                if not items:
                    raise bad("OBJ without a class")
                func, args = items[0], items[1:]
            else:
                func, *args = pop(3 if name == "NEWOBJ_EX" else 2)
            qual = func.text if isinstance(func, _S) and func.tag == "global" else None
            tag = ("odict" if qual == "collections.OrderedDict"
                   else "module" if qual is not None and is_module(qual) else "object")
            stack.append(_S(tag, deeper(_depth(args))))
            continue
        if name == "BUILD":
            target, state = pop(2)
            tag = target.tag if isinstance(target, _S) else "scalar"
            state_tag = state.tag if isinstance(state, _S) else "scalar"
            if check_build and not (tag == "module" or (tag == "odict" and state_tag == "dict")):
                raise UnsafeModelError(
                    f"{source} sets state (pickle BUILD) on {_what(target)}, not on a module or an "
                    "OrderedDict: graspaudit will not let a file change its own objects",
                    hint="torch.save never writes this; the file was made by hand")
            if isinstance(target, _S) and target is not _SCALAR:
                target.depth = deeper(max(target.depth, _depth([state])))
            stack.append(target)
            continue
        if name in ("PERSID", "BINPERSID"):
            pid = pop(1)[0] if name == "BINPERSID" else None
            # a legacy file saves a module class as ("module", class, file, source)
            kind = pid.items[:2] if isinstance(pid, _S) else ()
            if (len(kind) == 2 and isinstance(kind[0], _S) and kind[0].text == "module"
                    and isinstance(kind[1], _S) and kind[1].tag == "global"):
                stack.append(kind[1])
            else:
                stack.append(_S("storage", 1))
            continue
        if name == "POP_MARK":
            pop_mark()
            continue
        if name == "DUP":
            if len(stack) == (marks[-1] if marks else 0):
                raise bad("DUP of an empty stack")
            stack.append(stack[-1])
            continue
        # every other opcode pushes one scalar (numbers, bytes, None, booleans)
        stack.append(_SCALAR)


def _depth(items: list[Any]) -> int:
    return 1 + max((item.depth for item in items if isinstance(item, _S)), default=0)


def _container(tag: str, items: list[Any], deeper: Callable[[int], int]) -> _S:
    size = 1 + sum(item.size if isinstance(item, _S) else 1 for item in items)
    return _S(tag, deeper(_depth(items)), min(size, 1 << 62) if tag == "tuple" else 1 + len(items),
              items=tuple(items[:4]) if tag == "tuple" else ())


def _what(shadow: Any) -> str:
    if not isinstance(shadow, _S) or shadow is _SCALAR:
        return "a plain value"
    if shadow.tag == "global":
        return f"the global '{shadow.text}'"
    return {"storage": "a storage", "object": "the result of a call", "odict": "an OrderedDict (with slot state)",
            "str": "a string"}.get(shadow.tag, f"a {shadow.tag}")


def stream_globals(data: bytes, names: set[str] | None = None, **kwargs: Any) -> list[str]:
    """The globals of every pickle stream in ``data``, one after another (a legacy torch
    file holds five), each checked as :func:`scan_pickle` checks one; ``names`` collects
    them as they are found, so a caller keeps what was seen before an error."""
    names = set() if names is None else names
    pos = 0
    while pos < len(data):
        _, pos = scan_pickle(data, start=pos, names=names, **kwargs)
    return sorted(names)


__all__ = ["OpcodeCounter", "scan_pickle", "stream_globals"]
