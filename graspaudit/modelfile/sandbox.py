"""A worker process for untrusted compiled models, confined so that it cannot touch the machine.

The worker is forked from graspaudit (torch already imported, so it starts in milliseconds),
closes every inherited file descriptor but its socket, and before it sees any of the model
confines itself: ``PR_SET_NO_NEW_PRIVS``, Landlock with no allowed path (no file may be read,
written, created or removed; no TCP bind or connect; no signals or abstract sockets outside
itself), ``RLIMIT_FSIZE=0``, ``RLIMIT_CORE=0``, an address-space ceiling of the process's size
plus ``Limits.model_memory_bytes``, and ``RLIMIT_CPU`` set before each request to the CPU
seconds that request may use. Where the kernel has no Landlock the resource limits still
apply and graspaudit says so on stderr.

The parent talks to it over a socket pair in the frames of :mod:`graspaudit.modelfile.ts_wire`.
"""

from __future__ import annotations

import ctypes
import os
import resource
import signal
import socket
import sys
import threading
import time
import warnings
from typing import Any, Callable

import torch

from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.limits import LimitExceeded, current_limits
from graspaudit.modelfile.ts_wire import recv_frame, send_frame

Handler = Callable[[dict[str, Any], list[torch.Tensor]], tuple[dict[str, Any], list[torch.Tensor]]]

# Landlock (linux/landlock.h); the syscall numbers are the same on every architecture
_SYS_CREATE_RULESET, _SYS_ADD_RULE, _SYS_RESTRICT_SELF = 444, 445, 446
_RULE_PATH_BENEATH = 1
_FS_READ = (1 << 2) | (1 << 3)  # READ_FILE, READ_DIR
_CREATE_RULESET_VERSION = 1
_PR_SET_NO_NEW_PRIVS, _PR_SET_PDEATHSIG = 38, 1
_FS_ACCESS_BY_ABI = {1: (1 << 13) - 1, 2: (1 << 14) - 1, 3: (1 << 15) - 1, 4: (1 << 15) - 1,
                     5: (1 << 16) - 1}
_NET_BIND_CONNECT_TCP = 0b11
_SCOPE_ABSTRACT_UNIX_SOCKET_AND_SIGNAL = 0b11

_warned = False
#: what torch and oneDNN say when an allocation fails under the worker's memory ceiling (oneDNN
#: cannot create a primitive whose scratch memory it cannot get)
_OUT_OF_MEMORY = ("can't allocate memory", "not enough memory", "could not create a primitive")
#: the worker's exit status when it could not confine itself (it then runs nothing of the model)
EXIT_UNCONFINED = 77


class _RulesetAttr(ctypes.Structure):
    _fields_ = [("handled_access_fs", ctypes.c_uint64), ("handled_access_net", ctypes.c_uint64),
                ("scoped", ctypes.c_uint64)]


class _PathBeneathAttr(ctypes.Structure):
    _pack_ = 1
    _fields_ = [("allowed_access", ctypes.c_uint64), ("parent_fd", ctypes.c_int32)]


def _libc() -> Any:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.syscall.restype = ctypes.c_long
    return libc


def landlock_abi() -> int:
    """The kernel's Landlock ABI version (0: none)."""
    if not sys.platform.startswith("linux"):
        return 0
    abi = _libc().syscall(_SYS_CREATE_RULESET, None, ctypes.c_size_t(0), ctypes.c_uint32(_CREATE_RULESET_VERSION))
    return max(int(abi), 0)


def _landlock_deny_all(readable: tuple[str, ...] = ()) -> int:
    """Forbid this process (and anything it starts) every filesystem access Landlock governs
    but reading under ``readable``, and TCP bind/connect, signals and abstract sockets across
    its boundary; returns the ABI."""
    abi = landlock_abi()
    if abi < 1:
        return 0
    libc = _libc()
    attr = _RulesetAttr(_FS_ACCESS_BY_ABI[min(abi, 5)], _NET_BIND_CONNECT_TCP if abi >= 4 else 0,
                        _SCOPE_ABSTRACT_UNIX_SOCKET_AND_SIGNAL if abi >= 6 else 0)
    size = 24 if abi >= 6 else 16 if abi >= 4 else 8
    fd = libc.syscall(_SYS_CREATE_RULESET, ctypes.byref(attr), ctypes.c_size_t(size), ctypes.c_uint32(0))
    if fd < 0:  # the kernel has Landlock but refused this ruleset: never run unconfined silently
        raise OSError(ctypes.get_errno(), "landlock_create_ruleset failed")
    try:
        for path in readable:
            try:
                parent = os.open(path, os.O_PATH | os.O_CLOEXEC)
            except OSError:
                continue
            try:
                rule = _PathBeneathAttr(_FS_READ, parent)
                libc.syscall(_SYS_ADD_RULE, ctypes.c_int(fd), ctypes.c_int(_RULE_PATH_BENEATH),
                             ctypes.byref(rule), ctypes.c_uint32(0))
            finally:
                os.close(parent)
        if libc.syscall(_SYS_RESTRICT_SELF, ctypes.c_int(fd), ctypes.c_uint32(0)) != 0:
            raise OSError(ctypes.get_errno(), "landlock_restrict_self failed")
    finally:
        os.close(fd)
    return abi


def _vm_bytes() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def install_dirs() -> tuple[str, ...]:
    """Where Python and torch are installed: the worker may read there (and nowhere else), so
    a module torch imports lazily still loads; the files are the same for everyone."""
    dirs = {sys.prefix, sys.base_prefix, sys.exec_prefix, os.path.dirname(os.path.dirname(torch.__file__))}
    return tuple(sorted(d for d in dirs if d and os.path.isdir(d) and d != "/"))


def confine(memory_bytes: int) -> int:
    """Confine the calling process for good; returns the Landlock ABI applied (0: none)."""
    libc = _libc()
    if libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS) failed")
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
    ceiling = _vm_bytes() + memory_bytes
    for limit in (resource.RLIMIT_AS, resource.RLIMIT_DATA):
        _soft, hard = resource.getrlimit(limit)  # a caller's own ceiling may be lower still
        below = ceiling if hard == resource.RLIM_INFINITY else min(ceiling, hard)
        resource.setrlimit(limit, (below, below))
    return _landlock_deny_all(install_dirs())


def set_cpu_budget(seconds: float) -> None:
    """Let this process use ``seconds`` more CPU seconds before the kernel stops it (SIGXCPU)."""
    used = time.process_time()
    _soft, hard = resource.getrlimit(resource.RLIMIT_CPU)
    soft = max(int(used + seconds), int(used) + 1)  # whole seconds: the kernel counts no finer
    if hard != resource.RLIM_INFINITY:
        soft = min(soft, hard)
    resource.setrlimit(resource.RLIMIT_CPU, (soft, hard))


# -- the worker process ----------------------------------------------------------------------


class WorkerDied(Exception):
    """The worker ended (or was ended) before it answered; ``cause`` says why."""

    def __init__(self, cause: str, signal_number: int | None = None, exit_status: int | None = None):
        super().__init__(cause)
        self.cause = cause
        self.signal_number = signal_number
        self.exit_status = exit_status


class Worker:
    """A confined child process answering requests with ``handler`` (which runs only there).

    ``prepare`` runs in the child after confinement, in the thread that serves requests (it
    may read only where the confinement lets it: Python's and torch's installation). A child
    that cannot confine itself as the kernel promised exits with :data:`EXIT_UNCONFINED`
    before it runs anything. A worker belongs to the process that started it: a forked copy of the parent must
    start its own, never share this socket.
    """

    def __init__(self, handler: Handler, prepare: Callable[[], None] = lambda: None):
        limits = current_limits()
        self.owner_pid = os.getpid()
        self.max_reply_bytes = limits.tensor_elements * 8
        parent_sock, child_sock = socket.socketpair()
        self.landlock = landlock_abi()
        if self.landlock < 1:
            _warn_once("the kernel has no Landlock: untrusted TorchScript runs in a worker with resource "
                       "limits only, without a filesystem and network sandbox")
        pid = os.fork()
        if pid == 0:  # the child never returns into graspaudit
            code = 0
            try:
                parent_sock.close()
                _child_main(child_sock, handler, prepare, limits.model_memory_bytes)
            except BaseException:  # noqa: BLE001 - nothing of the parent's may run in the child
                code = 1
            finally:
                os._exit(code)
        child_sock.close()
        self.pid = pid
        self.sock = parent_sock
        self.exit_status: int | None = None

    def request(self, header: dict[str, Any], tensors: list[torch.Tensor], wall_s: float
                ) -> tuple[dict[str, Any], list[torch.Tensor]]:
        """Send one request and wait up to ``wall_s`` seconds for its reply; WorkerDied if the
        worker ends, is killed for overrunning, or answers out of protocol."""
        if os.getpid() != self.owner_pid:
            raise RuntimeError("a sandboxed model's worker is used from a process that did not start it")
        if self.pid is None:
            raise WorkerDied("the worker was already stopped")
        try:
            send_frame(self.sock, header, tensors)
            reply = recv_frame(self.sock, self.max_reply_bytes, time.monotonic() + wall_s)
        except TimeoutError:
            self.close()
            raise WorkerDied(f"it did not answer within {wall_s:.0f} s (wall clock)") from None
        except (OSError, EOFError):
            reply = None
        except ValueError as exc:
            self.close()
            raise WorkerDied(f"it answered out of protocol ({exc})") from None
        if reply is None:
            raise self._died()
        return reply

    def _died(self) -> WorkerDied:
        status = self.close()
        if status is not None and os.WIFSIGNALED(status):
            number = os.WTERMSIG(status)
            return WorkerDied(f"it was stopped by {signal.Signals(number).name}", number)
        code = os.WEXITSTATUS(status) if status is not None and os.WIFEXITED(status) else None
        if code == EXIT_UNCONFINED:
            return WorkerDied("it could not confine itself (the kernel refused its Landlock ruleset or "
                              "resource limits)", exit_status=code)
        return WorkerDied("it exited" + (f" with status {code}" if code is not None else ""), exit_status=code)

    def close(self) -> int | None:
        """Stop the worker (if this process started it) and reap it; its wait status."""
        if self.pid is None or os.getpid() != self.owner_pid:
            return self.exit_status
        try:
            self.sock.close()
        except OSError:
            pass
        pid, self.pid = self.pid, None
        try:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done == 0:
                os.kill(pid, signal.SIGKILL)
                done, status = os.waitpid(pid, 0)
            self.exit_status = status
        except (ChildProcessError, ProcessLookupError):
            self.exit_status = None
        return self.exit_status

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def _child_main(sock: socket.socket, handler: Handler, prepare: Callable[[], None], memory_bytes: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's; it ends the worker
    for number in (signal.SIGTERM, signal.SIGPIPE, signal.SIGXCPU, signal.SIGXFSZ):
        signal.signal(number, signal.SIG_DFL)
    null = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(null, fd)
    # fresh stream objects: a parent's thread may have held the old ones' locks at the fork
    sys.stdout = sys.stderr = open(os.devnull, "w")
    warnings.simplefilter("ignore")
    keep = sock.fileno()
    os.closerange(3, keep)
    os.closerange(keep + 1, _max_fd())
    try:
        confine(memory_bytes)
    except OSError:
        os._exit(EXIT_UNCONFINED)
    # This thread holds the parent's OpenMP pool, whose threads did not survive the fork: an
    # OpenMP region started here would wait for them for ever. A new thread gets a pool of its
    # own (and inherits the confinement, which is why it starts only now).
    failed: list[BaseException] = []

    def serve() -> None:
        try:
            prepare()
            _serve(sock, handler)
        except BaseException as exc:  # noqa: BLE001 - reported by the exit status
            failed.append(exc)

    thread = threading.Thread(target=serve, name="graspaudit-sandbox")
    thread.start()
    thread.join()
    if failed:
        raise failed[0]


def _serve(sock: socket.socket, handler: Handler) -> None:
    while True:
        request = recv_frame(sock, 1 << 62)
        if request is None:
            return
        header, tensors = request
        set_cpu_budget(float(header.get("cpu_s", 1.0)))
        try:
            reply, out = handler(header, tensors)
        except MemoryError:
            reply, out = {"error": "memory", "message": "out of memory"}, []
        except Exception as exc:  # noqa: BLE001 - the model's errors go back to the parent
            text = str(exc)
            kind = "memory" if any(sign in text for sign in _OUT_OF_MEMORY) else "model"
            reply, out = {"error": kind, "message": text[-2000:], "type": type(exc).__name__}, []
        reply["cpu_total_s"] = time.process_time()
        send_frame(sock, reply, out)


def _max_fd() -> int:
    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    return soft if soft != resource.RLIM_INFINITY and soft < 1 << 20 else 1 << 16


def _warn_once(text: str) -> None:
    global _warned
    if not _warned:
        _warned = True
        print(f"graspaudit: warning: {text}", file=sys.stderr)


def died_error(model: str, what: str, died: WorkerDied, cpu_s: float, cpu_limit: str) -> BadInputError:
    """The one-line error for a worker that ended during ``what``."""
    if died.signal_number == signal.SIGXCPU:
        return LimitExceeded(f"model {model}'s {what} (more than {cpu_s:.0f} CPU s)", cpu_limit)
    if died.signal_number == signal.SIGXFSZ:
        return BadInputError(f"model {model} tried to write a file during its {what} and was stopped",
                             hint="graspaudit runs TorchScript in a sandbox without file access")
    if died.exit_status == EXIT_UNCONFINED:
        return UnsafeModelError(f"model {model} was not run: its sandboxed worker {died.cause}",
                                hint="graspaudit does not run untrusted TorchScript outside its sandbox")
    return BadInputError(f"model {model}'s sandboxed worker failed during its {what}: {died.cause}",
                         hint="the archive may be damaged or hostile")


