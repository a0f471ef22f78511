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


class ComponentValueError(ConfigError, ValueError):
    """A registered component refused a value of its config when it was built (its constructor's
    ValueError, prefixed with the component's kind and name); still a ValueError for code that
    builds components directly."""


class RegistryError(PipkitError, KeyError):
    """An unknown or duplicate registry name, or a built object of the wrong type."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class DataError(PipkitError):
    """A dataset root, table or file that cannot be used."""


class DataFileError(DataError):
    """One file of a dataset is missing or unreadable; the message names it.

    ``DataFileError(path, reason)``. torch re-raises a DataLoader worker's exception in the
    main process as ``type(exc)(text)`` with the worker's formatted traceback as the only
    argument; that form is accepted too: path and reason come back from its last line, and
    the traceback is kept in ``worker_traceback``.
    """

    def __init__(self, path: str | Path, reason: str | None = None) -> None:
        self.worker_traceback: str | None = None
        if reason is None:
            text = str(path)
            self.worker_traceback = text
            lines = [ln for ln in text.strip().splitlines() if ln.strip()]
            _, _, body = (lines[-1] if lines else "").partition(": ")
            path, _, reason = body.rpartition(": ")
            if not path:
                path, reason = body or text, "unreadable"
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):  # survive pickling across DataLoader workers
        return (type(self), (self.path, self.reason))
