"""Start a run from another run's weights (``pipkit train init_from=CKPT``).

UniAD and ViP3D train in stages: perception first, then the whole model from those weights with
a fresh optimizer. ``init_from`` does that stage change: unlike ``ckpt_path`` (a resume, which
restores the optimizer, the schedule and the step count), it copies only model weights, into the
top-level parts named by ``init_modules`` (all parts the checkpoint has, by default), and the
run counts its steps from 0. A part that is asked for must be in the checkpoint with every
tensor of the same shape; anything else is a one-line error before training starts, so a stage
never silently runs on half-loaded weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from pipkit.errors import PipkitError
from pipkit.training.checkpoints import read_checkpoint


@dataclass(frozen=True)
class WarmStart:
    """What :func:`warm_start` loaded: ``loaded`` parts (with their tensor count), ``fresh``
    parts of the model that kept their initialization, and the count of ``ignored`` checkpoint
    tensors of the loaded parts that this model's parts do not have (another config of them)."""

    loaded: dict[str, int]
    fresh: tuple[str, ...]
    ignored: int = 0

    def summary(self, ckpt: str) -> str:
        parts = ", ".join(f"{name} ({count} tensors)" for name, count in self.loaded.items())
        fresh = ", ".join(self.fresh) or "none"
        extra = f"; {self.ignored} checkpoint tensors of those parts unused" if self.ignored else ""
        return f"init_from={ckpt}: loaded {parts}; initialized afresh: {fresh}{extra}"


def warm_start(model: nn.Module, ckpt: str, modules: Sequence[str] | None = None) -> WarmStart:
    """Copy the weights of ``modules`` (top-level children of ``model``, e.g. ``backbone``,
    ``det_head``; None: every child the checkpoint has weights for) from ``ckpt`` into ``model``.

    Raises :class:`~pipkit.errors.PipkitError` (one line naming the option and the part or tensor)
    when a named part is not in the model or not in the checkpoint, or a tensor is missing or has
    another shape. Nothing is copied unless everything checks out.
    """
    _, weights = read_checkpoint(ckpt, "init_from")
    parts = [name for name, child in model.named_children() if child.state_dict()]
    in_ckpt = {name.split(".", 1)[0] for name in weights}
    if modules is None:
        chosen = [name for name in parts if name in in_ckpt]
        if not chosen:
            raise PipkitError(f"init_from={ckpt}: none of the model's parts ({', '.join(parts)}) is in the checkpoint")
    else:
        chosen = list(dict.fromkeys(str(m) for m in modules))
        for name in chosen:
            if name not in parts:
                raise PipkitError(f"init_modules: {name!r} is not a part of this model ({', '.join(parts)})")
            if name not in in_ckpt:
                raise PipkitError(f"init_modules: {name!r} is not in init_from={ckpt} (it has {', '.join(sorted(in_ckpt))})")
    update: dict[str, dict[str, torch.Tensor]] = {}
    for name in chosen:
        update[name] = {}
        for key, tensor in getattr(model, name).state_dict().items():
            full = f"{name}.{key}"
            source = weights.get(full)
            if source is None:
                raise PipkitError(f"init_from={ckpt}: the checkpoint lacks {full} (another {name} config?)")
            if source.shape != tensor.shape:
                raise PipkitError(f"init_from={ckpt}: {full} has shape {tuple(source.shape)} in the checkpoint, "
                                  f"{tuple(tensor.shape)} in this model")
            update[name][key] = source
    for name, part in update.items():  # every check passed: now copy
        getattr(model, name).load_state_dict(part, strict=True)
    loaded = {name: len(part) for name, part in update.items()}
    offered = sum(1 for full in weights if full.split(".", 1)[0] in update)
    return WarmStart(loaded=loaded, fresh=tuple(name for name in parts if name not in loaded),
                     ignored=offered - sum(loaded.values()))


__all__ = ["WarmStart", "warm_start"]
