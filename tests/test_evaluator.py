"""StageMetrics: the model's predictions and the constant-velocity baseline scored from a batch's GT."""

from __future__ import annotations

import math

import pytest
import torch

from pipkit.data.types import Batch
from pipkit.metrics.evaluator import StageMetrics, constant_velocity_trajs
from pipkit.models.postprocess import Predictions

T_F, K = 4, 2


def test_constant_velocity_steps_every_half_second() -> None:
    """A box at (1, 2) moving (2, -1) m/s: step t is at (1, 2) + (2, -1) * 0.5 * (t + 1)."""
    box = torch.tensor([[1.0, 2.0, 0.0, 2.0, 4.0, 1.5, 0.0, 2.0, -1.0]])
    traj = constant_velocity_trajs(box, 3)
    assert traj.shape == (1, 1, 3, 2)
    assert torch.allclose(traj[0, 0], torch.tensor([[2.0, 1.5], [3.0, 1.0], [4.0, 0.5]]))


def _batch_and_preds() -> tuple[Batch, list[Predictions]]:
    """Two cars: car 0 moves at a constant 2 m/s along x; car 1 accelerates (1 m/s, then +1 m/s per step).

    The model predicts both exactly (mode 1 right, mode 0 off by 10 m); a third, low-score prediction
    far away is cut by min_score. Boxes carry car 1's current velocity 1 m/s.
    """
    gt_boxes = torch.tensor([[0.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 2.0, 0.0],
                             [0.0, 10.0, 0.0, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0]])
    steps = torch.arange(1, T_F + 1, dtype=torch.float32)
    fut0 = torch.stack([steps * 1.0, torch.zeros(T_F)], -1)  # 2 m/s * 0.5 s per step
    fut1 = torch.stack([0.5 * steps + 0.25 * steps * (steps - 1), torch.full((T_F,), 10.0)], -1)
    gt_future = torch.stack([fut0, fut1])
    batch = Batch(
        imgs=torch.zeros(1, 1, 1, 3, 2, 2), img_from_ego=torch.zeros(1, 1, 1, 4, 4), ego_from_past=torch.zeros(1, 1, 4, 4),
        gt_boxes=[gt_boxes], gt_labels=[torch.tensor([0, 0])], gt_future=[gt_future],
        gt_future_valid=[torch.ones(2, T_F, dtype=torch.bool)],
        gt_map_pts=[torch.tensor([[[0.0, -3.0], [10.0, -3.0]]])], gt_map_labels=[torch.tensor([0])], meta=[{}],
    )
    far = torch.tensor([[40.0, 40.0, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]])
    boxes = torch.cat([gt_boxes, far])
    trajs = torch.stack([gt_future + 10.0, gt_future], dim=1)  # (2, K, T, 2): mode 1 is exact
    trajs = torch.cat([trajs, torch.zeros(1, K, T_F, 2)])
    pred = Predictions(
        boxes=boxes, scores=torch.tensor([0.9, 0.8, 0.1]), labels=torch.tensor([0, 0, 0]), trajs=trajs,
        mode_scores=torch.full((3, K), 0.5), map_pts=torch.tensor([[[0.0, -3.0], [10.0, -3.0]]]),
        map_scores=torch.tensor([0.9]), map_labels=torch.tensor([0]), query_index=torch.arange(3),
    )
    return batch, [pred]


def test_model_and_baseline_from_one_batch() -> None:
    """The model is exact (EPA 1, minADE 0); the baseline is exact for car 0 and, for car 1, off by
    0.25 * t * (t - 1) m at step t (t = 1..4: 0, 0.5, 1.5, 3): minADE = (0 + 5/4) / 2, minFDE = 3 / 2,
    MR = 1/2 (car 1 misses at 3 m > 2 m), EPA = 1/2. The low-score far box is not a false positive."""
    metrics = StageMetrics(protocol="pip", num_modes=K, num_future_steps=T_F)
    batch, preds = _batch_and_preds()
    metrics.update(preds, batch)
    out = metrics.compute()
    assert out["EPA"] == pytest.approx(1.0) and out["minADE"] == pytest.approx(0.0, abs=1e-6)
    assert out["minFDE"] == pytest.approx(0.0, abs=1e-6) and out["MR"] == 0.0
    assert out["cv_minADE"] == pytest.approx((0.0 + 5.0 / 4.0) / 2.0)
    assert out["cv_minFDE"] == pytest.approx(1.5) and out["cv_MR"] == pytest.approx(0.5)
    assert out["cv_EPA"] == pytest.approx(0.5)
    assert out["map_AP_divider"] == pytest.approx(1.0)  # the absent classes count 0 in map_mAP (MapTR)
    assert 0.0 <= out["det_mAP"] <= 1.0
    metrics.reset()
    assert math.isnan(metrics.compute()["EPA"])


def test_a_missing_head_leaves_its_metrics_out() -> None:
    """Without a map head there are no map keys; without a motion head no model motion keys (the baseline stays)."""
    metrics = StageMetrics(num_modes=K, num_future_steps=T_F, with_map=False, with_motion=False)
    batch, preds = _batch_and_preds()
    metrics.update(preds, batch)
    out = metrics.compute()
    assert not any(k.startswith("map_") for k in out) and "EPA" not in out
    assert "cv_EPA" in out and "det_mAP" in out


def test_vad_scores_its_own_3_s_horizon() -> None:
    """Under vad the horizon is 6 steps of the model's 12: a prediction exact for 3 s and 10 m off after
    scores minFDE 0; with the pip protocol (12 steps) the same prediction misses."""
    gt_future = torch.stack([torch.arange(1, 13, dtype=torch.float32), torch.zeros(12)], -1)[None]
    pred_traj = gt_future.clone()
    pred_traj[:, 6:, 1] += 10.0
    box = torch.tensor([[0.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 2.0, 0.0]])
    batch = Batch(
        imgs=torch.zeros(1, 1, 1, 3, 2, 2), img_from_ego=torch.zeros(1, 1, 1, 4, 4), ego_from_past=torch.zeros(1, 1, 4, 4),
        gt_boxes=[box], gt_labels=[torch.tensor([0])], gt_future=[gt_future],
        gt_future_valid=[torch.ones(1, 12, dtype=torch.bool)], gt_map_pts=[torch.zeros(0, 2, 2)],
        gt_map_labels=[torch.zeros(0, dtype=torch.long)], meta=[{}],
    )
    pred = Predictions(boxes=box, scores=torch.tensor([0.9]), labels=torch.tensor([0]), trajs=pred_traj[:, None],
                       mode_scores=torch.ones(1, 1), map_pts=torch.zeros(0, 2, 2), map_scores=torch.zeros(0),
                       map_labels=torch.zeros(0, dtype=torch.long), query_index=torch.arange(1))
    results = {}
    for protocol in ("vad", "pip"):
        m = StageMetrics(protocol=protocol, num_modes=1, num_future_steps=12, with_map=False)
        m.update([pred], batch)
        results[protocol] = m.compute()
    assert results["vad"]["minFDE"] == pytest.approx(0.0, abs=1e-6) and results["vad"]["EPA"] == pytest.approx(1.0)
    assert results["pip"]["minFDE"] == pytest.approx(10.0) and results["pip"]["MR"] == 1.0


@pytest.mark.parametrize("bad", [2, -0.1, "high", True], ids=["over-1", "negative", "str", "bool"])
def test_a_min_score_outside_0_1_is_named(bad) -> None:
    """metrics.min_score is a detection score: outside [0, 1] it would keep every box or none, so it is refused
    with a ConfigError naming it; 0 and 1 themselves are allowed."""
    from pipkit.errors import ConfigError

    for ok in (0, 1.0):
        assert StageMetrics(num_modes=K, num_future_steps=T_F, min_score=ok).min_score == float(ok)
    with pytest.raises(ConfigError, match=r"metrics\.min_score must be a score in \[0, 1\], got"):
        StageMetrics(num_modes=K, num_future_steps=T_F, min_score=bad)
