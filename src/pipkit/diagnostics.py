"""A trained checkpoint with the data it was trained on: what the diagnosis commands and scripts start from.

:func:`checkpoint_and_data` loads a checkpoint's model and sets up the data module of a config with the
model's own history length, stride and horizon (so that its batches fit the model), and fixes the seed that
picks the samples, so that two checkpoints diagnosed one after the other see the same samples.
``pipkit diagnose-agents`` and ``pipkit diagnose-map`` use it, and so do the scripts in ``bench/``::

    from pipkit.diagnostics import checkpoint_and_data

    run = checkpoint_and_data("outputs/train/RUN/checkpoints/last.ckpt", ["data.batch_size=2"])
    batch = next(iter(run.datamodule.dataloader("val", shuffle=True)))
    out = run.model(batch)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch
from omegaconf import DictConfig, open_dict

DEFAULT_EXPERIMENT = "experiment=demo"
"""The config a checkpoint's data is composed from when no config is given: the demo's data set-up."""


class CheckpointData(NamedTuple):
    """A checkpoint's model and the data module set up for it."""

    model: Any
    """The :class:`~pipkit.models.pip.PIP` of the checkpoint, in eval mode, on the CPU."""
    datamodule: Any
    """A :class:`~pipkit.data.source.PIPData` (no Lightning), set up: ``datamodule.dataloader(split, shuffle)``."""
    anchors_m: torch.Tensor | None
    """``(K, 2)`` the endpoint anchors of the checkpoint's loss (``loss.motion.assignment=anchor``), else None."""
    postprocess: dict[str, Any]
    """The checkpoint's post-processing options (:func:`pipkit.models.postprocess.postprocess`'s keywords)."""
    hparams: dict[str, Any]
    """The checkpoint's saved hyper-parameters (``model``, ``loss``, ...)."""


def anchors_of(hparams: Mapping[str, Any]) -> torch.Tensor | None:
    """``(K, 2)`` the endpoint anchors of a checkpoint's loss where it assigns the mode score by anchor, else None."""
    motion = dict((hparams.get("loss") or {}).get("motion") or {})
    anchors = motion.get("anchors_m") if motion.get("assignment") == "anchor" else None
    return None if anchors is None else torch.tensor(anchors, dtype=torch.float32)


def checkpoint_and_data(ckpt: str, overrides: Sequence[str] = (), batch_size: int = 2, *,
                        cfg: DictConfig | None = None, seed: int = 0) -> CheckpointData:
    """The checkpoint ``ckpt`` with its data, the sample-picking seed fixed (``torch.manual_seed(seed)``).

    The data is ``cfg.data`` (a composed config, e.g. a command's) with the model's ``num_history_frames``,
    ``history_stride`` and ``num_future_steps``, ``batch_size`` and no loader processes; without ``cfg``,
    that of ``train`` composed with ``experiment=demo``, those five and then ``overrides``. A file that is not a pipkit checkpoint,
    or a bad override, raises a one-line :class:`~pipkit.errors.PipkitError`.
    """
    from pipkit.commands.build import build_datamodule
    from pipkit.commands.checkpoint import load_checkpoint_model

    model, post_cfg, hparams = load_checkpoint_model(ckpt)
    own = {"num_history_frames": model.num_history_frames, "history_stride": model.history_stride,
           "num_future_steps": model.num_future_steps, "batch_size": int(batch_size), "num_workers": 0}
    if cfg is None:
        from pipkit.config import compose

        cfg = compose("train", [DEFAULT_EXPERIMENT, *(f"data.{k}={v}" for k, v in own.items()), *overrides])
    else:
        with open_dict(cfg):
            for key, value in own.items():
                cfg.data[key] = value
    dm = build_datamodule(cfg, lightning=False)
    dm.setup("fit")
    torch.manual_seed(seed)
    return CheckpointData(model, dm, anchors_of(hparams), post_cfg, hparams)
