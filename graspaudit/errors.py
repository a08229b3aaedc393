"""Errors a user can fix; each carries its exit code and a hint on how to fix it."""

from __future__ import annotations

from graspaudit.exitcodes import ExitCode


class GraspauditError(Exception):
    """A problem with the user's input or environment, reported as one line, no traceback."""

    exit_code: ExitCode = ExitCode.BAD_INPUT

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.hint = hint

    def one_line(self) -> str:
        text = self.message.rstrip(".")
        return f"{text}. {self.hint}" if self.hint else f"{text}."


class BadInputError(GraspauditError):
    """An input file or value is missing, corrupt or does not fit."""

    exit_code = ExitCode.BAD_INPUT


class ModelFormatError(BadInputError):
    """A model file is not in a format graspaudit (or a plugin) can read."""


class UnsafeModelError(GraspauditError):
    """A model file would run code when loaded; refused unless the user opts in."""

    exit_code = ExitCode.UNSAFE_MODEL

    def __init__(self, message: str, hint: str | None = None, globals_: list[str] | None = None):
        super().__init__(message, hint)
        self.globals = list(globals_ or [])


class PluginError(GraspauditError):
    """A plugin is missing, broken, or does not provide what was asked for."""

    exit_code = ExitCode.PLUGIN_ERROR


def shown(text: str, most: int = 200) -> str:
    """``text`` as a one-line error shows it: cut to ``most`` characters, with its length."""
    return text if len(text) <= most else f"{text[:most]}... ({len(text)} characters)"


def path_error(exc: BaseException) -> BadInputError | None:
    """The one-line error for a path no file can have: longer than the system allows
    (``ENAMETOOLONG``) or holding a NUL byte. Such a path comes from the user (a flag, a key of a
    policy, scenario or spec), so it is bad input (exit 3), never a bug; None for anything else."""
    import errno

    if isinstance(exc, OSError) and exc.errno == errno.ENAMETOOLONG:
        # every such name is longer than the system's 255-character limit: shown() gives its length
        return BadInputError(f"the path {shown(str(exc.filename or ''), 120)} is longer than this system allows",
                             hint="check the path given")
    if isinstance(exc, ValueError) and "embedded null byte" in str(exc):
        return BadInputError("a path holds a NUL byte, which no file name can", hint="check the path given")
    return None
