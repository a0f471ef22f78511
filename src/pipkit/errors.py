"""User-facing errors.

Every mistake a user can make (a bad path, a corrupt file, an unknown option) raises a
:class:`PipkitError` whose message is one line naming the file, field or option. The CLI
prints it as ``pipkit: error: <message>`` and exits with status 2, without a traceback.
"""

from __future__ import annotations

from pathlib import Path


class PipkitError(Exception):
    """A user mistake, reported as one line without a traceback."""


class ConfigError(PipkitError):
    """An unknown config key, a wrong value type or an unknown config option."""


class RegistryError(PipkitError, KeyError):
    """An unknown or duplicate registry name, or a built object of the wrong type."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class DataError(PipkitError):
    """A dataset root, table or file that cannot be used."""


class DataFileError(DataError):
    """One file of a dataset is missing or unreadable; the message names it."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):  # survive pickling across DataLoader workers
        return (type(self), (self.path, self.reason))
