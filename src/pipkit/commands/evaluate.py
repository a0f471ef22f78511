"""``pipkit eval ckpt_path=PATH``: score a split, write metrics.json and metrics.md."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from pipkit.commands.build import build_datamodule, build_trainer
from pipkit.commands.checkpoint import load_module, postprocess_overrides, resolve_ckpt
from pipkit.commands.common import container
from pipkit.commands.preflight import check_history_stride, check_overrides_match_checkpoint


def evaluate(cfg: DictConfig) -> None:
    """``pipkit eval ckpt_path=PATH``: score a split; write metrics.json and metrics.md.

    Motion (the named protocol), in-loop detection and map AP come from the test-stage
    metrics, beside the constant-velocity baseline; with ``devkit=true`` the same predictions
    also go through the nuScenes devkit's DetectionEval (official mAP / NDS).
    """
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
    collector = DevkitResultsCollector()
    trainer = build_trainer(cfg, callbacks=[collector])
    logged = trainer.test(module, dataloaders=dm.dataloader(cfg.split, shuffle=False), verbose=False)[0]
    records = dm.index.split(cfg.split)
    report: dict[str, Any] = {
        "protocol": str(cfg.metrics.protocol), "split": str(cfg.split), "ckpt_path": str(ckpt),
        "num_samples": len(collector.results), **split_stage_metrics(logged),
    }
    if cfg.devkit:
        report["devkit"] = _devkit_scores(cfg, dm, records, collector.results, devkit_split, run_detection_eval)
    json_path, md_path = write_report(report, cfg.paths.output_dir)
    print(md_path.read_text())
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

