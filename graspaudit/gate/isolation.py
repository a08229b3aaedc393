"""One check (or scenario) run in a process of its own, so that nothing it does passes the gate.

A check is graspaudit's or a plugin's code, driven by a model file an adversary chose. Run in
the gate's own process, a library's ``sys.exit(0)`` ended the gate with exit 0 and no report,
a hang hung it and a native crash (a segfault in a compiled library) killed it. Here the work
runs in a child forked from the gate, so the loaded model, the scenes and the plugins are
already there; what it returns comes back over a pipe, and the child is killed when it
overruns its time limit. Whatever goes wrong instead is an :class:`Outcome`'s ``failure``.

OpenMP's thread pool does not survive a fork: a child of a process that has started it hangs
in its first parallel region (measured with torch 2.13.0, docs/ci-gate.md). So the gate keeps
itself on one thread while it forks (:func:`forking_threads`), which never starts the pool,
and its children get the threads it had; where the pool was started before the gate (an
in-process caller that ran a model), a probe child finds that out and the children run on
one thread. Either way they give the same numbers as an in-process run.
"""

from __future__ import annotations

import builtins
import contextlib
import io
import os
import pickle
import select
import signal
import struct
import sys
import time
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any, Callable, Iterator

from graspaudit.results import CheckResult, Condition, Picture, Status, raised_text

#: whether checks can run in a child process here (fork, on Linux; elsewhere they run in-process)
FORKS = sys.platform.startswith("linux") and hasattr(os, "fork")
#: the most bytes a child may send back (a report's pictures are a few MB)
MAX_RESULT_BYTES = 1 << 30
_HEADER = struct.Struct(">Q")
#: seconds a probe child has to show that a forked child can use several threads
PROBE_S = 5.0
_pool_started = False  #: this process has started OpenMP's pool: its forks must run on one thread


@dataclass(frozen=True)
class Outcome:
    """What running the work gave: its value, or why there is none."""

    value: Any = None
    failure: str | None = None
    #: returned, raised, timeout, signal, exit, unsendable
    kind: str = "returned"
    #: when the work raised graspaudit's own error for the user's input (exit 3) or a plugin
    #: (exit 6): its exit code, message and hint, so that a command can end with that one line
    user_error: tuple[int, str, str | None] | None = None


#: the exit codes of errors a check may pass on to its command (bad input, a plugin's fault);
#: any other ends as the check's ERROR alone
USER_ERROR_CODES = (3, 6)


def _user_error(exc: BaseException) -> tuple[int, str, str | None] | None:
    from graspaudit.errors import GraspauditError, path_error

    exc = path_error(exc) or exc  # a path no file can have is the user's, as everywhere
    if not isinstance(exc, GraspauditError) or int(exc.exit_code) not in USER_ERROR_CODES:
        return None
    hint = exc.hint if isinstance(exc.hint, str) else None
    return int(exc.exit_code), str(exc.message)[:2000], hint[:2000] if hint else None


def run_inline(work: Callable[[], Any]) -> Outcome:
    """``work()`` in this process (where there is no fork): every exception becomes a failure;
    a hang or a native crash cannot be stopped here."""
    try:
        return Outcome(work())
    except BaseException as exc:  # noqa: BLE001 - sys.exit() too: the work's failure, not the gate's end
        return Outcome(failure=raised_text(exc), kind="raised", user_error=_user_error(exc))


@contextlib.contextmanager
def forking_threads() -> Iterator[int]:
    """While forking children: this process on one torch thread, and the threads its children
    may use (the ones it had, or one where its OpenMP pool is already started)."""
    global _pool_started
    torch = sys.modules.get("torch")
    if torch is None:
        yield 1
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if threads > 1 and not _pool_started:
            probe = run_isolated(lambda: _parallel_probe(threads), PROBE_S, threads)
            _pool_started = probe.value != threads
        yield 1 if _pool_started else threads
    finally:
        torch.set_num_threads(threads)


def _parallel_probe(threads: int) -> int:
    torch = sys.modules["torch"]
    (torch.ones(1 << 20) * 2).sum()  # large enough to be split among the threads
    return torch.get_num_threads()


def run_isolated(work: Callable[[], Any], timeout_s: float, threads: int = 1) -> Outcome:
    """``work()`` in a forked child on ``threads`` torch threads, with ``timeout_s`` seconds
    to send back its value."""
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:
        _child(work, read_fd, write_fd, threads)  # never returns
    os.close(write_fd)
    try:
        os.setpgid(pid, pid)  # the child does so too; whichever runs first wins the race with a kill
    except OSError:
        pass
    try:
        data, status, problem = _collect(pid, read_fd, timeout_s)
    except BaseException:  # Ctrl-C of the gate: the child goes with it
        _kill(pid)
        raise
    finally:
        os.close(read_fd)
    if problem == "timeout":
        return Outcome(failure=f"did not finish within its time limit of {timeout_s:g} s", kind="timeout")
    if problem == "too large":
        return Outcome(failure=f"what it sent back is larger than {MAX_RESULT_BYTES >> 20} MiB and was not read",
                       kind="unsendable")
    if data is not None:
        return _decoded(data)
    return _death(status)


def _child(work: Callable[[], Any], read_fd: int, write_fd: int, threads: int) -> None:
    try:
        os.close(read_fd)
        try:
            os.setpgid(0, 0)  # its own group: a kill reaches whatever it started
        except OSError:
            pass
        _quiet_stdio()
        _no_crash_dump()
        _threads(threads)
        try:
            message: tuple = ("returned", work())
        except BaseException as exc:  # noqa: BLE001 - reported to the parent as the work's failure
            user = _user_error(exc)
            message = ("raised", raised_text(exc)) if user is None else ("input", (raised_text(exc), *user))
        try:
            data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException as exc:  # noqa: BLE001 - an unpicklable value
            data = pickle.dumps(("unsendable", raised_text(exc)), protocol=pickle.HIGHEST_PROTOCOL)
        view = memoryview(_HEADER.pack(len(data)) + data)
        while view:
            view = view[os.write(write_fd, view):]
    except BaseException:  # noqa: BLE001 - nothing may escape the child but its exit
        pass
    finally:
        os._exit(0)


def _quiet_stdio() -> None:
    """The report owns stdout and the gate's own streams may hold locks a thread of the parent
    held at the fork: the child writes anything it prints to a fresh stream on stderr."""
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    os.dup2(2, 1)
    stream = io.TextIOWrapper(io.FileIO(os.dup(2), "w"), encoding="utf-8", errors="replace",
                              line_buffering=True)
    sys.stdin, sys.stdout, sys.stderr = open(os.devnull, encoding="utf-8"), stream, stream


def _no_crash_dump() -> None:
    # a native crash is reported as the check's ERROR; a dump of the gate's stack (pytest and
    # PYTHONFAULTHANDLER turn it on) would only be a traceback on stderr
    import faulthandler

    faulthandler.disable()


def _threads(threads: int) -> None:
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


def _collect(pid: int, fd: int, timeout_s: float) -> tuple[bytes | None, int | None, str | None]:
    """(the message, the exit status, "timeout" or "too large" or None); reading while the child writes,
    so a message larger than the pipe's buffer cannot stall it."""
    deadline = time.monotonic() + timeout_s
    buffer = bytearray()
    status: int | None = None
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            _kill(pid)
            return None, None, "timeout"
        ready, _, _ = select.select([fd], [], [], min(remaining, 0.2))
        if ready:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                break  # every writer is gone
            buffer += chunk
            if len(buffer) > MAX_RESULT_BYTES + _HEADER.size:
                _kill(pid)
                return None, None, "too large"
            continue
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            # gone, though something it started may hold the pipe: take what is there
            while select.select([fd], [], [], 0)[0]:
                chunk = os.read(fd, 1 << 20)
                if not chunk:
                    break
                buffer += chunk
            _kill_group(pid)
            return _message(buffer), status, None
    while status is None:  # the pipe closed: the child is ending
        done, found = os.waitpid(pid, os.WNOHANG)
        if done:
            status = found
        elif time.monotonic() > deadline:
            _kill(pid)
            return _message(buffer), None, None
        else:
            time.sleep(0.01)
    _kill_group(pid)
    return _message(buffer), status, None


def _message(buffer: bytearray) -> bytes | None:
    if len(buffer) < _HEADER.size:
        return None
    (size,) = _HEADER.unpack_from(buffer)
    if len(buffer) != _HEADER.size + size:
        return None
    return bytes(buffer[_HEADER.size:])


def _kill(pid: int) -> None:
    _kill_group(pid)
    try:
        os.kill(pid, signal.SIGKILL)
    except OSError:
        pass
    try:
        os.waitpid(pid, 0)
    except ChildProcessError:
        pass


def _kill_group(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGKILL)
    except OSError:
        pass


def _death(status: int | None) -> Outcome:
    if status is not None and os.WIFSIGNALED(status):
        number = os.WTERMSIG(status)
        try:
            name = signal.Signals(number).name
        except ValueError:
            name = f"signal {number}"
        why = {"SIGSEGV": "a native crash", "SIGBUS": "a native crash", "SIGILL": "a native crash",
               "SIGFPE": "a native crash", "SIGABRT": "an abort", "SIGKILL": "killed, perhaps for memory"}.get(name, "")
        return Outcome(failure=f"its process was killed by {name} ({number}){': ' + why if why else ''}; "
                               "nothing it measured is kept", kind="signal")
    code = os.WEXITSTATUS(status) if status is not None and os.WIFEXITED(status) else None
    said = f"with status {code}" if code is not None else "for an unknown reason"
    return Outcome(failure=f"its process ended {said} without sending back a result (os._exit, or a message "
                           "that came back cut short)", kind="exit")


def _decoded(data: bytes) -> Outcome:
    try:
        message = _Unpickler(io.BytesIO(data)).load()
    except Exception as exc:  # noqa: BLE001 - whatever came back, it is not a result
        return Outcome(failure=f"what its process sent back could not be read ({type(exc).__name__}: {exc})",
                       kind="unsendable")
    if not (isinstance(message, tuple) and len(message) == 2 and message[0] in ("returned", "raised", "input",
                                                                                 "unsendable")):
        return Outcome(failure="what its process sent back is not a result", kind="unsendable")
    kind, value = message
    if kind == "returned":
        return Outcome(value)
    if kind == "input":
        if not (isinstance(value, tuple) and len(value) == 4 and isinstance(value[0], str)
                and type(value[1]) is int and value[1] in USER_ERROR_CODES and isinstance(value[2], str)
                and (value[3] is None or isinstance(value[3], str))):
            return Outcome(failure="what its process sent back is not a result", kind="unsendable")
        return Outcome(failure=value[0], kind="raised", user_error=(value[1], value[2], value[3]))
    if kind == "raised":
        return Outcome(failure=str(value), kind="raised")
    return Outcome(failure=f"what it returned could not be sent back from its process ({value})", kind="unsendable")


# ---------------------------------------------------------------- what may come back

#: the classes a result is made of; anything else comes back as a stand-in of the same name
_ALLOWED: dict[tuple[str, str], Any] = {("graspaudit.results", c.__name__): c
                                        for c in (CheckResult, Condition, Picture, Status)}
_ALLOWED.update({("builtins", n): getattr(builtins, n) for n in ("set", "frozenset", "complex", "slice")})
#: the numpy functions an array or a numpy number is rebuilt with (numpy 1 and 2 spell them apart)
_NUMPY = {("numpy", "dtype"), ("numpy", "ndarray"), ("numpy.core.multiarray", "_reconstruct"),
          ("numpy.core.multiarray", "scalar"), ("numpy.core.numeric", "_frombuffer"),
          ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
          ("numpy._core.numeric", "_frombuffer")}


class _Stranger:
    """Stands for an object of a class the gate does not take back; only its name is kept."""

    def __new__(cls, *args: Any, **kwargs: Any) -> "_Stranger":
        return object.__new__(cls)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass

    def append(self, item: Any) -> None:
        pass

    def extend(self, items: Any) -> None:
        pass

    def __setitem__(self, key: Any, value: Any) -> None:
        pass


class _Unpickler(pickle.Unpickler):
    """Reads back only results, numpy arrays and plain data: a child that something hostile
    took over cannot make the gate run code by what it sends."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if (module, name) in _NUMPY:
            import importlib

            return getattr(importlib.import_module(module), name)
        return type(name, (_Stranger,), {"__module__": module, "__qualname__": name})


# ---------------------------------------------------------------- what is sent


def portable(value: Any) -> Any:
    """``value`` ready to cross the pipe: a result's measured values (metrics, evidence, each
    condition's actual) keep numbers, text and numpy data and lose other objects to the text
    the JSON report would show anyway, so the report reads the same as from an in-process run;
    anything that is not a result is sent as it is, for the parent to judge."""
    if type(value) is not CheckResult:
        return value
    conditions = value.conditions
    if isinstance(conditions, list):
        conditions = [replace(c, actual=_plain(c.actual)) if type(c) is Condition else c for c in conditions]
    return replace(value, conditions=conditions,
                   metrics=_plain(value.metrics) if isinstance(value.metrics, dict) else value.metrics,
                   evidence=_plain(value.evidence) if isinstance(value.evidence, dict) else value.evidence,
                   pictures=[p for p in value.pictures if type(p) is Picture] if isinstance(value.pictures, list)
                   else value.pictures)


def _plain(value: Any, depth: int = 0) -> Any:
    import numpy

    from graspaudit.results import _jsonable

    if depth > 64:
        return str(value)
    if value is None or type(value) in (bool, int, float, str) or isinstance(value, (Status, numpy.generic)):
        return value
    if isinstance(value, numpy.ndarray) and value.dtype != object:
        return value
    if isinstance(value, dict):
        return {k if type(k) in (str, int, float, bool) else str(k): _plain(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)) and not isinstance(value, Enum):
        items = [_plain(v, depth + 1) for v in value]
        return tuple(items) if type(value) is tuple else items
    return _jsonable(value)
