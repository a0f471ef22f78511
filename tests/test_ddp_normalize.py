"""Loss normalizers under DDP: two real gloo processes weigh every object like one process over the union."""

from __future__ import annotations

import torch

from helpers.ddp import on_two_gloo_ranks
from pipkit.losses.motion import winner_take_all_loss
from pipkit.losses.normalize import global_count

K, T_F = 3, 4


def agents(seed: int, n: int) -> dict:
    """n matched agents of one sample (query i <-> GT i), random futures, some steps invalid."""
    g = torch.Generator().manual_seed(seed)
    boxes = torch.zeros(n, 9)
    boxes[:, :2] = torch.randn(n, 2, generator=g) * 5
    future = boxes[:, None, :2] + torch.randn(n, T_F, 2, generator=g).cumsum(1)
    valid = torch.rand(n, T_F, generator=g) > 0.2
    return {
        "traj": torch.randn(1, n, K, T_F, 2, generator=g),
        "mode_logits": torch.randn(1, n, K, generator=g),
        "assignment": [(torch.arange(n), torch.arange(n))],
        "gt_boxes": [boxes], "gt_labels": [torch.zeros(n, dtype=torch.long)],
        "gt_future": [future], "gt_future_valid": [valid],
    }


def grads(data: dict) -> tuple[torch.Tensor, torch.Tensor]:
    traj, logits = data["traj"].clone().requires_grad_(), data["mode_logits"].clone().requires_grad_()
    losses = winner_take_all_loss(traj, logits, data["assignment"], data["gt_boxes"], data["gt_labels"],
                                  data["gt_future"], data["gt_future_valid"])
    (losses["mot_reg"] + losses["mode_cls"]).backward()
    return traj.grad, logits.grad


def _rank_result(rank: int, sizes: list[int]) -> tuple[float, torch.Tensor, torch.Tensor]:
    mean = float(global_count(sizes[rank]))
    g_traj, g_logits = grads(agents(rank, sizes[rank]))
    return mean, g_traj, g_logits


def test_global_count_without_ddp_is_the_count_clamped() -> None:
    """Outside a process group the count is returned as is, and 0 becomes 1."""
    assert float(global_count(7)) == 7.0 and float(global_count(0)) == 1.0


def test_two_ranks_weigh_agents_like_one_process_over_the_union() -> None:
    """Rank 0 holds 5 agents, rank 1 holds 1: the rank-averaged gradients equal one process's on all 6."""
    sizes = [5, 1]
    results = on_two_gloo_ranks(_rank_result, sizes)
    assert [r[0] for r in results] == [3.0, 3.0]  # mean of 5 and 1 on both ranks
    ddp_traj = [r[1] / 2 for r in results]  # DDP averages each parameter's gradient over the 2 ranks
    ddp_logits = [r[2] / 2 for r in results]
    first, second = agents(0, 5), agents(1, 1)
    union = {
        "traj": torch.cat([first["traj"], second["traj"]], dim=1),
        "mode_logits": torch.cat([first["mode_logits"], second["mode_logits"]], dim=1),
        "assignment": [(torch.arange(6), torch.arange(6))],
        **{k: [torch.cat([first[k][0], second[k][0]])] for k in ("gt_boxes", "gt_labels", "gt_future", "gt_future_valid")},
    }
    g_traj, g_logits = grads(union)
    assert torch.allclose(torch.cat(ddp_traj, dim=1), g_traj, atol=1e-6)
    assert torch.allclose(torch.cat(ddp_logits, dim=1), g_logits, atol=1e-6)
