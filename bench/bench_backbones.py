"""Backbones at the demo's size: one training step's image work, forward and backward; prints a table.

    python bench/bench_backbones.py                 # resnet18 and resnet_lite as the demo builds them
    python bench/bench_backbones.py --repeats 10

Per step the demo's backbone sees ``batch_size * N_v`` = 12 history images without gradient and 12
current ones with a forward and backward pass (96x176, strides 8 and 16, 64 output channels, 2
threads, fp32). Each registered backbone is built from ``conf/model/backbone/<name>.yaml`` through
the registry with the demo's ``num_levels`` / ``max_stride``; median over the repeats after 2 warm-up
steps.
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


def step_s(net: torch.nn.Module, images: torch.Tensor) -> float:
    t0 = time.perf_counter()
    with torch.no_grad():
        net(images)
    sum(level.mean() for level in net(images)).backward()
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--names", nargs="+", default=["resnet18", "resnet_lite"])
    args = parser.parse_args()
    torch.set_num_threads(2)
    demo = compose("train", ["experiment=demo"])
    height, width = demo.data.image_size
    images = torch.randn(int(demo.data.batch_size) * 6, 3, int(height), int(width))
    rows = []
    for name in args.names:
        cfg = compose("train", ["experiment=demo", f"model/backbone={name}"])  # keeps the demo's levels
        net = registry.build("backbone", OmegaConf.to_container(cfg.model.backbone, resolve=True)).train()
        times = [step_s(net, images) for _ in range(args.repeats + 2)][2:]
        params = sum(p.numel() for p in net.parameters()) / 1e6
        rows.append({"backbone": name, "parameters_M": params,
                     "forward_no_grad_plus_forward_backward_ms": 1000 * statistics.median(times)})
    report_table(f"{len(images)} + {len(images)} images {height}x{width}, 2 threads, median of {args.repeats}", rows,
                 {"forward_no_grad_plus_forward_backward_ms": ".0f"})


if __name__ == "__main__":
    main()
