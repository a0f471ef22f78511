"""``pipkit train``: the options checked before any work, the fit, the run's summary and pictures."""

from __future__ import annotations

import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from pipkit.commands.build import build_datamodule, build_module, build_trainer
from pipkit.commands.checkpoint import resolve_ckpt
from pipkit.commands.common import container, original_cwd, task_overrides, write_json_atomic
from pipkit.errors import ConfigError, PipkitError
from pipkit.validation import check_choice, check_nonnegative_int


def train(cfg: DictConfig) -> None:
    """``pipkit train``: fit, then (predict_after_fit) predict the val split and draw it.

    Rank 0 writes ``summary.json`` (the final logged metrics, the variant label and the
    job's overrides) into the run directory, which ``pipkit report`` collects.
    """
    from pipkit.training.launch import isolated_job, single_job_relaunch

    single_job_relaunch("train")
    with isolated_job():
        _fit(cfg)


def _fit(cfg: DictConfig) -> None:
    # The options a user mistypes most are checked before any data is read and before Lightning's
    # import (15 s on a slow 2-core machine): the data options by the same class without Lightning.
    init_modules = _init_from_options(cfg)
    _check_picture_options(cfg)
    _check_depth_options(cfg)
    from pipkit.models.backbones import check_backbone_weights

    check_backbone_weights(cfg.model.get("backbone"))  # the pretrained file there, nothing random frozen
    build_datamodule(cfg, lightning=False)

    import lightning as L

    from pipkit.training.launch import close_loggers
    from pipkit.training.loggers import log_run_info, remember_run_id

    dm = build_datamodule(cfg)  # it draws nothing: the seed's log line comes after it
    ckpt = resolve_ckpt(cfg.ckpt_path, cfg)
    with open_dict(cfg):
        cfg.ckpt_path = ckpt  # the loggers see the resolved path (W&B resumes that run)
    # Before the seed, so that trainer settings Lightning refuses are the only line printed; the seed
    # resets every generator after it, so the model's initialization does not depend on this order.
    trainer = build_trainer(cfg)
    L.seed_everything(int(cfg.seed), workers=True)
    module = build_module(cfg)
    started = None
    if cfg.get("init_from"):
        from pipkit.training.warm_start import warm_start

        started = warm_start(module.model, str(cfg.init_from), init_modules)
    if started is not None and trainer.global_rank == 0:
        print(started.summary(str(cfg.init_from)))
    failed = True
    start = time.perf_counter()
    try:
        if trainer.global_rank == 0:
            log_run_info(trainer.loggers, container(cfg), original_cwd())
            remember_run_id(trainer.loggers, cfg.paths.output_dir)
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
        failed = False
        wall_s = time.perf_counter() - start
        if trainer.global_rank != 0:
            return
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}  # predict() clears them
        out_dir = Path(cfg.paths.output_dir)
        _write_summary(cfg, trainer, metrics, wall_s, out_dir)
        pictures: list[Path] = []
        if cfg.predict_after_fit:
            pictures = predict_and_draw(trainer, module, dm, out_dir, int(cfg.num_pictures), str(cfg.picture_samples))
        _train_summary(trainer, metrics, wall_s, out_dir, pictures)
    finally:
        close_loggers(trainer.loggers, exit_code=1 if failed else 0)


def _init_from_options(cfg: DictConfig) -> list[str] | None:
    """Check ``init_from`` / ``init_modules`` before any work; the model parts to copy (None: all)."""
    source, modules = cfg.get("init_from"), cfg.get("init_modules")
    if not source:
        if modules is not None:
            raise ConfigError("init_modules needs init_from=CKPT (the run whose weights those parts start from)")
        return None
    if cfg.get("ckpt_path"):
        raise ConfigError("init_from and ckpt_path exclude each other: ckpt_path resumes a run (its optimizer "
                          "and step count too), init_from starts a new one from a run's model weights")
    if not Path(str(source)).expanduser().is_file():
        raise PipkitError(f"init_from={source}: no such checkpoint file")
    if isinstance(modules, str):
        return [modules]
    if modules is not None and not (OmegaConf.is_list(modules) and all(isinstance(m, str) for m in modules)):
        raise ConfigError(f"init_modules must be a list of model parts, e.g. [backbone,bev_encoder], got {modules}")
    return None if modules is None else list(modules)


def _check_picture_options(cfg: DictConfig) -> None:
    """``num_pictures`` and ``picture_samples`` checked before training, not after it."""
    from pipkit.viz.selection import PICTURE_SAMPLES

    if not cfg.predict_after_fit:
        return
    check_choice("picture_samples", cfg.picture_samples, PICTURE_SAMPLES, error=ConfigError)
    check_nonnegative_int("num_pictures", cfg.num_pictures, error=ConfigError)


def _check_depth_options(cfg: DictConfig) -> None:
    """A weighted ``bev_depth`` needs the batches' LIDAR_TOP points and an encoder that predicts depth: refused
    before any work without them (the encoder is built alone to ask it)."""
    weight = (cfg.get("loss") or {}).get("weights", {}).get("bev_depth", 0.0)
    try:
        weighted = float(weight or 0.0) > 0
    except (TypeError, ValueError):
        return  # not a number: the loss names it when it is built
    if not weighted:
        return
    if cfg.data.get("lidar_depth") is not True:
        raise ConfigError(f"loss.weights.bev_depth={weight} needs data.lidar_depth=true (the LIDAR_TOP points "
                          "it trains the depth on)")
    from pipkit import registry
    from pipkit.losses.multitask import depth_bins

    depth_bins(registry.build("bev_encoder", container(cfg.model.bev_encoder)), weighted=True)


def _write_summary(cfg: DictConfig, trainer, metrics: dict[str, float], wall_s: float, out_dir: Path) -> None:
    summary = {"variant": cfg.get("variant"), "overrides": task_overrides(), "steps": int(trainer.global_step),
               "wall_s": round(wall_s, 1), "metrics": metrics}
    write_json_atomic(out_dir / "summary.json", summary)


def predict_and_draw(trainer, module, dm, out_dir: Path, num_pictures: int, rule: str = "spread") -> list[Path]:
    """Predict ``num_pictures`` val samples picked by ``rule`` (:mod:`pipkit.viz.selection`), save the
    predictions and draw them; each picture's name holds its index in the split and its sample token."""
    import pickle

    from torch.utils.data import DataLoader, Subset

    from pipkit.data.types import collate_samples
    from pipkit.viz.gt import write_png
    from pipkit.viz.pred import prediction_panel
    from pipkit.viz.selection import picture_samples

    dm.setup("predict")
    dataset = dm.datasets[dm.val_split]
    indices = picture_samples(rule, dataset.complete_history(), num_pictures)
    if not indices:
        return []
    loader = DataLoader(Subset(dataset, indices), batch_size=dm.batch_size, shuffle=False, collate_fn=collate_samples)
    trainer.limit_predict_batches = 1.0  # all of the subset: `pipkit predict` writes a whole split
    batches = trainer.predict(module, dataloaders=loader)
    preds = [p for batch in batches for p in batch]
    with open(out_dir / "predictions.pkl", "wb") as fh:
        pickle.dump([p.to_numpy() for p in preds], fh)
    paths = []
    for i, pred in zip(indices, preds, strict=True):
        panel = prediction_panel(dataset[i], pred)
        paths.append(write_png(out_dir / "pictures" / f"val_{i:03d}_{pred.meta['sample_token']}.png", panel))
    return paths


def _train_summary(trainer, metrics: dict[str, float], wall_s: float, out_dir: Path, pictures: list[Path]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="pipkit train")
    table.add_column("what")
    table.add_column("value", justify="right")
    for key, value in sorted(metrics.items()):
        if key.endswith("_epoch") or key.startswith("val/"):
            table.add_row(key, f"{value:.4f}")
    table.add_row("steps", str(trainer.global_step))
    table.add_row("wall time (s)", f"{wall_s:.0f}")
    ckpt_cb = trainer.checkpoint_callback
    if ckpt_cb is not None:
        table.add_row("last checkpoint", str(ckpt_cb.last_model_path or "-"))
    table.add_row("run directory", str(out_dir))
    if pictures:
        table.add_row("pictures", str(pictures[0].parent))
    Console(width=140).print(table)

