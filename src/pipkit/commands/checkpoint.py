"""Finding, checking and loading a checkpoint for a command, and the post-processing it runs with."""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from omegaconf import DictConfig

from pipkit.commands.common import container
from pipkit.errors import PipkitError


class LoadedCheckpoint(NamedTuple):
    """A PIPModule checkpoint read without Lightning's Trainer."""

    model: Any
    """The :class:`~pipkit.models.pip.PIP` with the checkpoint's weights, in eval mode, on the CPU."""
    postprocess: dict[str, Any]
    """Its post-processing options (:func:`pipkit.models.postprocess.postprocess_options`)."""
    hparams: dict[str, Any]
    """Its saved hyper-parameters: ``model``, ``loss``, ``optim``, ``postprocess``, ``metrics``."""


def postprocess_overrides(post_cfg: dict[str, Any], cfg: DictConfig) -> dict[str, Any]:
    """A checkpoint's postprocess options with the non-null ``cfg.postprocess`` values of a command that
    reads it (``eval``, ``predict``, ``viz``: null keeps the checkpoint's), checked."""
    from pipkit.models.postprocess import postprocess_options

    return postprocess_options(post_cfg, container(cfg.get("postprocess")))


def load_checkpoint_model(ckpt: str) -> LoadedCheckpoint:
    """The model (eval mode, CPU), post-processing options and hyper-parameters of a PIPModule checkpoint,
    without Lightning's Trainer; a file that is not a pipkit checkpoint is one line naming ``ckpt_path``."""
    from pipkit.models.pip import PIP
    from pipkit.training.checkpoints import read_checkpoint

    state, own = read_checkpoint(ckpt, "ckpt_path")
    hparams = state.get("hyper_parameters")
    if not isinstance(hparams, dict) or "model" not in hparams:
        raise PipkitError(f"ckpt_path={ckpt}: not a pipkit checkpoint (no model hyper-parameters)")
    from pipkit.models.backbones import weights_from_checkpoint

    with weights_from_checkpoint():  # the checkpoint's own weights, not the pretrained file its config names
        model = PIP(**dict(hparams["model"]))
    missing, unexpected = model.load_state_dict(own, strict=False)
    if missing:
        raise PipkitError(f"ckpt_path={ckpt}: the checkpoint lacks {len(missing)} model weights, e.g. {missing[0]}")
    from pipkit.models.postprocess import postprocess_options

    post_cfg = postprocess_options(hparams.get("postprocess"))
    return LoadedCheckpoint(model.eval(), post_cfg, hparams)



def load_module(module_cls, ckpt: str, **overrides: Any):
    """``module_cls.load_from_checkpoint`` on CPU with ``weights_only=True`` and pipkit's allow-list
    (:func:`~pipkit.training.checkpoints.safe_loading`), so that a file from elsewhere cannot run code; a
    file that is not a pipkit checkpoint, or holds a refused type, is one line."""
    from pipkit.models.backbones import weights_from_checkpoint
    from pipkit.training.checkpoints import CHECKPOINT_ERRORS, checkpoint_error, safe_loading

    try:
        with safe_loading("ckpt_path", ckpt), weights_from_checkpoint():
            return module_cls.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True, **overrides)
    except PipkitError:
        raise
    except CHECKPOINT_ERRORS as exc:
        raise PipkitError(f"ckpt_path={ckpt}: not a pipkit checkpoint ({checkpoint_error(exc)})") from None



def resolve_ckpt(ckpt_path: str | None, cfg: DictConfig) -> str | None:
    """The checkpoint file ``ckpt_path`` names, checked to read (:func:`check_readable`): ``last`` is this
    run's last.ckpt, else the newest last.ckpt under paths.log_dir/train."""
    from pipkit.training.checkpoints import check_readable  # no torch import: told before the heavy imports

    if not ckpt_path:
        return None
    if ckpt_path == "last":
        path = last_ckpt(cfg)
    else:
        path = Path(ckpt_path).expanduser()
        if not path.is_file():
            raise PipkitError(f"ckpt_path={ckpt_path}: no such checkpoint file")
    verb = "resume from it" if cfg.get("task_name") == "train" else "use it"
    check_readable(path, "ckpt_path", str(ckpt_path), verb)
    return str(path)


def last_ckpt(cfg: DictConfig) -> Path:
    """``ckpt_path=last``: this run's last.ckpt, else the newest last.ckpt under paths.log_dir/train."""
    here = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
    if here.is_file():
        return here
    found = sorted(Path(cfg.paths.log_dir).glob("train/*/checkpoints/last.ckpt"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise PipkitError(f"ckpt_path=last: no last.ckpt in {here.parent} nor under {cfg.paths.log_dir}/train/")
    print(f"resuming from {found[-1]}")
    return found[-1]

