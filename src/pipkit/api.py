"""pipkit from Python: what the commands do, as functions for notebooks and other code (docs/api.md).

- :func:`compose`: a config of ``conf/`` with overrides, as on the command line;
- :func:`build_model`: the :class:`~pipkit.models.pip.PIP` of a config's ``model`` (random weights);
- :func:`build_data`: its data (no Lightning), set up: ``build_data(cfg).dataloader("val", shuffle=False)``
  yields :class:`~pipkit.data.types.Batch` es;
- :func:`load_checkpoint`: a ``pipkit train`` checkpoint's model with its post-processing options;
- :func:`predict`: a model on a Batch, post-processed into one
  :class:`~pipkit.models.postprocess.Predictions` per sample;
- :func:`score` / :func:`metrics_for`: those predictions scored by the metrics of ``pipkit eval``
  (motion under a protocol, detection and map AP).

Every function takes and returns the objects the commands use; nothing here writes a file.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from omegaconf import DictConfig

from pipkit.commands.checkpoint import LoadedCheckpoint, load_checkpoint_model
from pipkit.commands.common import container
from pipkit.config import compose
from pipkit.data.types import Batch
from pipkit.metrics.evaluator import StageMetrics
from pipkit.models.postprocess import Predictions, postprocess, postprocess_options

__all__ = ["LoadedCheckpoint", "build_data", "build_model", "compose", "load_checkpoint", "metrics_for", "predict",
           "score"]


def build_model(cfg: DictConfig) -> Any:
    """The :class:`~pipkit.models.pip.PIP` of ``cfg.model`` (a composed ``train`` config), in eval mode, its
    parts built through the registry (a bad option is a one-line error naming it)."""
    from pipkit.models.pip import PIP

    return PIP(**container(cfg.model)).eval()


def build_data(cfg: DictConfig) -> Any:
    """The :class:`~pipkit.data.source.PIPData` of ``cfg.data`` (caches under ``cfg.paths.cache_dir``), set up;
    ``.dataloader(split, shuffle)`` gives batches, ``.datasets[split][i]`` one sample."""
    from pipkit.commands.build import build_datamodule

    data = build_datamodule(cfg, lightning=False)
    data.setup()
    return data


def load_checkpoint(path: str) -> LoadedCheckpoint:
    """A ``pipkit train`` checkpoint: ``.model`` (eval mode, CPU), ``.postprocess`` (its post-processing
    options, :func:`predict`'s) and ``.hparams``. It is read with ``torch.load(weights_only=True)`` and
    pipkit's allow-list, so that a file from elsewhere cannot run code."""
    return load_checkpoint_model(str(path))


@torch.no_grad()
def predict(model: Any, batch: Batch, options: Mapping[str, Any] | None = None) -> list[Predictions]:
    """``model`` on ``batch`` without gradients, post-processed with ``options`` (``max_agents``,
    ``max_map_elements``, ``nms_radius_m``, ``nms_class_agnostic``, ``heading_from_velocity_mps``; missing keys: the defaults, checked):
    one Predictions per sample, in the current ego frame."""
    return postprocess(model(batch), batch.meta, **postprocess_options(container(options) or {}))


def metrics_for(model: Any, protocol: str = "pip", *, min_score: float = 0.3, cv_baseline: bool = True,
                score_threshold: float | None = None,
                perception_range_m: Sequence[float] | None = None) -> StageMetrics:
    """The metrics of ``pipkit eval`` for ``model``'s heads, to ``update(predictions, batch)`` batch by
    batch and ``compute()`` once. ``perception_range_m`` None: for a protocol that scores a range
    (``pip``), the model's BEV range, as ``pipkit eval`` does."""
    from pipkit.metrics.functional.motion import resolve_protocol

    if perception_range_m is None and resolve_protocol(protocol).rules.has_perception_range:
        perception_range_m = getattr(model.bev_encoder, "bev_range_m", None)
    return StageMetrics(
        protocol=protocol, num_modes=model.num_modes, num_future_steps=model.num_future_steps,
        with_det=model.det_head is not None, with_map=model.map_head is not None, with_motion=model.has_motion,
        cv_baseline=cv_baseline, min_score=min_score, score_threshold=score_threshold,
        perception_range_m=None if perception_range_m is None else tuple(float(v) for v in perception_range_m),
    )


def score(predictions: Sequence[Predictions], batch: Batch, model: Any, protocol: str = "pip",
          **options: Any) -> dict[str, float]:
    """``predictions`` of ``batch`` scored against its GT: one flat dict (``EPA``, ``minADE``, ``det_mAP``,
    ``map_mAP``, ..., the constant-velocity baseline as ``cv_<key>``). ``options``: :func:`metrics_for`'s."""
    metrics = metrics_for(model, protocol, **options)
    metrics.update(predictions, batch)
    return metrics.compute()
