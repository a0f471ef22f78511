"""MotionMetrics on a nuScenes-val-sized evaluation: update over every sample, then compute.

    python bench/bench_motion_metrics.py                     # 6,019 samples, one per update
    python bench/bench_motion_metrics.py --batch-size 8      # 8 samples per update call
    python bench/bench_motion_metrics.py --samples 1000 --repeat 3

Random data with a fixed seed: per sample ~30 GT agents and ~50 predictions (about 25 of them
near a GT, the rest anywhere; random classes 0-9, random scores), K=6 modes, T_f=12 steps,
~85 % of GT futures complete, the rest truncated. Inputs are CPU torch tensors, as a model
hands them over; their conversion is part of the time. Every protocol gets the same data with
T_f=12 (``"vad"`` too, though its default is 6). Prints a table: wall seconds of all
``update`` calls plus ``compute`` (best of ``--repeat``) and the process CPU seconds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pipkit.bench import report_table
from pipkit.metrics import MotionMetrics

NUSCENES_VAL_SAMPLES = 6019


def make_data(n: int, k: int, t_f: int, seed: int) -> tuple[list[dict], list[dict]]:
    """``n`` random samples of (preds, targets) dicts of torch tensors."""
    rng = np.random.default_rng(seed)
    preds, targets = [], []
    for _ in range(n):
        g = int(rng.integers(20, 41))
        p = int(rng.integers(40, 61))
        gc = rng.uniform(-50.0, 50.0, (g, 2))
        gt_trajs = gc[:, None] + np.cumsum(rng.normal(0.0, 0.8, (g, t_f, 2)), axis=1)
        n_valid = np.where(rng.random(g) < 0.85, t_f, rng.integers(1, t_f + 1, g))
        valid = np.arange(t_f)[None] < n_valid[:, None]
        near = min(p, g * 5 // 6)
        src = rng.permutation(g)[:near]
        pc = np.concatenate([gc[src] + rng.normal(0.0, 0.7, (near, 2)), rng.uniform(-50.0, 50.0, (p - near, 2))])
        pt = np.concatenate([gt_trajs[src][:, None], rng.uniform(-50.0, 50.0, (p - near, 1, t_f, 2))])
        pt = pt + rng.normal(0.0, 1.0, (p, k, t_f, 2))
        preds.append(
            dict(
                centers=torch.from_numpy(pc).float(),
                scores=torch.from_numpy(rng.random(p)).float(),
                labels=torch.from_numpy(rng.integers(0, 10, p)),
                trajs=torch.from_numpy(pt).float(),
                mode_scores=torch.from_numpy(rng.random((p, k))).float(),
            )
        )
        targets.append(
            dict(
                centers=torch.from_numpy(gc).float(),
                labels=torch.from_numpy(rng.integers(0, 10, g)),
                trajs=torch.from_numpy(gt_trajs).float(),
                valid=torch.from_numpy(valid),
            )
        )
    return preds, targets


def run(protocol: str, preds: list[dict], targets: list[dict], batch: int, k: int, t_f: int) -> tuple[float, float, dict]:
    """One evaluation: (wall s, process CPU s, metrics)."""
    metric = MotionMetrics(protocol=protocol, num_modes=k, num_future_steps=t_f)
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(0, len(preds), batch):
        metric.update(preds[i : i + batch], targets[i : i + batch])
    out = metric.compute()
    return time.perf_counter() - w0, time.process_time() - c0, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=NUSCENES_VAL_SAMPLES)
    parser.add_argument("--batch-size", type=int, default=1, help="samples per update call")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    k, t_f = 6, 12
    t0 = time.perf_counter()
    preds, targets = make_data(args.samples, k, t_f, args.seed)
    n_gt = sum(len(t["centers"]) for t in targets)
    n_pred = sum(len(p["centers"]) for p in preds)
    title = (f"data: {args.samples} samples, {n_gt / args.samples:.1f} GT and {n_pred / args.samples:.1f} "
             f"predictions per sample, K={k}, T_f={t_f} (built in {time.perf_counter() - t0:.1f} s)")
    rows = []
    for protocol in ("pip", "vip3d", "vad"):
        best = None
        for _ in range(max(1, args.repeat)):
            res = run(protocol, preds, targets, args.batch_size, k, t_f)
            best = res if best is None or res[0] < best[0] else best
        wall, cpu, m = best
        rows.append({"protocol": protocol, "samples": args.samples, "batch": args.batch_size, "wall_s": wall,
                     "cpu_s": cpu, **{key: float(m[key]) for key in ("EPA", "minADE", "minFDE", "MR")}})
    report_table(title, rows, {key: ".3f" for key in ("EPA", "minADE", "minFDE", "MR")})


if __name__ == "__main__":
    main()
