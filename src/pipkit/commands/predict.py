"""``pipkit predict ckpt_path=PATH``: a split's per-sample predictions as a pickle."""

from __future__ import annotations

from omegaconf import DictConfig

from pipkit.commands.build import build_datamodule, build_trainer
from pipkit.commands.checkpoint import load_module, postprocess_overrides, resolve_ckpt
from pipkit.commands.preflight import (
    check_history_stride,
    check_output_path,
    check_overrides_match_checkpoint,
)
from pipkit.errors import ConfigError
from pipkit.validation import check_bool


def predict(cfg: DictConfig) -> None:
    """``pipkit predict ckpt_path=PATH``: per-sample predictions of a split as a pickle, in scene and time
    order; with ``streaming`` (the default) each frame reuses the previous frame's BEV where the model can."""
    import pickle

    streaming = check_bool("streaming", cfg.get("streaming", True), error=ConfigError)
    ckpt = resolve_ckpt(cfg.ckpt_path, cfg)  # a bad path fails before the heavy imports
    postprocess_overrides({}, cfg)  # and so does a bad postprocess value
    out = check_output_path(cfg.out, "out")  # and an out that cannot be written
    from pipkit.training.module import PIPModule

    dm = build_datamodule(cfg)
    dm.setup("predict")
    module = load_module(PIPModule, ckpt)
    module.post_cfg = postprocess_overrides(module.post_cfg, cfg)
    check_history_stride(module.model, cfg, ckpt)
    check_overrides_match_checkpoint(module.hparams, cfg, ckpt)
    module.streaming = streaming
    loader = dm.inference_dataloader(cfg.split, streaming)  # an unknown split is named before Lightning speaks
    trainer = build_trainer(cfg, logger=False, callbacks=[], use_distributed_sampler=False)  # keep the scene sampler
    preds = [p.to_numpy() for batch in trainer.predict(module, dataloaders=loader) for p in batch]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(preds, fh)
    tmp.replace(out)
    print(f"{len(preds)} predictions -> {out}")

