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
