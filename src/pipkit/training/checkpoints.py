"""Reading a pipkit checkpoint (a Lightning ``.ckpt`` of PIPModule) without the Trainer, with a
one-line error naming the option (``ckpt_path``, ``init_from``) for a file that is none."""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from pipkit.errors import PipkitError

CHECKPOINT_ERRORS = (KeyError, TypeError, RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError)


def checkpoint_error(exc: BaseException) -> str:
    """Why a file is not a pipkit checkpoint, in a few words, from the error that loading it raised."""
    if isinstance(exc, (pickle.UnpicklingError, EOFError)):
        return "not a torch checkpoint file"
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def read_checkpoint(ckpt: str, option: str) -> tuple[dict, dict[str, torch.Tensor]]:
    """``(the whole saved dict, its model.* tensors without the prefix)`` of a PIPModule checkpoint
    (a Lightning ``.ckpt``); a file that is none is one line naming ``option`` (``ckpt_path``,
    ``init_from``)."""
    path = Path(ckpt).expanduser()
    if not path.is_file():
        raise PipkitError(f"{option}={ckpt}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        weights = state["state_dict"]
    except CHECKPOINT_ERRORS as exc:
        raise PipkitError(f"{option}={ckpt}: not a pipkit checkpoint ({checkpoint_error(exc)})") from None
    own = {k[len("model."):]: v for k, v in weights.items() if k.startswith("model.")}
    if not own:
        raise PipkitError(f"{option}={ckpt}: not a pipkit checkpoint (no model.* weights)")
    return state, own


__all__ = ["CHECKPOINT_ERRORS", "checkpoint_error", "read_checkpoint"]
