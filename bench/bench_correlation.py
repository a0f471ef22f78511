"""The cost volume of the demo's velocity head: ``local_correlation`` against one ``F.unfold`` of all
shifts (the formulation it replaced); a table.

    python bench/bench_correlation.py            # the demo's (B, 64, 32, 32), radius 4, B = 1 and 2
    python bench/bench_correlation.py --repeats 100

Forward only (the velocity head detaches both BEVs), 2 threads, median of ``--repeats`` calls after
3 warm-up calls, the two ways alternating call by call.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from pipkit.models.ops.correlation import local_correlation


def unfold_correlation(current: torch.Tensor, previous: torch.Tensor, radius: int) -> torch.Tensor:
    """All (2r + 1)^2 windows of ``previous`` at once (B, C, K, H, W), times ``current``, summed over C."""
    b, c, h, w = current.shape
    n = 2 * radius + 1
    windows = F.unfold(F.normalize(previous, dim=1), kernel_size=n, padding=radius).view(b, c, n * n, h, w)
    return (F.normalize(current, dim=1).unsqueeze(2) * windows).sum(dim=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--radius", type=int, default=4)
    parser.add_argument("--channels", type=int, default=64)
    parser.add_argument("--size", type=int, default=32, help="BEV cells a side")
    args = parser.parse_args()
    torch.set_num_threads(2)
    ways = {"F.unfold of all shifts": unfold_correlation, "local_correlation (row by row)": local_correlation}
    print(f"threads {torch.get_num_threads()}, C {args.channels}, {args.size}x{args.size} cells, radius {args.radius}")
    print("| batch | way | median (ms) |")
    print("|---|---|---|")
    for batch in (1, 2):
        current = torch.randn(batch, args.channels, args.size, args.size)
        previous = torch.randn(batch, args.channels, args.size, args.size)
        reference = unfold_correlation(current, previous, args.radius)
        assert torch.allclose(local_correlation(current, previous, args.radius), reference, atol=1e-5)
        times: dict[str, list[float]] = {name: [] for name in ways}
        for i in range(args.repeats + 3):
            for name, fn in ways.items():
                start = time.perf_counter()
                fn(current, previous, args.radius)
                if i >= 3:
                    times[name].append(time.perf_counter() - start)
        for name, values in times.items():
            print(f"| {batch} | {name} | {1e3 * statistics.median(values):.2f} |")


if __name__ == "__main__":
    main()
