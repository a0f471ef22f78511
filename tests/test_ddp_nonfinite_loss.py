"""A non-finite loss under DDP: two real gloo processes stop at the same step, whichever rank holds the NaN."""

from __future__ import annotations

import math

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from helpers.ddp import free_port
from pipkit.training.module import NonFiniteLossError, check_finite_losses


def _losses(bad: float | None) -> dict[str, torch.Tensor]:
    mot = torch.tensor(bad if bad is not None else 0.7)
    return {"loss/det_cls": torch.tensor(1.5), "loss/mot_reg": mot, "loss/total": 1.5 + mot}


def _worker(rank: int, port: int, queue) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        # step 6: finite on both ranks (a large one on rank 0); step 7: rank 1's motion loss is NaN
        terms = {6: [1e30, 0.0], 7: [None, math.nan]}
        outcomes = []
        for step, per_rank in terms.items():
            try:
                check_finite_losses(_losses(per_rank[rank]), step, lambda: "and no checkpoint had been written yet")
                outcomes.append("ok")
            except NonFiniteLossError as exc:
                outcomes.append(str(exc))
        queue.put((rank, outcomes))
    finally:
        dist.destroy_process_group()


def test_a_nan_on_one_rank_stops_both_at_the_same_step() -> None:
    """At step 6 every term on both ranks is finite and both go on; at step 7 rank 1's motion loss is NaN
    and rank 0's losses are finite: rank 1 names the term, rank 0 says another process had it, both at step
    7. Without the all-reduce rank 0 would go on (and wait in DDP's gradient all-reduce)."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=_worker, args=(r, port, queue)) for r in range(2)]
    for p in procs:
        p.start()
    results = dict(queue.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    stopped = "training stopped before this step's update, and no checkpoint had been written yet"
    assert results[0] == ["ok", f"a loss is not finite on another DDP process at step 7; {stopped}"]
    assert results[1] == ["ok", f"loss/mot_reg is nan at step 7; {stopped}"]


@pytest.mark.parametrize("bad, shown", [(math.inf, "inf"), (-math.inf, "-inf"), (math.nan, "nan")])
def test_without_ddp_the_first_non_finite_term_is_named(bad: float, shown: str) -> None:
    """Outside a process group the check is local: the first non-finite term, its value and the step."""
    with pytest.raises(NonFiniteLossError, match=rf"^loss/mot_reg is {shown} at step 3; training stopped"):
        check_finite_losses(_losses(bad), 3, lambda: "its last checkpoint X is kept")
    check_finite_losses(_losses(None), 3, lambda: pytest.fail("kept() is only asked for when raising"))
