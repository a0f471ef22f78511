"""Reading a pipkit checkpoint (a Lightning ``.ckpt`` of PIPModule) safely, with one-line errors.

Researchers share checkpoints, and a ``.ckpt`` is a pickle: read with ``torch.load(weights_only=False)``
a crafted one runs any function it names. Every pipkit path that reads one (``train ckpt_path=``
resume, ``train init_from=``, ``eval``, ``predict``, ``bench``, ``viz``) therefore goes through
:func:`safe_loading`: ``torch.load(weights_only=True)``, which rebuilds only tensors and plain
containers, plus the explicit allow-list :data:`CHECKPOINT_TYPES`. A file holding any other type is
refused in one line naming the option, the file and the type, before anything of it runs.

A file that is not readable at all (a zip archive cut short, as a kill during a non-atomic write
leaves it) is told in one line naming the newest readable checkpoint beside it
(:func:`check_readable`). This module imports torch only when it loads, so that the CLI can check a
path before its heavy imports.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from pipkit.errors import PipkitError

if TYPE_CHECKING:
    import torch

CHECKPOINT_ERRORS = (KeyError, TypeError, RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError)

CHECKPOINT_TYPES: tuple[Any, ...] = ()
"""The types a pipkit checkpoint holds beyond those ``torch.load(weights_only=True)`` rebuilds by itself
(tensors, ``torch.Size``, dtypes, ``OrderedDict``, dicts, lists, tuples, sets, strings, numbers, booleans,
None): none. PIPModule saves its hyper-parameters as plain containers (``commands.build.build_module`` converts the
OmegaConf nodes), its schedule's lambda is a closure (saved as None), and Lightning's loop, optimizer,
callback and mixed-precision states are numbers, strings and tensors. ``tests/test_checkpoint_safety.py``
checks that a trained run's checkpoint needs nothing else, so a new type shows up there as a failing test,
to be added here by name (a class, never a function that can be called with arguments)."""

_NOT_A_ZIP = "not the zip archive torch.save writes"
_ZIP_MAGIC = b"PK\x03\x04"
_REFUSED_PATTERNS = (
    re.compile(r"GLOBAL (\S+?)(?: was not an allowed global| whose module)"),  # a class or function by name
    re.compile(r"but got <class '([^']+)'>"),  # an object of a class built or created
    re.compile(r"unrecognized function (.+?)(?: which belongs to |$)", re.MULTILINE),  # a function called
)


def checkpoint_error(exc: BaseException) -> str:
    """Why a file is not a pipkit checkpoint, in a few words, from the error that loading it raised."""
    if isinstance(exc, (pickle.UnpicklingError, EOFError)):
        return "not a torch checkpoint file"
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def refused_type(exc: BaseException) -> str | None:
    """The type or function that ``torch.load(weights_only=True)`` refused, from its error's text
    (``posix.system``, ``collections.defaultdict``); None for an error that is no such refusal."""
    text = str(exc)
    for pattern in _REFUSED_PATTERNS:
        found = pattern.search(text)
        if found:
            return found[1].strip()
    return None


def refusal(option: str, ckpt: str, name: str) -> PipkitError:
    """The one-line error for a checkpoint that holds ``name``, a type or function pipkit does not load."""
    return PipkitError(
        f"{option}={ckpt}: refused to load: it holds {name}, which is none of the types a pipkit checkpoint "
        f"holds (read with torch.load(weights_only=True), so that a shared file cannot run code)"
    )


def _allowed_types() -> AbstractContextManager[Any]:
    """``torch.serialization.safe_globals(CHECKPOINT_TYPES)``; torch without that context manager gets them
    added for the process (they are pipkit's own types, safe in any load)."""
    import torch

    serialization = torch.serialization
    if hasattr(serialization, "safe_globals"):
        return serialization.safe_globals(list(CHECKPOINT_TYPES))
    if CHECKPOINT_TYPES:
        serialization.add_safe_globals(list(CHECKPOINT_TYPES))
    return nullcontext()


@contextmanager
def safe_loading(option: str, ckpt: str) -> Iterator[None]:
    """Inside it, ``torch.load(weights_only=True)`` also accepts :data:`CHECKPOINT_TYPES`, and its refusal
    of any other type becomes one line naming ``option``, ``ckpt`` and the type. The loads inside must pass
    ``weights_only=True`` themselves; other errors pass through."""
    with _allowed_types():
        try:
            yield
        except pickle.UnpicklingError as exc:
            name = refused_type(exc)
            if name is None:
                raise
            raise refusal(option, ckpt, name) from None


def load_checkpoint_file(path: str | Path | BinaryIO, option: str, ckpt: str | None = None,
                         map_location: Any = "cpu") -> dict:
    """The saved dict of a checkpoint file (a path, or a file opened for reading), by ``torch.load(weights_only=True)`` and
    :data:`CHECKPOINT_TYPES`; a refused type is one line naming ``option`` and ``ckpt`` (default:
    ``path``)."""
    import torch

    with safe_loading(option, str(path) if ckpt is None else ckpt):
        return torch.load(path, map_location=map_location, weights_only=True)


def unreadable_reason(path: Path) -> str | None:
    """Why ``path`` cannot be read as a checkpoint, from its zip directory alone (it reads no tensor):
    :data:`_NOT_A_ZIP` for a file that never was one, a few words for an archive cut short or broken,
    None when its directory reads and it has the pickle torch.save writes."""
    try:
        with path.open("rb") as f:
            head = f.read(len(_ZIP_MAGIC))
        if head != _ZIP_MAGIC:
            return "an empty file" if not head else _NOT_A_ZIP
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except zipfile.BadZipFile as exc:
        if "not a zip file" in str(exc):  # no end-of-directory record: the end of the file is missing
            return "truncated zip archive: its directory at the end is missing"
        return f"broken zip archive: {exc}"
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    if not any(name.endswith("data.pkl") for name in names):
        return "a zip archive without the data.pkl torch.save writes"
    return None


def newest_readable(path: Path) -> Path | None:
    """The newest (by modification time) other ``*.ckpt`` beside ``path`` whose zip directory reads: the
    newest readable checkpoint of its run."""
    others = [p for p in path.parent.glob("*.ckpt") if p.is_file() and p.resolve() != path.resolve()]
    for other in sorted(others, key=lambda p: p.stat().st_mtime, reverse=True):
        if unreadable_reason(other) is None:
            return other
    return None


def check_readable(path: Path, option: str, given: str, verb: str = "use it") -> None:
    """Raise one line if ``path`` (given as ``option=given``) is no readable checkpoint. For an unreadable
    one the line names the newest readable checkpoint of its run and the override that uses it instead
    (``verb``: ``resume from it`` for a train resume)."""
    reason = unreadable_reason(path)
    if reason is None:
        return
    if reason == _NOT_A_ZIP:
        raise PipkitError(f"{option}={given}: not a pipkit checkpoint ({_NOT_A_ZIP})")
    subject = "the file" if given == str(path) else str(path)
    other = newest_readable(path)
    if other is None:
        raise PipkitError(f"{option}={given}: {subject} is unreadable ({reason}), and its run has no other "
                          f"readable checkpoint in {path.parent}")
    raise PipkitError(f"{option}={given}: {subject} is unreadable ({reason}); the newest readable checkpoint of "
                      f"its run is {other}: {verb} with {option}={other}")


def read_checkpoint(ckpt: str, option: str) -> tuple[dict, dict[str, torch.Tensor]]:
    """``(the whole saved dict, its model.* tensors without the prefix)`` of a PIPModule checkpoint
    (a Lightning ``.ckpt``), read safely (:func:`load_checkpoint_file`); a file that is none is one line
    naming ``option`` (``ckpt_path``, ``init_from``)."""
    path = Path(ckpt).expanduser()
    if not path.is_file():
        raise PipkitError(f"{option}={ckpt}: no such checkpoint file")
    check_readable(path, option, ckpt)
    try:
        state = load_checkpoint_file(path, option, ckpt)
        weights = state["state_dict"]
    except CHECKPOINT_ERRORS as exc:
        raise PipkitError(f"{option}={ckpt}: not a pipkit checkpoint ({checkpoint_error(exc)})") from None
    own = {k[len("model."):]: v for k, v in weights.items() if k.startswith("model.")}
    if not own:
        raise PipkitError(f"{option}={ckpt}: not a pipkit checkpoint (no model.* weights)")
    return state, own


__all__ = [
    "CHECKPOINT_ERRORS", "CHECKPOINT_TYPES", "check_readable", "checkpoint_error", "load_checkpoint_file",
    "newest_readable", "read_checkpoint", "refusal", "refused_type", "safe_loading", "unreadable_reason",
]
