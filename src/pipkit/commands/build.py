"""The parts a command builds from its composed config: the data module, the Lightning module, the trainer."""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig

from pipkit.commands.common import container
from pipkit.errors import ConfigError


def build_datamodule(cfg: DictConfig, lightning: bool = True):
    """The PIPDataModule described by ``cfg.data`` (caches under ``cfg.paths.cache_dir``);
    ``lightning=False``: the same pipeline as a plain :class:`~pipkit.data.source.PIPData`,
    which spares the tool commands Lightning's import."""
    if lightning:
        from pipkit.data.datamodule import PIPDataModule as cls
    else:
        from pipkit.data.source import PIPData as cls

    data = container(cfg.data)
    return cls(
        dataset=data["name"],
        root=data.get("root"),
        version=data["version"],
        num_history_frames=data["num_history_frames"],
        history_stride=data.get("history_stride", 1),
        num_future_steps=data["num_future_steps"],
        map_range_m=data["map_range_m"],
        map_num_points=data["map_num_points"],
        cache_dir=str(cfg.paths.cache_dir),
        image_size=data["image_size"],
        batch_size=data["batch_size"],
        num_workers=data["num_workers"],
        photometric_aug=data["photometric_aug"],
        bev_rotation=data.get("bev_rotation"),
        turned_sampling=data.get("turned_sampling"),
        lidar_depth=data.get("lidar_depth", False),
        synthetic=data.get("synthetic"),
        val_every_n=data.get("val_every_n", 1),
        seed=int(cfg.get("seed", 0)),
    )



def build_module(cfg: DictConfig):
    """The PIPModule of ``cfg.model`` / ``cfg.loss`` / ``cfg.optim``."""
    from pipkit.training.module import PIPModule

    return PIPModule(
        model=container(cfg.model),
        loss=container(cfg.loss),
        optim=container(cfg.get("optim")) or {},
        postprocess=container(cfg.get("postprocess")) or {},
        metrics=container(cfg.get("metrics")) or {},
    )


def build_trainer(cfg: DictConfig, **overrides: Any):
    """lightning.Trainer from ``cfg.trainer`` with the configured loggers and callbacks."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    kwargs: dict[str, Any] = {}
    if "logger" not in overrides:
        kwargs["logger"] = [instantiate(node) for node in (cfg.get("logger") or {}).values()] or False
    if "callbacks" not in overrides:
        kwargs["callbacks"] = [instantiate(node) for node in (cfg.get("callbacks") or {}).values()]
    try:
        trainer = instantiate(cfg.trainer, **kwargs, **overrides)
    except InstantiationException as exc:
        cause = exc.__cause__ or exc
        if not isinstance(cause, (MisconfigurationException, ValueError)):
            raise
        import torch

        t = cfg.trainer
        no_gpu = str(t.get("accelerator")) in ("gpu", "cuda") and not torch.cuda.is_available()
        hint = "; this machine has no GPU: use trainer=cpu, or trainer=ddp_sim for 2 CPU processes" if no_gpu else ""
        raise ConfigError(
            f"trainer (accelerator={t.get('accelerator')}, devices={t.get('devices')}, strategy="
            f"{_target_name(t.get('strategy'))}): {cause}{hint}"
        ) from None
    from pipkit.training.atomic_checkpoint import use_pipkit_checkpoint_io

    use_pipkit_checkpoint_io(trainer)  # atomic checkpoint writes, and a resume that cannot run code
    return trainer


def _target_name(node: Any) -> Any:
    """A strategy node's class name (``DDPStrategy``), or the node itself when it is a string."""
    target = node.get("_target_") if isinstance(node, DictConfig) else None
    return str(target).rsplit(".", 1)[-1] if target else node

