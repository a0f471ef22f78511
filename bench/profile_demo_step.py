"""Where a demo training step spends its time: forward per stage, loss, backward, AdamW; a table.

    python bench/profile_demo_step.py                      # 10 batches, the first 2 warm-up
    python bench/profile_demo_step.py --freeze backbone    # the same with that module frozen
    python bench/profile_demo_step.py --override data.batch_size=1

fp32 (the precision ``${cpu_precision:}`` picks on a CPU without AVX-512 / AMX), 2 threads,
real synthetic-world batches loaded before timing. A stage's forward time is summed over its
calls per step (the backbone runs twice: the history frame without gradient, then the current
one); backward is not split by stage (autograd runs it as one graph).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict

import torch

from pipkit.bench import report_table
from pipkit.commands.build import build_datamodule, build_module
from pipkit.config import compose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--freeze", default=None, help="parameter-name prefix to freeze, e.g. backbone")
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    cfg = compose("train", ["experiment=demo", "data.num_workers=0", *args.override])
    dm = build_datamodule(cfg)
    dm.setup("fit")
    module = build_module(cfg)
    model, criterion = module.model, module.criterion
    if args.freeze:
        for name, p in model.named_parameters():
            if name.startswith(args.freeze):
                p.requires_grad_(False)
    optimizer = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4, fused=module._fused())
    loader = iter(dm.train_dataloader())
    batches = [next(loader) for _ in range(args.batches)]

    stage_s: dict[str, float] = defaultdict(float)
    starts: dict[str, float] = {}
    for name, child in model.named_children():
        child.register_forward_pre_hook(lambda m, i, n=name: starts.__setitem__(n, time.perf_counter()))
        child.register_forward_hook(lambda m, i, o, n=name: stage_s.__setitem__(n, stage_s[n] + time.perf_counter() - starts[n]))
    phases: dict[str, list[float]] = defaultdict(list)
    per_stage: dict[str, list[float]] = defaultdict(list)
    for i, batch in enumerate(batches):
        stage_s.clear()
        t0 = time.perf_counter()
        out = model(batch)
        t1 = time.perf_counter()
        losses = criterion(out, batch)
        t2 = time.perf_counter()
        optimizer.zero_grad()
        losses["loss/total"].backward()
        t3 = time.perf_counter()
        optimizer.step()
        t4 = time.perf_counter()
        if i >= args.warmup:
            for key, value in (("forward", t1 - t0), ("loss", t2 - t1), ("backward", t3 - t2), ("AdamW", t4 - t3),
                               ("step", t4 - t0)):
                phases[key].append(value)
            for name, value in stage_s.items():
                per_stage[name].append(value)
    n = args.batches - args.warmup
    rows = [{"part": f"forward: {name}", "median_ms": 1e3 * statistics.median(values)} for name, values in per_stage.items()]
    rows += [{"part": name, "median_ms": 1e3 * statistics.median(values)} for name, values in phases.items()]
    report_table(f"demo training step by part: threads {torch.get_num_threads()}, batch {cfg.data.batch_size}, "
                 f"{n} timed steps, freeze={args.freeze}", rows, {"median_ms": ".0f"})


if __name__ == "__main__":
    main()
