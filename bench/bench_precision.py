"""Seconds per demo training step in fp32 and under CPU bf16 autocast.

    python bench/bench_precision.py            # 8 batches, the first 2 of each pass are warm-up
    python bench/bench_precision.py --batches 12

One step = forward, the multi-task loss, backward and an AdamW step of ``experiment=demo`` on
real synthetic-world batches (loaded once, before timing). The passes alternate fp32, bf16,
fp32, bf16 so that a change in the machine's load shows up as a spread, not as a bias.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from pipkit.bench import report_table
from pipkit.commands.build import build_datamodule, build_module
from pipkit.config import compose, cpu_precision


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(2)
    cfg = compose("train", ["experiment=demo", "data.num_workers=0"])
    dm = build_datamodule(cfg)
    dm.setup("fit")
    module = build_module(cfg)
    module.train()
    opt = torch.optim.AdamW(module.parameters(), lr=1e-4)
    it = iter(dm.dataloader("train", shuffle=True))
    batches = [next(it) for _ in range(args.batches)]
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    for mode in ("fp32", "bf16", "fp32", "bf16"):
        for i, batch in enumerate(batches):
            start = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
                losses = module.criterion(module.model(batch), batch)
            opt.zero_grad()
            losses["loss/total"].backward()
            opt.step()
            if i >= 2:
                times[mode].append(time.perf_counter() - start)
    rows = [{"precision": mode, "median_s": statistics.median(ts), "min_s": min(ts), "max_s": max(ts), "steps": len(ts)}
            for mode, ts in times.items()]
    report_table(f"demo training step, 2 threads; ${{cpu_precision:}} here = {cpu_precision()}", rows,
                 {k: ".3f" for k in ("median_s", "min_s", "max_s")})


if __name__ == "__main__":
    main()
