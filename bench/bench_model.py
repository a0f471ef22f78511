"""Parameters, FLOPs per sample and CPU inference latency of PIP configs; prints a table.

    python bench/bench_model.py                      # demo and paper_r50
    python bench/bench_model.py --latency-repeats 20

FLOPs are counted by torch's FlopCounterMode over one real forward pass on the CPU, batch 1
(matmuls and convolutions, as that counter does: grid_sample is not counted). Latency
is measured at demo scale only: warm-up excluded, median and spread over repeats, batch 1.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from pipkit.bench import report_table
from pipkit.config import compose
from pipkit.data.types import Batch
from pipkit.geometry import rig_img_from_ego
from pipkit.models.backbones import FROM_SCRATCH_OVERRIDES
from pipkit.models.pip import PIP

# latency and FLOPs do not depend on the weights: the paper config from random ones, so that no
# ImageNet file is needed (pipkit.models.backbones.FROM_SCRATCH_OVERRIDES)
EXPERIMENTS = {"demo": ["experiment=demo"], "paper_r50": ["experiment=paper_r50", *FROM_SCRATCH_OVERRIDES.split()]}


def build(overrides: list[str], device: str) -> tuple[PIP, dict]:
    cfg = compose("train", overrides)
    from omegaconf import OmegaConf

    model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
    with torch.device(device):
        model = PIP(**model_cfg)
    return model.eval(), OmegaConf.to_container(cfg.data, resolve=True)


def fake_batch(data: dict, device: str, batch_size: int = 1) -> Batch:
    """A batch of the config's shapes; images random, cameras a plausible ring around the ego."""
    h, w = data["image_size"]
    t_h, n_v = data["num_history_frames"], 6
    rig = torch.from_numpy(rig_img_from_ego((h, w))).to(device)
    b = batch_size
    return Batch(
        imgs=torch.randn(b, t_h, n_v, 3, h, w, device=device),
        img_from_ego=rig.expand(b, t_h, n_v, 4, 4).clone(),
        ego_from_past=torch.eye(4, device=device).expand(b, t_h, 4, 4).clone(),
        gt_boxes=[], gt_labels=[], gt_future=[], gt_future_valid=[], gt_map_pts=[], gt_map_labels=[],
        meta=[{} for _ in range(b)],
    )


def flops_per_sample(overrides: list[str]) -> tuple[float, float]:
    """(parameters in M, forward GFLOP per sample), one CPU forward pass."""
    model, data = build(overrides, "cpu")
    params = sum(p.numel() for p in model.parameters()) / 1e6
    counter = FlopCounterMode(display=False)
    with counter:  # FlopCounterMode tracks modules through autograd hooks: no no_grad here
        model(fake_batch(data, "cpu"))
    return params, counter.get_total_flops() / 1e9


def latency_ms(overrides: list[str], repeats: int, warmup: int = 2) -> list[float]:
    model, data = build(overrides, "cpu")
    batch = fake_batch(data, "cpu")
    times = []
    with torch.no_grad():
        for i in range(warmup + repeats):
            start = time.perf_counter()
            model(batch)
            if i >= warmup:
                times.append((time.perf_counter() - start) * 1e3)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latency-repeats", type=int, default=10)
    args = parser.parse_args()
    rows = []
    for name, overrides in EXPERIMENTS.items():
        params, gflop = flops_per_sample(overrides)
        lat = latency_ms(overrides, args.latency_repeats) if name == "demo" else None
        rows.append({"experiment": name, "params_M": params, "GFLOP_per_sample_fwd": gflop,
                     "cpu_latency_median_ms": statistics.median(lat) if lat else None,
                     "cpu_latency_min_ms": min(lat) if lat else None, "cpu_latency_max_ms": max(lat) if lat else None})
    report_table(f"PIP configs, batch 1, threads {torch.get_num_threads()}", rows,
                 {"params_M": ".1f", "GFLOP_per_sample_fwd": ".1f", "cpu_latency_median_ms": ".0f",
                  "cpu_latency_min_ms": ".0f", "cpu_latency_max_ms": ".0f"})


if __name__ == "__main__":
    main()
