"""A non-finite loss under DDP: two real gloo processes stop at the same step, whichever rank holds the NaN."""

from __future__ import annotations

import math

import pytest
import torch

from helpers.ddp import on_two_gloo_ranks
from pipkit.training.module import NonFiniteLossError, check_finite_losses


def _losses(bad: float | None) -> dict[str, torch.Tensor]:
    mot = torch.tensor(bad if bad is not None else 0.7)
    return {"loss/det_cls": torch.tensor(1.5), "loss/mot_reg": mot, "loss/total": 1.5 + mot}


def _outcomes(rank: int) -> list[str]:
    """Steps 6 and 7 on this rank: "ok" or the error's message."""
    # step 6: finite on both ranks (a large one on rank 0); step 7: rank 1's motion loss is NaN
    terms = {6: [1e30, 0.0], 7: [None, math.nan]}
    outcomes = []
    for step, per_rank in terms.items():
        try:
            check_finite_losses(_losses(per_rank[rank]), step, lambda: "and no checkpoint had been written yet")
            outcomes.append("ok")
        except NonFiniteLossError as exc:
            outcomes.append(str(exc))
    return outcomes


def test_a_nan_on_one_rank_stops_both_at_the_same_step() -> None:
    """At step 6 every term on both ranks is finite and both go on; at step 7 rank 1's motion loss is NaN
    and rank 0's losses are finite: rank 1 names the term, rank 0 says another process had it, both at step
    7. Without the all-reduce rank 0 would go on (and wait in DDP's gradient all-reduce)."""
    rank0, rank1 = on_two_gloo_ranks(_outcomes)
    stopped = "training stopped before this step's update, and no checkpoint had been written yet"
    assert rank0 == ["ok", f"a loss is not finite on another DDP process at step 7; {stopped}"]
    assert rank1 == ["ok", f"loss/mot_reg is nan at step 7; {stopped}"]


@pytest.mark.parametrize("bad, shown", [(math.inf, "inf"), (-math.inf, "-inf"), (math.nan, "nan")])
def test_without_ddp_the_first_non_finite_term_is_named(bad: float, shown: str) -> None:
    """Outside a process group the check is local: the first non-finite term, its value and the step."""
    with pytest.raises(NonFiniteLossError, match=rf"^loss/mot_reg is {shown} at step 3; training stopped"):
        check_finite_losses(_losses(bad), 3, lambda: "its last checkpoint X is kept")
    check_finite_losses(_losses(None), 3, lambda: pytest.fail("kept() is only asked for when raising"))
