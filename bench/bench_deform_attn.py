"""Deformable attention at the demo's shapes, forward + backward: pipkit's level-by-level sum against the
stack of every level's samples (its code until 2026-12-23), alternating calls; a Markdown table.

    python bench/bench_deform_attn.py                 # 300 rounds
    python bench/bench_deform_attn.py --rounds 100

The shapes are the demo's calls (`experiment=demo`, batch 1): the BEV encoder's spatial cross-attention
(6 cameras, 272 visible BEV cells each, 4 heads of 16 channels, 2 levels 12x22 and 6x11, 8 points), its
temporal self-attention (2 BEVs of 32x32 cells, 1 level, 2 points) and a head's attention to the BEV
(200 queries, 4 points).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from pipkit.models.ops import multi_scale_deformable_attention

SHAPES = {
    "spatial cross-attention": ([(6, 4, 16, 12, 22), (6, 4, 16, 6, 11)], (6, 272, 4, 2, 8)),
    "temporal self-attention": ([(2, 4, 16, 32, 32)], (2, 1024, 4, 1, 2)),
    "head to BEV": ([(1, 4, 16, 32, 32)], (1, 200, 4, 1, 4)),
}


def stacked(values: list[torch.Tensor], sampling_locations: torch.Tensor,
            attention_weights: torch.Tensor) -> torch.Tensor:
    """The former implementation: every level's samples stacked ``(N, M, D, Q, L, P)``, then weighted and summed."""
    n, q, m, _, num_points, _ = sampling_locations.shape
    grids = 2.0 * sampling_locations - 1.0
    per_level = []
    for level, value in enumerate(values):
        d = value.shape[2]
        g = grids[:, :, :, level].permute(0, 2, 1, 3, 4).flatten(0, 1)
        sampled = F.grid_sample(value.flatten(0, 1), g, mode="bilinear", padding_mode="zeros", align_corners=False)
        per_level.append(sampled.view(n, m, d, q, num_points))
    weights = attention_weights.permute(0, 2, 1, 3, 4).unsqueeze(2)
    out = (torch.stack(per_level, dim=-2) * weights).sum(dim=(-1, -2))
    return out.permute(0, 3, 1, 2).reshape(n, q, m * d)


def inputs(value_shapes: list[tuple[int, ...]], query_shape: tuple[int, ...]) -> tuple:
    values = [torch.randn(s, requires_grad=True) for s in value_shapes]
    loc = torch.rand(*query_shape, 2, requires_grad=True)
    weights = torch.softmax(torch.randn(*query_shape).flatten(-2), -1).view(query_shape).requires_grad_(True)
    return values, loc, weights


def time_once(fn, values, loc, weights) -> float:
    start = time.perf_counter()
    fn(values, loc, weights).square().sum().backward()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=300)
    args = parser.parse_args()
    torch.manual_seed(0)
    print(f"threads {torch.get_num_threads()}, {args.rounds} rounds, forward + backward, median ms")
    print("| call | stacked levels | level by level |")
    print("|---|---|---|")
    for name, (value_shapes, query_shape) in SHAPES.items():
        values, loc, weights = inputs(value_shapes, query_shape)
        ref, new = stacked(values, loc, weights), multi_scale_deformable_attention(values, loc, weights)
        torch.testing.assert_close(new, ref)  # the two compute the same thing
        times: dict[str, list[float]] = {"stacked": [], "pipkit": []}
        for _ in range(10):  # warm-up
            time_once(stacked, values, loc, weights)
            time_once(multi_scale_deformable_attention, values, loc, weights)
        for _ in range(args.rounds):
            times["stacked"].append(time_once(stacked, values, loc, weights))
            times["pipkit"].append(time_once(multi_scale_deformable_attention, values, loc, weights))
        print(f"| {name} | {1e3 * statistics.median(times['stacked']):.2f} | "
              f"{1e3 * statistics.median(times['pipkit']):.2f} |")


if __name__ == "__main__":
    main()
