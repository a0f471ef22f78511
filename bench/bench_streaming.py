"""Per-sample inference latency of ``experiment=paper_r50``, streaming against recomputing; prints a table.

    python bench/bench_streaming.py                              # 112x200 images, BEV 50x50, 12 frames
    python bench/bench_streaming.py --image-size 224 400 --bev 100 --frames 20 --threads 2

One process walks one synthetic scene (the ego drives 2 m and turns 0.05 rad a key frame, random images)
in time order, batch 1, ``model.eval()`` under ``torch.no_grad()``, postprocessing included. At every key
frame it times, one after the other, the recompute of the sample's whole history window (T_h = 4 frames
through the backbone and the BEV encoder, what inference did before streaming) and the streaming pass
(the current frame's images only, one BEV from the previous frame's streamed state, what ``pipkit eval``,
``predict`` and ``bench`` run now), so a busy machine's drift hits both alike; the medians over the frames
after the first (which has no state to stream from) are reported per stage (backbone, BEV encoder, the rest:
det head, map head, motion, postprocess; :func:`pipkit.bench.staged_pass`).

The image size and the BEV grid are reduced (``--image-size``, ``--bev``) so that the paper config runs on a
CPU; the ratio of the two paths is what the table is for.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys

import torch
from bench_model import EXPERIMENTS, build

from pipkit.bench import report_table, staged_pass
from pipkit.data.types import Batch
from pipkit.geometry import rig_img_from_ego

REST = ("det_head", "map_head", "motion", "postprocess")


def pose(k: int) -> torch.Tensor:
    """global_from_ego of key frame k: 2 m forward and 0.05 rad left a frame."""
    yaw = 0.05 * k
    out = torch.eye(4)
    out[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    out[0, 3], out[1, 3] = 2.0 * k, 0.3 * k
    return out


def scene_batch(frames: list[torch.Tensor], k: int, t_h: int, hw: tuple[int, int]) -> Batch:
    """Key frame k with its T_h-frame window (stride 1, the scene's first frame repeated before it), on the
    frames' device; ``frames[i]`` are frame i's images ``(N_v, 3, H, W)``."""
    idx = [max(k - (t_h - 1 - t), 0) for t in range(t_h)]
    device = frames[0].device
    rig = torch.from_numpy(rig_img_from_ego(hw)).float()
    cur_from_global = torch.linalg.inv(pose(k))
    n_v = rig.shape[0]
    return Batch(
        imgs=torch.stack([frames[i] for i in idx])[None],
        img_from_ego=rig.expand(1, t_h, n_v, 4, 4).clone().to(device),
        ego_from_past=torch.stack([cur_from_global @ pose(i) for i in idx])[None].to(device),
        gt_boxes=[], gt_labels=[], gt_future=[], gt_future_valid=[], gt_map_pts=[], gt_map_labels=[],
        meta=[{"sample_token": f"f{k}", "frame_tokens": [f"f{i}" for i in idx],
               "history_valid": [i == k - (t_h - 1 - t) for t, i in enumerate(idx)]}],
    )


def row(name: str, runs: list[dict[str, float]]) -> dict[str, float | str]:
    med = {key: statistics.median(1e3 * r[key] for r in runs) for key in ("backbone", "bev_encoder", "total")}
    rest = statistics.median(1e3 * sum(r[key] for key in REST) for r in runs)
    return {"path": name, "backbone_ms": med["backbone"], "bev_encoder_ms": med["bev_encoder"], "rest_ms": rest,
            "total_ms": med["total"]}


@torch.no_grad()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image-size", nargs=2, type=int, default=[112, 200], metavar=("H", "W"))
    parser.add_argument("--bev", type=int, default=50, help="H_bev = W_bev cells (the paper's 200)")
    parser.add_argument("--frames", type=int, default=12, help="key frames of the scene (the first is not timed)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    if args.frames < 2 or args.bev < 1:
        sys.exit("bench_streaming: --frames must be >= 2 and --bev >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    hw = (int(args.image_size[0]), int(args.image_size[1]))
    overrides = [*EXPERIMENTS["paper_r50"], "data.image_size=[{},{}]".format(*hw),
                 f"model.bev_encoder.bev_shape=[{args.bev},{args.bev}]", *args.override]
    model, data = build(overrides, "cpu")
    t_h = int(data["num_history_frames"])
    if not model.can_stream:
        sys.exit(f"bench_streaming: this model cannot stream ({type(model.bev_encoder).__name__}, T_h={t_h})")
    frames = [torch.randn(model.num_cameras, 3, *hw) for _ in range(args.frames)]
    post = {"max_agents": 100, "max_map_elements": 50}
    recompute, streaming = [], []
    state = None
    for k in range(args.frames):
        batch = scene_batch(frames, k, t_h, hw)
        full = staged_pass(model, batch, post, torch.device("cpu"))
        step = staged_pass(model, batch, post, torch.device("cpu"), state) if state is not None else full
        state = step.stream
        if k > 0:
            recompute.append(full.times)
            streaming.append(step.times)
        print(f"  frame {k}: recompute {1e3 * full.times['total']:.0f} ms, stream {1e3 * step.times['total']:.0f} ms",
              flush=True)
    rows = [row(f"recompute (T_h={t_h} frames)", recompute), row("streaming (1 frame)", streaming)]
    rows.append({"path": "ratio recompute / streaming",
                 **{key: rows[0][key] / rows[1][key] for key in ("backbone_ms", "bev_encoder_ms", "rest_ms", "total_ms")}})
    report_table(f"experiment=paper_r50 at {hw[0]}x{hw[1]} images, BEV {args.bev}x{args.bev}, batch 1, CPU "
                 f"{torch.get_num_threads()} threads, torch {torch.__version__}: medians over {args.frames - 1} key "
                 "frames, the two paths alternating", rows,
                 {"backbone_ms": ".1f", "bev_encoder_ms": ".1f", "rest_ms": ".1f", "total_ms": ".1f"})


if __name__ == "__main__":
    main()
