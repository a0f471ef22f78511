"""The inference sampler under DDP: two real gloo processes each stream whole scenes from their first frame,
and together cover the split once."""

from __future__ import annotations

import torch
import torch.distributed as dist

from helpers.ddp import on_two_gloo_ranks
from pipkit.data.sampling import SceneSampler
from pipkit.training.streaming import StreamMemory

SCENES = {"s0": 7, "s1": 2, "s2": 5, "s3": 3}
"""Key frames per scene: uneven, so the ranks' sample counts differ (9 and 8)."""


def records() -> list[dict]:
    """A split's records, the scenes interleaved and each scene's frames out of time order."""
    out = []
    for k in range(max(SCENES.values()) - 1, -1, -1):
        for scene, n in SCENES.items():
            if k < n:
                tokens = [f"{scene}-{max(k - 1, 0)}", f"{scene}-{k}"]
                out.append({"scene_name": scene, "timestamp_us": 500_000 * k, "sample_token": f"{scene}-{k}",
                            "frame_tokens": tokens, "history_valid": [k > 0, True]})
    return out


def _rank_walk(rank: int) -> dict:
    """This rank's sampler order and how a StreamMemory fares along it; the all-reduced sample count."""
    recs = records()
    sampler = SceneSampler([r["scene_name"] for r in recs], [r["timestamp_us"] for r in recs])
    memory = StreamMemory(capacity_per_sample=1)
    order, streamed = list(sampler), []
    for i in order:
        meta = recs[i]
        streamed.append(memory.previous([meta]) is not None)
        memory.store([meta], _state(i), streamed=streamed[-1])
    total = torch.tensor([len(order)])
    dist.all_reduce(total)  # what a torchmetrics sum state does with the ranks' uneven counts
    return {"world": sampler.num_replicas, "order": order, "streamed": streamed, "total": int(total)}


def _state(i: int):
    from pipkit.models.output import BEVStream

    return BEVStream(torch.full((1, 2, 1, 1), float(i)))


def test_each_rank_streams_whole_scenes_and_the_ranks_cover_the_split_once() -> None:
    """Each rank's first sample of a scene is the scene's first frame and the rest of that scene follows in
    time order, so only scene starts recompute; the ranks' indices are disjoint and cover every record."""
    recs = records()
    results = on_two_gloo_ranks(_rank_walk)
    assert [r["world"] for r in results] == [2, 2]
    orders = [r["order"] for r in results]
    assert sorted(orders[0] + orders[1]) == list(range(len(recs)))
    assert [len(o) for o in orders] == [9, 8] and [r["total"] for r in results] == [17, 17]
    for result in results:
        scenes = [recs[i]["scene_name"] for i in result["order"]]
        stamps = [recs[i]["timestamp_us"] for i in result["order"]]
        for scene in set(scenes):
            at = [j for j, s in enumerate(scenes) if s == scene]
            assert at == list(range(at[0], at[0] + SCENES[scene]))  # whole and contiguous
            assert [stamps[j] for j in at] == sorted(stamps[j] for j in at)
            assert [result["streamed"][j] for j in at] == [False] + [True] * (SCENES[scene] - 1)
