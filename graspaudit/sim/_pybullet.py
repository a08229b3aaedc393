"""pybullet, imported without the banners its C code prints (which would litter command output)."""

import contextlib
import ctypes
import os
import sys


@contextlib.contextmanager
def quiet(fds=(1, 2)):
    """Send what C code writes to stdout/stderr inside the block to /dev/null."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in fds}
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
        ctypes.CDLL(None).fflush(None)  # empty C's buffers while they still lead nowhere
    finally:
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


with quiet((2,)):
    import pybullet as pb  # noqa: E402
