"""One error hierarchy for Machine Dr.; every error carries a hint of what to do."""

from __future__ import annotations


class MachdrError(Exception):
    """Base error. ``hint`` says what the user should do; the CLI prints both on one line."""

    hint: str = ""

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        if hint is not None:
            self.hint = hint

    def oneline(self) -> str:
        """The message and hint as the single line the CLI prints."""
        msg = " ".join(str(self).split())
        return f"{msg} (hint: {self.hint})" if self.hint else msg


def describe(exc: BaseException) -> str:
    """Any exception as one line: a Machine Dr. error's message and hint (:meth:`MachdrError.oneline`),
    anything else its type and message (``OSError: [Errno 28] No space left on device``)."""
    if isinstance(exc, MachdrError):
        return exc.oneline()
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class ConfigError(MachdrError, ValueError):
    """A machine or configuration file is missing, does not parse or has an invalid value."""

    hint = "fix the named key in the file; see docs/machine.md for the allowed values"


class UsageError(MachdrError, ValueError):
    """A command-line option is out of range or inconsistent with the machine."""

    hint = "see the command's --help for the allowed values"


class ModelError(MachdrError, ValueError):
    """The model cannot be evaluated for the given parameters (e.g. unknown loop or axis)."""


class DriverError(MachdrError, RuntimeError):
    """The control refused or failed an operation."""


class GainError(DriverError):
    """A gain write was refused because the value is unsafe or out of bounds."""

    hint = "choose gains inside the axis's bounds (machine file [axes.<A>.bounds])"


class SafetyAbort(DriverError):
    """An excitation crossed a safety limit and was stopped."""


class CaptureFileError(MachdrError, ValueError):
    """A capture file is truncated, corrupt or not a Machine Dr. capture."""

    hint = "re-record the capture; a partial file can be checked with `machdr-agent inspect`"
