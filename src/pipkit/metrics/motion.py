"""End-to-end motion-prediction metrics (EPA, minADE, minFDE, MR) as a torchmetrics ``Metric``.

The arithmetic lives in :mod:`pipkit.metrics.functional.motion`; this module only keeps the
running totals.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torchmetrics import Metric

from pipkit.metrics.functional.motion import (
    N_DROPPED,
    N_SAMPLES,
    N_STATS,
    STAT_NAMES,
    MotionProtocol,
    batch_stats,
    finalize,
    resolve_protocol,
)


class MotionMetrics(Metric):
    """EPA, minADE, minFDE and MR of detections with multi-modal future trajectories.

    ::

        m = MotionMetrics(protocol="pip", num_modes=6, num_future_steps=12)
        m.update(preds, targets)   # lists, one dict per sample
        m.compute()                # {"EPA": ..., "minADE": ..., "minFDE": ..., "MR": ...}

    Per sample (torch tensors, numpy arrays or nested lists; metres, one frame)::

        preds[i]   = {"centers": (P, 2), "scores": (P,), "labels": (P,),
                      "trajs": (P, K, T_f, 2), "mode_scores": (P, K)}
        targets[i] = {"centers": (G, 2), "labels": (G,), "trajs": (G, T_f, 2), "valid": (G, T_f) bool,
                      "key_frames_after": int}   # optional; "pip"'s sample rule reads it

    ``trajs`` are absolute future positions (not offsets) in the frame of ``centers``; labels
    are :data:`pipkit.data.classes.DET_CLASSES` indices. Keys a protocol does not read may be
    left out (``"vip3d"`` reads neither labels nor scores; ``mode_scores`` enters none), but a
    key that is present must have the right shape. P = 0 and G = 0 are fine. A missing key or a
    wrong shape raises :class:`~pipkit.errors.DataError` naming the sample and field.

    Protocols (full rules, peer file and line references, quirks: the docstrings of
    :func:`~pipkit.metrics.functional.motion.pip_sample_stats`,
    :func:`~pipkit.metrics.functional.motion.vip3d_sample_stats` and
    :func:`~pipkit.metrics.functional.motion.vad_sample_stats`):

    - ``"pip"`` (default): the PIP paper's appendix. Only samples whose scene has at least T_f key
      frames after them; vehicles (car, truck, construction_vehicle, bus, trailer) inside the
      perception range; class-agnostic centre matching within 2 m; every such vehicle GT counts in
      N_GT, but only matched GT with a complete future inside the range can be hits and enter
      minADE / minFDE / MR; EPA = (hits - 0.5 FP) / N_GT, not clamped.
    - ``"vip3d"``: ViP3D's ``tools/prediction_eval.py``. All classes, class-agnostic matching,
      samples without GT skipped, N_GT = GT with a valid final step, EPA clamped at 0.
    - ``"vad"``: VAD's ``compute_motion_metric_vip3d`` + dataset ``evaluate``. Score > 0.6;
      matching among 7 dynamic classes; groups car (car, truck, bus, trailer) and pedestrian,
      keys ``EPA_car`` ... ``MR_pedestrian``, the plain keys being the car group's; GT counted
      only with a fully valid future; EPA not clamped; 6 future steps by default.

    Args:
        protocol: ``"pip"``, ``"vip3d"`` or ``"vad"``; another name raises ConfigError.
        num_modes: K, modes per prediction.
        num_future_steps: T_f; None: 12 (6 for ``"vad"``).
        match_threshold_m: centre distance within which a prediction may match a GT; None: 2.0.
        miss_threshold_m: minFDE above which a matched agent is a miss; None: 2.0.
        fp_penalty: weight of a false positive in EPA; None: 0.5.
        score_threshold: predictions with score <= it are dropped first; None: the protocol's
            (0.6 for ``"vad"``, none otherwise; ``-math.inf`` keeps all under ``"vad"``).
        perception_range_m: ``(x_min, x_max, y_min, y_max)`` of the ego frame that ``"pip"`` scores
            (metres; the model's BEV range); None: no range. Another protocol refuses one.
        kwargs: torchmetrics ``Metric`` options.

    State: one ``(n_groups, N_STATS)`` float64 tensor ``stats`` of counts and sums
    (:data:`~pipkit.metrics.functional.motion.STAT_NAMES`), reduced across DDP ranks by sum.
    Matching and per-agent errors are done per sample in :meth:`update`, so nothing per sample
    is kept or crosses ranks; ranks may hold any number of samples, none included. (float64
    state: Apple's MPS device, which has no float64, cannot hold this metric.)
    :meth:`compute` returns Python floats; a zero denominator gives NaN.
    """

    is_differentiable = False
    higher_is_better: bool | None = None
    full_state_update = False

    stats: torch.Tensor

    def __init__(
        self,
        protocol: str = "pip",
        num_modes: int = 6,
        num_future_steps: int | None = None,
        match_threshold_m: float | None = None,
        miss_threshold_m: float | None = None,
        fp_penalty: float | None = None,
        score_threshold: float | None = None,
        perception_range_m: Sequence[float] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.protocol: MotionProtocol = resolve_protocol(
            protocol, num_modes, num_future_steps, match_threshold_m, miss_threshold_m, fp_penalty, score_threshold,
            perception_range_m,
        )
        default = torch.zeros(len(self.protocol.groups), N_STATS, dtype=torch.float64)
        self.add_state("stats", default=default, dist_reduce_fx="sum")

    def update(self, preds: Sequence[dict[str, Any]], targets: Sequence[dict[str, Any]]) -> None:
        """Score ``preds[i]`` against ``targets[i]`` for every i and add to the totals."""
        total = batch_stats(preds, targets, self.protocol)
        self.stats += torch.from_numpy(total).to(self.stats.device)

    def compute(self) -> dict[str, float]:
        """``{"EPA", "minADE", "minFDE", "MR"}`` (+ ``_car`` / ``_pedestrian`` keys for ``"vad"``)."""
        return finalize(self.stats.detach().cpu().numpy(), self.protocol)

    def sample_counts(self) -> dict[str, int]:
        """``{"scored": n, "dropped": n}``: the samples scored, and those the protocol's sample rule left out
        (``"pip"``: fewer than T_f key frames after them in their scene), summed over the DDP ranks as
        :meth:`compute` sums them (every rank must call it)."""
        with self.sync_context(should_sync=self._to_sync, should_unsync=self._should_unsync):
            row = self.stats.detach().cpu().numpy()[0]
        return {"scored": int(row[N_SAMPLES]), "dropped": int(row[N_DROPPED])}

    def totals(self) -> dict[str, float]:
        """The summed counts and sums, named ``<stat>`` or ``<stat>_<group>`` (for logs and debugging)."""
        stats = self.stats.detach().cpu().numpy().astype(np.float64)
        out: dict[str, float] = {}
        for group, row in zip(self.protocol.groups, stats, strict=True):
            for name, value in zip(STAT_NAMES, row, strict=True):
                out[f"{name}_{group}" if group else name] = float(value)
        return out
