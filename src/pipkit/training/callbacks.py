"""Lightning callbacks of pipkit."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import numpy as np

from pipkit.metrics.nuscenes_devkit import devkit_boxes

TABLE_COLUMNS = ("sample_token", "scene", "num_gt", "num_pred", "EPA", "minADE", "minFDE", "MR")


class DevkitResultsCollector(L.Callback):
    """Collects the test predictions as nuScenes devkit records, ``sample_token -> [box, ...]``.

    Reads what :meth:`pipkit.training.module.PIPModule.test_step` returns (the batch's
    :class:`~pipkit.models.postprocess.Predictions`); each prediction's ``meta`` must hold
    ``sample_token`` and ``global_from_ego``. One process only: under DDP each rank would hold
    its own share.
    """

    def __init__(self) -> None:
        self.results: dict[str, list[dict[str, Any]]] = {}

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        for pred in outputs or []:
            token = pred.meta["sample_token"]
            self.results[token] = devkit_boxes(
                token, pred.boxes.detach().cpu().numpy(), pred.scores.detach().cpu().numpy(),
                pred.labels.detach().cpu().numpy(), np.asarray(pred.meta["global_from_ego"]),
            )


class ValidationPictures(L.Callback):
    """Every validation epoch: BEV pictures of predictions against GT for a fixed set of val samples
    and a table of their per-sample metrics.

    The samples are those of the unshuffled val loader whose history frames are all real
    (``complete_history``; a scene's first key frames repeat a frame as history and leave a
    history-reading model without motion input: :mod:`pipkit.viz.selection`), every
    ``stride``-th of them from the first, up to ``num_samples``; where the epoch holds fewer, the
    first samples with padded history fill up.

    W&B gets the pictures as ``val/bev`` images and the table as ``val/samples``; TensorBoard gets the
    images; every run also writes them under ``<run dir>/val_pictures/step_<global step>/``. Needs the
    predictions :meth:`pipkit.training.module.PIPModule.validation_step` returns (metrics enabled).

    Args:
        num_samples: pictures per epoch.
        out_dir: where the PNGs go (the run directory).
        protocol: motion-metric protocol of the table's columns.
        score_threshold: predictions drawn and counted at or above it.
        complete_history: skip samples with padded history while others are there to draw.
        stride: draw every ``stride``-th eligible sample (>= 1), so the pictures spread over the val batches.
    """

    def __init__(self, num_samples: int = 4, out_dir: str | None = None, protocol: str = "pip",
                 score_threshold: float = 0.3, complete_history: bool = True, stride: int = 1) -> None:
        if num_samples < 0:
            raise ValueError(f"num_samples must be >= 0, got {num_samples}")
        if not (isinstance(stride, int) and stride >= 1):
            raise ValueError(f"stride must be an integer >= 1, got {stride}")
        self.num_samples, self.protocol, self.score_threshold = int(num_samples), protocol, float(score_threshold)
        self.complete_history, self.stride = bool(complete_history), stride
        self.out_dir = Path(out_dir) if out_dir else None
        self._chosen: list[tuple[str, np.ndarray, list[Any]]] = []
        self._fallback: list[tuple[str, np.ndarray, list[Any]]] = []
        self._eligible_seen = 0

    def on_validation_epoch_start(self, trainer, pl_module) -> None:
        self._chosen, self._fallback, self._eligible_seen = [], [], 0

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int,
                                dataloader_idx: int = 0) -> None:
        if trainer.sanity_checking or not outputs or len(self._chosen) >= self.num_samples:
            return
        from pipkit.data.types import batch_item

        for i, pred in enumerate(outputs):
            eligible = not self.complete_history or all(batch.meta[i].get("history_valid", [True]))
            if eligible:
                take, into = self._eligible_seen % self.stride == 0, self._chosen
                self._eligible_seen += 1
            else:
                take, into = True, self._fallback
            if take and len(into) < self.num_samples:
                into.append(self._picture(batch_item(batch.to("cpu"), i), _to_cpu(pred), i))
            if len(self._chosen) >= self.num_samples:
                return

    def _picture(self, sample, pred, i: int) -> tuple[str, np.ndarray, list[Any]]:
        """(sample token, BEV panel, table row) of one sample."""
        from pipkit.viz.pred import prediction_panel

        return (str(pred.meta.get("sample_token", i)),
                prediction_panel(sample, pred, score_threshold=self.score_threshold), self._row(sample, pred))

    def _row(self, sample, pred) -> list[Any]:
        from pipkit.metrics.functional.motion import motion_metrics

        keep = pred.scores >= self.score_threshold
        motion = {k: float("nan") for k in TABLE_COLUMNS[4:]}
        if pred.trajs is not None:
            horizon = pred.trajs.shape[2]
            motion = motion_metrics(
                [{"centers": pred.boxes[keep, :2], "scores": pred.scores[keep], "labels": pred.labels[keep],
                  "trajs": pred.trajs[keep], "mode_scores": pred.mode_scores[keep]}],
                [{"centers": sample.gt_boxes[:, :2], "labels": sample.gt_labels, "trajs": sample.gt_future,
                  "valid": sample.gt_future_valid}],
                protocol=self.protocol, num_modes=pred.trajs.shape[1], num_future_steps=horizon,
            )
        return [str(sample.meta.get("sample_token", "")), str(sample.meta.get("scene_name", "")),
                int(sample.gt_boxes.shape[0]), int(keep.sum())] + [float(motion[k]) for k in TABLE_COLUMNS[4:]]

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        pictures = (self._chosen + self._fallback)[: self.num_samples]
        if trainer.sanity_checking or not pictures or trainer.global_rank != 0:
            return
        step = int(trainer.global_step)
        panels = [(token, panel) for token, panel, _ in pictures]
        if self.out_dir is not None:
            from pipkit.viz.gt import write_png

            for i, (token, panel) in enumerate(panels):
                write_png(self.out_dir / "val_pictures" / f"step_{step:06d}" / f"{i:02d}_{token}.png", panel)
        for logger in trainer.loggers:
            _log_pictures(logger, panels, [row for _, _, row in pictures], step)


def _to_cpu(pred):
    import dataclasses

    import torch

    return dataclasses.replace(pred, **{f.name: getattr(pred, f.name).detach().cpu()
                                        for f in dataclasses.fields(pred)
                                        if isinstance(getattr(pred, f.name), torch.Tensor)})


def _log_pictures(logger, panels: list[tuple[str, np.ndarray]], rows: list[list[Any]], step: int) -> None:
    """Images (BGR panels -> RGB) and the table to the loggers that take them."""
    from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger

    images = [panel[..., ::-1].copy() for _, panel in panels]
    captions = [token for token, _ in panels]
    if isinstance(logger, WandbLogger):
        logger.log_image(key="val/bev", images=images, step=step, caption=captions)
        logger.log_table(key="val/samples", columns=list(TABLE_COLUMNS), data=rows, step=step)
    elif isinstance(logger, TensorBoardLogger):
        for i, image in enumerate(images):
            logger.experiment.add_image(f"val/bev/{i}", image, global_step=step, dataformats="HWC")


__all__ = ["DevkitResultsCollector", "ValidationPictures"]
