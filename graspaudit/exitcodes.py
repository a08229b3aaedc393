"""The one exit-code enum every graspaudit command returns (documented in the README)."""

from enum import IntEnum


class ExitCode(IntEnum):
    """Process exit codes; a CI gate may rely on these values never changing."""

    OK = 0  #: the command did what was asked; an audit's verdict was PASS (or WARN)
    FAILED = 1  #: an audit ran and its verdict is FAIL
    USAGE = 2  #: the command line is wrong (unknown option, missing argument)
    BAD_INPUT = 3  #: an input file is missing, unreadable, corrupt or does not fit the model
    UNSAFE_MODEL = 4  #: a model file was refused because loading it could run code
    INCOMPLETE = 5  #: an audit could not run to a verdict (a check errored): never a pass
    PLUGIN_ERROR = 6  #: a plugin named by the user is missing or broken
    INTERNAL = 70  #: a bug in graspaudit: please report it with GRASPAUDIT_DEBUG=1 output
