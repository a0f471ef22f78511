"""``pipkit eval ckpt_path=PATH``: score a split, write metrics.json and metrics.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from pipkit.commands.build import build_datamodule, build_trainer
from pipkit.commands.checkpoint import load_module, postprocess_overrides, resolve_ckpt
from pipkit.commands.common import container
from pipkit.commands.preflight import check_history_stride, check_overrides_match_checkpoint
from pipkit.errors import ConfigError
from pipkit.validation import check_bool


def evaluate(cfg: DictConfig) -> None:
    """``pipkit eval ckpt_path=PATH``: score a split; write metrics.json and metrics.md.

    Motion (the named protocol), in-loop detection and map AP come from the test-stage
    metrics, beside the constant-velocity baseline; with ``devkit=true`` the same predictions
    also go through the nuScenes devkit's DetectionEval (official mAP / NDS).

    The split is read scene by scene in time order (under DDP each rank gets whole scenes); with
    ``streaming`` (the default) each frame reuses the previous frame's BEV where the model can
    (:class:`~pipkit.training.streaming.StreamMemory`).
    """
    streaming = check_bool("streaming", cfg.get("streaming", True), error=ConfigError)
    ckpt = resolve_ckpt(cfg.ckpt_path, cfg)  # a bad path fails before the heavy imports
    postprocess_overrides({}, cfg)  # and so does a bad postprocess value
    from pipkit.metrics.nuscenes_devkit import devkit_split, run_detection_eval
    from pipkit.metrics.report import split_stage_metrics, write_report
    from pipkit.training.callbacks import DevkitResultsCollector
    from pipkit.training.module import PIPModule

    dm = build_datamodule(cfg)
    dm.setup("test")
    module = load_module(PIPModule, ckpt, metrics=container(cfg.metrics))
    module.post_cfg = postprocess_overrides(module.post_cfg, cfg)
    check_history_stride(module.model, cfg, ckpt)
    check_overrides_match_checkpoint(module.hparams, cfg, ckpt)
    module.streaming = streaming
    collector = DevkitResultsCollector()
    loader = dm.inference_dataloader(cfg.split, streaming)
    trainer = build_trainer(cfg, callbacks=[collector], use_distributed_sampler=False)  # keep the scene sampler
    logged = trainer.test(module, dataloaders=loader, verbose=False)[0]
    records = dm.index.split(cfg.split)
    memory = module.stream_memory
    report: dict[str, Any] = {
        "protocol": str(cfg.metrics.protocol), "split": str(cfg.split), "ckpt_path": str(ckpt),
        "num_samples": len(collector.results), **split_stage_metrics(logged),
        "streaming": {"enabled": streaming and module.model.can_stream, "streamed": memory.streamed,
                      "recomputed": memory.recomputed},
    }
    if cfg.devkit:
        report["devkit"] = _devkit_scores(cfg, dm, records, collector.results, devkit_split, run_detection_eval)
    json_path, md_path = write_report(report, cfg.paths.output_dir)
    print(md_path.read_text())
    if streaming and module.model.can_stream:
        print(f"inference: {memory.streamed} samples streamed, {memory.recomputed} recomputed over their window")
    else:
        reason = "streaming=false" if not streaming else "this model cannot stream"
        print(f"inference: every sample recomputed over its window ({reason})")
    print(f"metrics -> {json_path}")


def _devkit_scores(cfg: DictConfig, dm, records, results, devkit_split, run_detection_eval) -> dict | str:
    """The devkit's scores of ``results``, or a sentence saying why they were not computed."""
    if len(results) != len(records):
        return f"skipped: {len(results)} of {len(records)} samples were predicted (the devkit needs all)"
    scenes = sorted({r["scene_name"] for r in records})
    theirs, why = devkit_split(dm.index.root, dm.index.config["version"], str(cfg.split), scenes)
    if theirs is None:
        return f"skipped: {why}"
    return run_detection_eval(results, dm.index.root, dm.index.config["version"], theirs,
                              Path(cfg.paths.output_dir))

