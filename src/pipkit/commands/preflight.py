"""Checks a command runs before its work: where it writes, and whether a checkpoint fits the command line."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pipkit.commands.common import plain
from pipkit.errors import ConfigError


def check_output_path(path: str | Path, option: str) -> Path:
    """``path``, where a task will write a file or a directory, checked before the task's work: a
    ConfigError naming ``option`` when a file stands where one of its directories must be, or when its
    nearest existing ancestor is not writable. Nothing is created here. Returns the expanded path."""
    out = Path(path).expanduser()
    ancestor = out.absolute().parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ConfigError(f"{option}={path}: {ancestor} is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ConfigError(f"{option}={path}: {ancestor} is not writable")
    return out



def check_history_stride(model, cfg: DictConfig, ckpt: str) -> None:
    """ConfigError unless ``cfg.data.history_stride`` is the one ``model`` was trained with: frames
    at another interval make the velocity it reads from two BEVs wrong without any other sign."""
    trained = int(getattr(model, "history_stride", 1))
    if int(cfg.data.history_stride) != trained:
        raise ConfigError(
            f"ckpt_path={ckpt} was trained with data.history_stride={trained} but the data has "
            f"data.history_stride={cfg.data.history_stride}; add data.history_stride={trained}"
        )


_ABSENT = object()


def check_overrides_match_checkpoint(hparams: Any, cfg: DictConfig, ckpt: str) -> None:
    """ConfigError for a ``model.*`` / ``loss.*`` command-line override whose value is not the one the
    checkpoint was trained with: ``eval``, ``predict`` and ``bench`` run the checkpoint's model (and
    loss) as saved, so such an override would be silently ignored. Overrides that repeat the trained
    value (a train command's overrides copied over) pass. (``viz`` has no ``model`` config to override.)"""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return
    trained = {root: (hparams.get(root) or {}) for root in ("model", "loss")}
    for text in HydraConfig.get().overrides.task:
        key = text.lstrip("+~").partition("=")[0]
        root, dot, path = key.partition(".")
        if root not in trained or not dot:
            continue
        given = plain(OmegaConf.select(cfg, key, default=None))
        theirs: Any = trained[root]
        for part in path.split("."):
            theirs = theirs.get(part, _ABSENT) if isinstance(theirs, dict) else _ABSENT
        if theirs is _ABSENT or given != plain(theirs):
            was = "without it" if theirs is _ABSENT else f"with {key}={plain(theirs)}"
            raise ConfigError(f"{key}={given}: ckpt_path={ckpt} was trained {was}, and its model and loss are "
                              "used as saved; drop the override")
