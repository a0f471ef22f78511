"""Turned-road sampling: the road angle of a frame, the config's checks, the weighted sampler's draws
on one rank and on two real gloo ranks, and the DataModule's train loader drawing through it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DistributedSampler, RandomSampler

from helpers.ddp import on_two_gloo_ranks
from pipkit.data.classes import MAP_CLASS_INDEX
from pipkit.data.datamodule import PIPDataModule
from pipkit.data.sampling import TurnedSampling, WeightedDistributedSampler, road_off_axis_deg
from pipkit.errors import ConfigError

DIVIDER, BOUNDARY = MAP_CLASS_INDEX["divider"], MAP_CLASS_INDEX["boundary"]


def _line(deg: float, length_m: float, n: int = 3) -> np.ndarray:
    """``(n, 2)`` points of a straight line from the origin at ``deg`` to the x axis."""
    t = np.linspace(0.0, length_m, n)
    return np.stack([t * math.cos(math.radians(deg)), t * math.sin(math.radians(deg))], axis=1)


@pytest.mark.parametrize(
    ("lines", "labels", "expected_deg"),
    [
        pytest.param([(0.0, 10.0)], [DIVIDER], 0.0, id="along-x"),
        pytest.param([(90.0, 10.0)], [DIVIDER], 0.0, id="along-y"),
        pytest.param([(30.0, 10.0)], [DIVIDER], 30.0, id="30-deg"),
        pytest.param([(60.0, 10.0)], [DIVIDER], 30.0, id="60-deg-is-30-off-y"),
        pytest.param([(-150.0, 10.0)], [DIVIDER], 30.0, id="reversed-direction-same-angle"),
        pytest.param([(0.0, 1.0), (40.0, 3.0)], [DIVIDER, DIVIDER], 30.0, id="length-weighted-1m-0deg-3m-40deg"),
        pytest.param([(0.0, 10.0), (45.0, 10.0)], [DIVIDER, BOUNDARY], 0.0, id="boundary-ignored"),
    ],
)
def test_road_off_axis_deg_hand_cases(lines, labels, expected_deg: float) -> None:
    """The length-weighted mean angle of the dividers' segments to the nearest ego axis."""
    pts = np.stack([_line(deg, length) for deg, length in lines])
    assert road_off_axis_deg(pts, np.array(labels)) == pytest.approx(expected_deg, abs=1e-9)


@pytest.mark.parametrize(
    ("pts", "labels"),
    [
        pytest.param(np.zeros((0, 3, 2)), np.zeros(0, dtype=np.int64), id="no-element"),
        pytest.param(np.stack([_line(30.0, 10.0)]), np.array([BOUNDARY]), id="no-divider"),
        pytest.param(np.zeros((1, 3, 2)), np.array([DIVIDER]), id="zero-length-divider"),
    ],
)
def test_road_off_axis_deg_without_a_divider_is_nan(pts: np.ndarray, labels: np.ndarray) -> None:
    assert math.isnan(road_off_axis_deg(pts, labels))


@pytest.mark.parametrize(
    ("node", "field"),
    [
        pytest.param({"weight": 0.0}, "data.turned_sampling.weight", id="weight-zero"),
        pytest.param({"weight": -2.0}, "data.turned_sampling.weight", id="weight-negative"),
        pytest.param({"weight": float("inf")}, "data.turned_sampling.weight", id="weight-inf"),
        pytest.param({"weight": "4"}, "data.turned_sampling.weight", id="weight-string"),
        pytest.param({"weight": True}, "data.turned_sampling.weight", id="weight-bool"),
        pytest.param({"min_deg": 50.0}, "data.turned_sampling.min_deg", id="min-deg-past-45"),
        pytest.param({"min_deg": -1.0}, "data.turned_sampling.min_deg", id="min-deg-negative"),
        pytest.param({"min_deg": float("nan")}, "data.turned_sampling.min_deg", id="min-deg-nan"),
        pytest.param({"wieght": 4.0}, "unknown keys ['wieght']", id="unknown-key"),
        pytest.param(4.0, "data.turned_sampling must be a mapping", id="not-a-mapping"),
    ],
)
def test_turned_sampling_rejects_bad_fields(node, field: str) -> None:
    """A bad ``data.turned_sampling`` node is a ConfigError naming the field."""
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        TurnedSampling.from_config(node)


def test_turned_sampling_frame_weights() -> None:
    """weight where the road angle is >= min_deg, 1 below it and without a divider."""
    def record(deg: float | None) -> dict:
        if deg is None:
            return {"gt_map_pts": np.zeros((0, 3, 2)), "gt_map_labels": np.zeros(0, dtype=np.int64)}
        return {"gt_map_pts": _line(deg, 10.0)[None], "gt_map_labels": np.array([DIVIDER])}

    rule = TurnedSampling.from_config({"min_deg": 20.0, "weight": 5})
    weights = rule.frame_weights([record(0.0), record(21.0), record(35.0), record(19.0), record(None)])
    np.testing.assert_array_equal(weights, [1.0, 5.0, 5.0, 1.0, 1.0])
    assert rule.enabled and not TurnedSampling.from_config(None).enabled


def _draw(weights, epoch: int = 0, seed: int = 0, **kw) -> list[int]:
    sampler = WeightedDistributedSampler(range(len(weights)), weights, seed=seed, **kw)
    sampler.set_epoch(epoch)
    return list(sampler)


def test_sampler_draws_follow_the_weights() -> None:
    """Drawn in proportion to the weights, with replacement: a zero weight is never drawn, weight 3
    against 1 about three times as often; one epoch is len(weights) draws."""
    weights = np.array([3.0, 1.0, 0.0] + [1.0] * 997)
    counts = np.zeros(len(weights))
    for epoch in range(40):
        drawn = _draw(weights, epoch=epoch)
        assert len(drawn) == len(weights)
        np.add.at(counts, drawn, 1)
    assert counts[2] == 0
    expected = 40 * len(weights) * weights / weights.sum()  # 119.9 draws of item 0, 40.0 of item 1
    assert counts[0] == pytest.approx(expected[0], rel=0.3) and counts[1] == pytest.approx(expected[1], rel=0.5)
    assert counts[3:].sum() == pytest.approx(expected[3:].sum(), rel=0.02)


def test_sampler_is_seeded_by_seed_and_epoch() -> None:
    weights = np.ones(50)
    assert _draw(weights, epoch=1) == _draw(weights, epoch=1)
    assert _draw(weights, epoch=1) != _draw(weights, epoch=2)
    assert _draw(weights, epoch=1, seed=0) != _draw(weights, epoch=1, seed=1)


def test_sampler_ranks_split_one_draw() -> None:
    """The ranks' shares interleave to the one draw of the whole epoch (11 items on 2 ranks: 12 draws,
    6 each); every rank draws the same total."""
    weights = np.arange(1.0, 12.0)
    shares = [_draw(weights, epoch=3, num_replicas=2, rank=r) for r in (0, 1)]
    assert [len(s) for s in shares] == [6, 6]
    gen = torch.Generator()
    gen.manual_seed(3)
    whole = torch.multinomial(torch.as_tensor(weights), 12, replacement=True, generator=gen).tolist()
    assert shares[0] == whole[0::2] and shares[1] == whole[1::2]


def test_sampler_rejects_bad_weights() -> None:
    with pytest.raises(ValueError, match="3 items"):
        WeightedDistributedSampler(range(3), [1.0, 1.0])
    with pytest.raises(ValueError, match="not all zero"):
        WeightedDistributedSampler(range(2), [0.0, 0.0])
    with pytest.raises(ValueError, match="non-negative"):
        WeightedDistributedSampler(range(2), [1.0, -1.0])


def _drawn_on_rank(rank: int) -> dict:
    sampler = WeightedDistributedSampler(range(11), np.arange(1.0, 12.0), seed=5)  # world from the group
    sampler.set_epoch(2)
    return {"replicas": sampler.num_replicas, "rank": sampler.rank, "drawn": list(sampler)}


def test_sampler_reads_the_process_group_on_two_gloo_ranks() -> None:
    """Built under a real 2-process gloo group without num_replicas / rank, each rank takes its own
    slice of the same draw: what one process computes for ranks 0 and 1 of a world of 2. It is a
    DistributedSampler, which is Lightning's test for leaving a loader's sampler in place under DDP."""
    for rank, got in enumerate(on_two_gloo_ranks(_drawn_on_rank)):
        assert (got["replicas"], got["rank"]) == (2, rank)
        assert got["drawn"] == _draw(np.arange(1.0, 12.0), epoch=2, seed=5, num_replicas=2, rank=rank)
    assert isinstance(WeightedDistributedSampler(range(2), [1.0, 1.0]), DistributedSampler)


def test_datamodule_train_loader_draws_through_the_sampler(tiny_synth_root, tmp_path: Path) -> None:
    """turned_sampling on: the train loader's sampler weighs the index's frames by their road angle and
    the batches hold the drawn frames in order; off: the usual RandomSampler."""
    args = dict(root=str(tiny_synth_root), cache_dir=str(tmp_path), image_size=(64, 112), batch_size=2,
                num_workers=0, seed=7)
    dm = PIPDataModule(**args, turned_sampling={"min_deg": 0.0, "weight": 3.0})
    dm.setup("fit")
    loader = dm.train_dataloader()
    records = dm.index.split("train")
    assert isinstance(loader.sampler, WeightedDistributedSampler) and loader.sampler.seed == 7
    with_divider = [not math.isnan(road_off_axis_deg(r["gt_map_pts"], r["gt_map_labels"])) for r in records]
    np.testing.assert_array_equal(loader.sampler.weights.numpy(), np.where(with_divider, 3.0, 1.0))
    drawn = list(loader.sampler)
    batch = next(iter(loader))
    assert [m["sample_token"] for m in batch.meta] == [records[i]["sample_token"] for i in drawn[:2]]
    off = PIPDataModule(**args)
    off.setup("fit")
    assert isinstance(off.train_dataloader().sampler, RandomSampler)
