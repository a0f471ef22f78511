"""Cost of the detection head's finer heatmap (``model.det_head.queries.upsample``).

    python bench/bench_det_heatmap.py                # experiment=demo's det head, 40 repeats
    python bench/bench_det_heatmap.py --repeats 100 --threads 2

Builds ``experiment=demo``'s det head twice, with the heatmap on the BEV's own cells (``upsample=1``)
and on the BEV interpolated 2x (``upsample=2``), and times it on a random BEV of the demo's shape: a
training call (forward and backward of every output) and an inference call (no gradient), the heads
in turn in every round so that the machine's drift reaches them alike.
Prints the median milliseconds of each. The demo calls the head twice a step (its track
also detects in the previous frame's BEV, without gradient). Nothing is trained or written.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from omegaconf import OmegaConf

from pipkit import registry
from pipkit.bench import report_table
from pipkit.config import compose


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
    title = (f"det head of experiment=demo on a {shape[2]}x{shape[3]} BEV of {shape[1]} channels, "
             f"{args.threads} threads, median of {args.repeats} rounds (the heads in turn each round)")
    history = torch.randn(shape)
    rows = []
    for label, upsample in (("upsample 1", 1), ("upsample 2", 2)):
        torch.manual_seed(0)
        head = registry.build("det_head", {**node, "queries": {**node["queries"], "upsample": upsample}},
                              bev_range_m=bev_range)
        rows.append((label, head, torch.randn(shape, requires_grad=True), history if head.needs_history_bev else None))

    def call(head, bev, hist) -> dict[str, torch.Tensor]:
        return head(bev, hist) if hist is not None else head(bev)

    def train_call(head, bev, hist) -> None:
        head.train()
        sum(v.float().sum() for k, v in call(head, bev, hist).items()
            if k.startswith("det_") and v.requires_grad).backward()

    def infer_call(head, bev, hist) -> None:
        head.eval()
        with torch.no_grad():
            call(head, bev, hist)

    times: dict[tuple[str, str], list[float]] = {}
    for round_ in range(args.repeats + 3):  # 3 warm-up rounds
        for label, head, bev, hist in rows:
            for kind, fn in (("train", train_call), ("infer", infer_call)):
                start = time.perf_counter()
                fn(head, bev, hist)
                if round_ >= 3:
                    times.setdefault((label, kind), []).append(1e3 * (time.perf_counter() - start))
    table = []
    for label, head, bev, hist in rows:
        head.eval()
        with torch.no_grad():
            cells = tuple(call(head, bev, hist)["det_heatmap"].shape[-2:])
        params = sum(p.numel() for p in head.parameters())
        table.append({"heatmap": label, "heatmap_cells": f"{cells[0]}x{cells[1]}", "params": params,
                      "training_call_ms": statistics.median(times[label, "train"]),
                      "inference_call_ms": statistics.median(times[label, "infer"])})
    report_table(title, table, {"params": ",", "training_call_ms": ".1f", "inference_call_ms": ".1f"})


if __name__ == "__main__":
    main()
