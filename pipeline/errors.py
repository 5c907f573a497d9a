"""The one error hierarchy of visemesh.

Every expected failure is a `PipelineError` whose message is one line: what was received, what
was expected, where (file, line, viseme) and how to fix it. The CLI prints that line and maps the
class to an exit code (`exit_code`); `-v` adds the traceback. Library code never prints or exits.
"""

from __future__ import annotations


class PipelineError(Exception):
    """Base of every error visemesh reports to a user."""

    exit_code = 1


class DefinitionError(PipelineError):
    """A stage or the graph of stages is declared wrongly (a programming error in stages/)."""

    exit_code = 2


class ParamsError(PipelineError):
    """A stage parameter override (`--set`, `[params.<stage>]`) is unknown or of the wrong type."""

    exit_code = 2


class InputError(PipelineError):
    """Bad input: a session file, a scan, a photo, an audio file, a command-line argument."""

    exit_code = 2


class DeviceError(PipelineError):
    """Hardware did not behave: no device at a port, a corrupt transfer, a device that went silent."""

    exit_code = 1


class WorkspaceBusy(PipelineError):
    """Another run holds the workspace lock."""

    exit_code = 1


class WorkspaceFault(PipelineError):
    """The workspace cannot be written: the disk is full, it is read-only, permission denied.
    The message names the path and the free space."""

    exit_code = 1


class StageFailed(PipelineError):
    """A stage raised something unexpected; the message names the stage and item."""

    exit_code = 1
