"""The `pip` protocol's sample rule and perception range, on hand-computed cases.

The PIP appendix: evaluation only considers scene samples that contain enough future frames; agents
whose ground-truth future is incomplete because they move beyond the perception boundary count as "not
hit" in EPA; minADE, minFDE and MR are reported only for agents with complete futures.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipkit.data.classes import DET_CLASS_INDEX
from pipkit.errors import ConfigError, DataError
from pipkit.metrics.functional.motion import (
    N_DROPPED,
    N_GT,
    N_SAMPLES,
    batch_stats,
    motion_metrics,
    resolve_protocol,
)

T_F = 12
CAR = DET_CLASS_INDEX["car"]
PAPER_RANGE_M = (-51.2, 51.2, -51.2, 51.2)


def path(start_xy: tuple[float, float], step_xy: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``(T_F, 2)`` positions at steps 1..T_F from ``start_xy`` moving ``step_xy`` metres a step."""
    steps = np.arange(1, T_F + 1, dtype=np.float64)[:, None]
    return np.asarray(start_xy, dtype=np.float64) + steps * np.asarray(step_xy, dtype=np.float64)


def gt(agents: list[tuple[tuple[float, float], tuple[float, float]]], key_frames_after: int | None = None) -> dict:
    """Car GT agents, each ``(centre, step)`` with its future fully annotated."""
    target = {
        "centers": np.asarray([c for c, _ in agents], dtype=np.float64).reshape(-1, 2),
        "labels": np.full(len(agents), CAR),
        "trajs": np.stack([path(c, v) for c, v in agents]) if agents else np.zeros((0, T_F, 2)),
        "valid": np.ones((len(agents), T_F), dtype=bool),
    }
    if key_frames_after is not None:
        target["key_frames_after"] = key_frames_after
    return target


def pred(agents: list[tuple[tuple[float, float], tuple[float, float]]]) -> dict:
    """Car predictions with one mode each, ``(centre, step)``: a perfect one follows its GT exactly."""
    n = len(agents)
    return {
        "centers": np.asarray([c for c, _ in agents], dtype=np.float64).reshape(-1, 2),
        "scores": np.ones(n), "labels": np.full(n, CAR),
        "trajs": np.stack([path(c, v)[None] for c, v in agents]) if agents else np.zeros((0, 1, T_F, 2)),
        "mode_scores": np.ones((n, 1)),
    }


def pip(preds: list[dict], targets: list[dict], range_m=PAPER_RANGE_M) -> dict[str, float]:
    return motion_metrics(preds, targets, "pip", num_modes=1, num_future_steps=T_F, perception_range_m=range_m)


def test_a_sample_at_the_end_of_its_scene_is_dropped_whole() -> None:
    """Sample A (12 key frames after it) holds one car predicted exactly: a hit. Sample B (11 after it, the
    scene ends before the 6 s horizon) holds a car with no prediction and a far prediction: dropped whole, so
    EPA = (1 - 0) / 1 = 1.0; scored with them it would be (1 - 0.5 * 1) / 2 = 0.25. One scored, one dropped."""
    a = ([pred([((10.0, 0.0), (1.0, 0.0))])], [gt([((10.0, 0.0), (1.0, 0.0))], key_frames_after=T_F)])
    b = ([pred([((-30.0, 20.0), (0.0, 0.0))])], [gt([((5.0, 5.0), (0.0, 0.0))], key_frames_after=T_F - 1)])
    preds, targets = a[0] + b[0], a[1] + b[1]
    assert pip(preds, targets)["EPA"] == pytest.approx(1.0)
    stats = batch_stats(preds, targets, resolve_protocol("pip", 1, T_F))
    assert stats[0, N_SAMPLES] == 1 and stats[0, N_DROPPED] == 1 and stats[0, N_GT] == 1
    unruled = [{k: v for k, v in t.items() if k != "key_frames_after"} for t in targets]
    assert pip(preds, unruled)["EPA"] == pytest.approx(0.25)  # a target without the count is scored


@pytest.mark.parametrize("protocol", ["vip3d", "vad"])
def test_the_peers_protocols_keep_every_sample(protocol: str) -> None:
    """vip3d and vad reproduce their peers' code: a sample 1 key frame before its scene's end is scored."""
    stats = batch_stats([pred([((10.0, 0.0), (0.0, 0.0))])], [gt([((10.0, 0.0), (0.0, 0.0))], key_frames_after=1)],
                        resolve_protocol(protocol, 1, T_F))
    assert stats[0, N_SAMPLES] == 1 and stats[0, N_DROPPED] == 0 and stats[0, N_GT] == 1


def test_gt_and_predictions_just_inside_count_just_outside_do_not() -> None:
    """Range +-51.2 m, bounds included. A parked car at x = 51.2 m predicted exactly is counted and a hit; a
    parked car at x = 51.3 m without a prediction and a prediction at x = -60 m without a GT are outside:
    EPA = 1 / 1 = 1.0. Without the range: N_GT 2, one FP, EPA = (1 - 0.5) / 2 = 0.25."""
    preds = [pred([((51.2, 0.0), (0.0, 0.0)), ((-60.0, 0.0), (0.0, 0.0))])]
    targets = [gt([((51.2, 0.0), (0.0, 0.0)), ((51.3, 10.0), (0.0, 0.0))], key_frames_after=T_F)]
    inside = pip(preds, targets)
    assert inside["EPA"] == pytest.approx(1.0) and inside["minADE"] == pytest.approx(0.0)
    assert pip(preds, targets, range_m=None)["EPA"] == pytest.approx(0.25)


def test_an_agent_whose_future_leaves_the_range_stays_counted_and_is_not_hit() -> None:
    """A car at x = 45 m driving +1 m a step leaves the range at step 7 (x = 52 m): predicted exactly, it is
    matched (no FP) and counted in N_GT, but its future is incomplete: not hit, no minADE. A car at x = 30 m
    with the same speed stays inside and is a hit: EPA = (1 - 0) / 2 = 0.5, minADE / minFDE 0 over the one."""
    preds = [pred([((45.0, 0.0), (1.0, 0.0)), ((30.0, -20.0), (1.0, 0.0))])]
    targets = [gt([((45.0, 0.0), (1.0, 0.0)), ((30.0, -20.0), (1.0, 0.0))], key_frames_after=T_F)]
    scores = pip(preds, targets)
    assert scores["EPA"] == pytest.approx(0.5) and scores["MR"] == pytest.approx(0.0)
    assert scores["minADE"] == pytest.approx(0.0) and scores["minFDE"] == pytest.approx(0.0)
    alone = pip([pred([((45.0, 0.0), (1.0, 0.0))])], [gt([((45.0, 0.0), (1.0, 0.0))], key_frames_after=T_F)])
    assert alone["EPA"] == pytest.approx(0.0) and math.isnan(alone["minADE"])


@pytest.mark.parametrize(
    ("protocol", "range_m", "needle"),
    [
        ("vad", PAPER_RANGE_M, "protocol 'vad' reads no perception range"),
        ("pip", (-1.0, 1.0, 2.0), r"must be \[x_min, x_max, y_min, y_max\]"),
        ("pip", (5.0, -5.0, -5.0, 5.0), "min < max"),
        ("pip", (float("nan"), 1.0, -1.0, 1.0), "min < max"),
    ],
    ids=["vad-refuses", "three-values", "min-above-max", "nan"],
)
def test_a_bad_perception_range_is_one_error_naming_the_option(protocol: str, range_m, needle: str) -> None:
    with pytest.raises(ConfigError, match=r"metrics\.perception_range_m") as info:
        resolve_protocol(protocol, 1, T_F, perception_range_m=range_m)
    assert info.match(needle)


@pytest.mark.parametrize("value", [-1, 2.5, "12"], ids=["negative", "float", "str"])
def test_a_bad_key_frame_count_names_the_sample_and_field(value) -> None:
    target = gt([((0.0, 0.0), (0.0, 0.0))]) | {"key_frames_after": value}
    with pytest.raises(DataError, match=r'targets\[0\]\["key_frames_after"\]: expected an integer >= 0'):
        pip([pred([])], [target])


def test_the_module_scores_pip_over_the_model_bev_range_and_the_index_counts_frames(tiny_synth_root, tmp_path) -> None:
    """A PIPModule's `pip` metrics take the model's BEV range when `metrics.perception_range_m` is null, an
    explicit range when given, none for vad; each indexed sample's `key_frames_after` counts down to 0 at its
    scene's last key frame, and the evaluator hands it to the motion metrics."""
    from pipkit.commands.build import build_module
    from pipkit.config import compose
    from pipkit.data.index import IndexConfig, build_index, load_index

    cfg = compose("train", ["experiment=demo"])
    module = build_module(cfg)
    assert module.val_metrics.motion.protocol.perception_range_m == tuple(cfg.model.bev_encoder.bev_range_m)
    explicit = build_module(compose("train", ["experiment=demo", "metrics.perception_range_m=[-10,10,-5,5]"]))
    assert explicit.val_metrics.motion.protocol.perception_range_m == (-10.0, 10.0, -5.0, 5.0)
    vad = build_module(compose("train", ["experiment=demo", "metrics.protocol=vad"]))
    assert vad.val_metrics.motion.protocol.perception_range_m is None
    index = load_index(build_index(IndexConfig(root=str(tiny_synth_root)), tmp_path)[0])
    by_scene: dict[str, list[int]] = {}
    for rec in sorted(index.samples, key=lambda r: r["timestamp_us"]):
        by_scene.setdefault(rec["scene_name"], []).append(rec["key_frames_after"])
    for counts in by_scene.values():
        assert counts == list(range(len(counts) - 1, -1, -1))
