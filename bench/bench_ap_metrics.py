"""MapAP and DetectionAP on a nuScenes-val-sized evaluation: update over every sample, then compute.

    python bench/bench_ap_metrics.py                      # 6,019 samples, 8 per update call
    python bench/bench_ap_metrics.py --samples 1000 --batch-size 1

Random data with a fixed seed, as CPU torch tensors (their conversion is part of the time):

- map: per sample 30 GT elements in the +-30 x +-15 m ego window (dividers and boundaries of
  20 points, 5-60 m long, roughly along or across the road; ped crossings as closed 5-point
  rectangles) and 50 predictions of 20 points: 30 noisy copies of a GT (0.3 m per point, 0.5 m
  offset, 90 % the right class, scores 0.3-1), 20 random walks (scores 0-0.4).
- detection: per sample 40 GT boxes within +-60 m and 300 predictions (a DETR head's queries):
  40 noisy copies of the GT (0.1-3 m), 260 anywhere, scores from a sigmoid.

Prints a table: wall seconds of all ``update`` calls plus ``compute`` and the process CPU seconds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pipkit.bench import report_table
from pipkit.metrics.detection import DetectionAP
from pipkit.metrics.functional.map_ap import resample_polylines
from pipkit.metrics.map_ap import MapAP

NUSCENES_VAL_SAMPLES = 6019


def map_data(n: int, seed: int) -> tuple[list[dict], list[dict]]:
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-30.0, -15.0]), np.array([30.0, 15.0])
    preds, targets = [], []
    for _ in range(n):
        labels = rng.choice(3, 30, p=[0.4, 0.2, 0.4])
        gts = []
        for lab in labels:
            c = rng.uniform(lo, hi)
            if lab == 1:
                a = rng.uniform(0, np.pi)
                rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
                w, h = rng.uniform(3, 5), rng.uniform(6, 12)
                gts.append(np.array([[-w, -h], [w, -h], [w, h], [-w, h], [-w, -h]]) / 2 @ rot.T + c)
            else:
                a = rng.normal(0, 0.3) + rng.choice([0.0, np.pi / 2])
                d, length, t = np.array([np.cos(a), np.sin(a)]), rng.uniform(5, 60), np.linspace(0, 1, 20)[:, None]
                gts.append(c + length * t * d + rng.normal(0, 0.01) * (length * t) ** 2 * np.array([-d[1], d[0]]))
        pts = np.zeros((50, 20, 2))
        pl, sc = rng.integers(0, 3, 50), rng.uniform(0, 0.4, 50)
        for i in range(50):
            if i < 30:
                pts[i] = resample_polylines(gts[i][None], 20)[0] + rng.normal(0, 0.3, (20, 2)) + rng.normal(0, 0.5, 2)
                pl[i] = labels[i] if rng.uniform() < 0.9 else pl[i]
                sc[i] = rng.uniform(0.3, 1.0)
            else:
                pts[i] = rng.uniform(lo, hi) + np.cumsum(rng.normal(0, 1, (20, 2)), axis=0)
        preds.append({"pts": torch.from_numpy(pts).float(), "scores": torch.from_numpy(sc).float(),
                      "labels": torch.from_numpy(pl)})
        targets.append({"pts": [torch.from_numpy(g).float() for g in gts], "labels": torch.from_numpy(labels)})
    return preds, targets


def det_data(n: int, seed: int) -> tuple[list[dict], list[dict]]:
    rng = np.random.default_rng(seed)
    preds, targets = [], []
    for _ in range(n):
        gxy, gl = rng.uniform(-60, 60, (40, 2)), rng.integers(0, 10, 40)
        noise = rng.choice([0.1, 0.3, 0.8, 1.5, 3.0], 40)
        pxy = np.r_[gxy + rng.normal(size=(40, 2)) * noise[:, None], rng.uniform(-60, 60, (260, 2))]
        pl = np.r_[np.where(rng.uniform(size=40) < 0.9, gl, rng.integers(0, 10, 40)), rng.integers(0, 10, 260)]
        logit = np.r_[2.0 - noise, np.full(260, -2.0)] + rng.normal(size=300)
        preds.append({"boxes": torch.from_numpy(np.c_[pxy, np.zeros((300, 8))]).float(),
                      "scores": torch.sigmoid(torch.from_numpy(logit)).float(), "labels": torch.from_numpy(pl)})
        targets.append({"boxes": torch.from_numpy(np.c_[gxy, np.zeros((40, 7))]).float(),
                        "labels": torch.from_numpy(gl)})
    return preds, targets


def run(metric, preds: list, targets: list, batch_size: int) -> tuple[float, float, dict]:
    wall, cpu = time.perf_counter(), time.process_time()
    for s in range(0, len(preds), batch_size):
        metric.update(preds[s:s + batch_size], targets[s:s + batch_size])
    out = metric.compute()
    return time.perf_counter() - wall, time.process_time() - cpu, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=NUSCENES_VAL_SAMPLES)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rows = []
    for name, make, metric, key in (("MapAP", map_data, MapAP, "map_mAP"),
                                    ("DetectionAP", det_data, DetectionAP, "det_mAP")):
        preds, targets = make(args.samples, args.seed)
        wall, cpu, out = run(metric(), preds, targets, args.batch_size)
        rows.append({"metric": name, "wall_s": wall, "cpu_s": cpu, "ms_per_sample": 1e3 * wall / args.samples,
                     "mAP": float(out[key])})
    report_table(f"{args.samples} samples, {args.batch_size} per update, torch threads {torch.get_num_threads()}",
                 rows, {"mAP": ".3f"})


if __name__ == "__main__":
    main()
