"""Cost of the detection head's finer heatmap (``model.det_head.heatmap_upsample``) by how it is made.

    python bench/bench_det_heatmap.py                # experiment=demo's det head, 40 repeats
    python bench/bench_det_heatmap.py --repeats 100 --threads 2

Builds ``experiment=demo``'s det head three times, with the heatmap on the BEV's own cells
(``heatmap_upsample=1``), upsampled 2x by interpolating the BEV (``heatmap_upsample_mode=bev``) and
by a sub-pixel convolution (``heatmap_upsample_mode=subpixel``), and times it on a random BEV of the
demo's shape: a training call (forward and backward of every output) and an inference call (no
gradient). Prints the median milliseconds of each. The demo calls the head twice a step (its track
also detects in the previous frame's BEV, without gradient). Nothing is trained or written.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from omegaconf import OmegaConf

from pipkit import registry
from pipkit.config import compose


def _median_ms(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - start))
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = compose("train", ["experiment=demo"])
    enc = cfg.model.bev_encoder
    node = OmegaConf.to_container(cfg.model.det_head, resolve=True)
    bev_range = tuple(enc.bev_range_m)
    shape = (1, int(cfg.model.embed_dims), *enc.bev_shape)
    print(f"det head of experiment=demo on a {shape[2]}x{shape[3]} BEV of {shape[1]} channels, "
          f"{args.threads} threads, median of {args.repeats}\n")
    print("| heatmap | heatmap cells | params | training call (ms) | inference call (ms) |\n|---|---|---|---|---|")
    history = torch.randn(shape)
    for label, extra in (("upsample 1", {"heatmap_upsample": 1}),
                         ("upsample 2, bev", {"heatmap_upsample": 2, "heatmap_upsample_mode": "bev"}),
                         ("upsample 2, subpixel", {"heatmap_upsample": 2, "heatmap_upsample_mode": "subpixel"})):
        torch.manual_seed(0)
        head = registry.build("det_head", {**node, **extra}, bev_range_m=bev_range)
        bev = torch.randn(shape, requires_grad=True)
        hist = history if head.needs_history_bev else None

        def call(head=head, bev=bev, hist=hist) -> dict[str, torch.Tensor]:
            return head(bev, hist) if hist is not None else head(bev)

        def train_call(head=head, call=call) -> None:
            head.train()
            sum(v.float().sum() for k, v in call().items() if k.startswith("det_") and v.requires_grad).backward()

        def infer_call(head=head, call=call) -> None:
            head.eval()
            with torch.no_grad():
                call()

        head.eval()
        with torch.no_grad():
            cells = tuple(call()["det_heatmap"].shape[-2:])
        params = sum(p.numel() for p in head.parameters())
        print(f"| {label} | {cells[0]}x{cells[1]} | {params:,} | {_median_ms(train_call, args.repeats):.1f} | "
              f"{_median_ms(infer_call, args.repeats):.1f} |")


if __name__ == "__main__":
    main()
