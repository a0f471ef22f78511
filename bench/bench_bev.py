"""Backbone + BEVFormer encoder: forward and forward+backward time and parameter counts.

    python bench/bench_bev.py                 # demo-size configs and the paper-size one
    python bench/bench_bev.py --only demo     # the demo-size configs only
    python bench/bench_bev.py --repeat 5 --device cuda

The row marked * is conf/experiment/demo.yaml's setting. With ``history_grad=False`` the
history frames' images go through the backbone without gradients, as pipkit.models.pip does.

The paper-size row (ResNet-50, BEV 200x200 x 256, 6 layers; B=1, T_h=1, 192x352 images) is
timed once without warm-up: on 2 CPU cores it takes minutes and ~12 GB, most of it the
pure-PyTorch deformable op's (N, M, D, Q, L, P) intermediates.

Prints a table; best of ``--repeat`` runs after one warm-up (wall seconds, and the process
CPU seconds of the forward+backward, which contention inflates less). Inputs are random images and a
nuScenes-like 6-camera rig (only the projection geometry matters for the cost: it fixes how
many BEV cells each camera sees). Times are of the backbone and the encoder together, and of
the encoder alone (features precomputed).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from pipkit.bench import report_table
from pipkit.geometry import rig_img_from_ego
from pipkit.models.backbones import ResNet18, ResNet50
from pipkit.models.bev import BEVFormerEncoder


@dataclass
class Case:
    name: str
    backbone: Callable[..., torch.nn.Module]
    backbone_args: dict
    encoder_args: dict
    image_hw: tuple[int, int]
    b: int = 2
    t_h: int = 2
    n_v: int = 6
    tags: set[str] = field(default_factory=set)
    heavy: bool = False
    """One timed run without warm-up, and no encoder-only column (minutes and ~12 GB on a CPU)."""


def demo_encoder(**kw) -> dict:
    args = dict(
        embed_dims=64,
        bev_shape=(32, 32),
        bev_range_m=(-32.0, 32.0, -32.0, 32.0),
        num_layers=1,
        num_points=2,
        num_heads=4,
        num_levels=2,
        dropout=0.1,
    )
    return {**args, **kw}


def paper_encoder(**kw) -> dict:
    args = dict(
        embed_dims=256,
        bev_shape=(200, 200),
        bev_range_m=(-51.2, 51.2, -51.2, 51.2),
        num_layers=6,
        num_points=2,
        num_heads=8,
        num_levels=1,
        dropout=0.1,
    )
    return {**args, **kw}


CASES = [
    Case(
        "demo r18 (16,32) 32x32 L1",
        ResNet18,
        dict(out_channels=64, num_levels=2),
        demo_encoder(),
        (96, 176),
        tags={"demo"},
    ),
    Case(
        "demo r18 (16,32) 32x32 L2",
        ResNet18,
        dict(out_channels=64, num_levels=2),
        demo_encoder(num_layers=2),
        (96, 176),
        tags={"demo"},
    ),
    Case(
        "demo r18 (16,32) 32x32 L1 no-hist-grad",
        ResNet18,
        dict(out_channels=64, num_levels=2),
        demo_encoder(history_grad=False),
        (96, 176),
        tags={"demo"},
    ),
    Case(
        "demo r18 (8,16) 32x32 L1",
        ResNet18,
        dict(out_channels=64, num_levels=2, max_stride=16),
        demo_encoder(),
        (96, 176),
        tags={"demo"},
    ),
    Case(
        "demo r18 (16) 32x32 L1 no-hist-grad *",
        ResNet18,
        dict(out_channels=64, num_levels=1, max_stride=16),
        demo_encoder(num_levels=1, history_grad=False, dropout=0.0),
        (96, 176),
        tags={"demo"},
    ),
    Case(
        "paper r50 (32) 200x200 L6",
        ResNet50,
        dict(out_channels=256, num_levels=1),
        paper_encoder(),
        (192, 352),
        b=1,
        t_h=1,
        tags={"paper"},
        heavy=True,
    ),
]


def rig(image_hw: tuple[int, int], n_v: int) -> torch.Tensor:
    """``(n_v, 4, 4)`` img_from_ego of the nuScenes-like rig, cameras repeated past 6."""
    mats = torch.from_numpy(rig_img_from_ego(image_hw))
    return mats[torch.arange(n_v) % len(mats)]


def timed(
    fn: Callable[[], None], repeat: int, device: torch.device, warmup: bool = True
) -> tuple[float, float]:
    """Best-of-``repeat`` wall and process-CPU seconds (the best run is the least disturbed by
    other processes on shared cores)."""
    if warmup:
        fn()
    walls, cpus = [], []
    for _ in range(repeat):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return min(walls), min(cpus)


def run_case(case: Case, repeat: int, device: torch.device) -> dict:
    torch.manual_seed(0)
    backbone = case.backbone(**case.backbone_args).to(device).train()
    encoder = BEVFormerEncoder(**case.encoder_args).to(device).train()
    b, t_h, n_v = case.b, case.t_h, case.n_v
    imgs = torch.randn(b * t_h * n_v, 3, *case.image_hw, device=device)
    img_from_ego = rig(case.image_hw, n_v).to(device).expand(b, t_h, n_v, 4, 4).contiguous()
    ego_from_past = torch.eye(4, device=device).repeat(b, t_h, 1, 1)
    ego_from_past[:, :, 0, 3] = torch.arange(-(t_h - 1), 1, device=device, dtype=torch.float32) * 4.0

    def features(x: torch.Tensor, t: int) -> list[torch.Tensor]:
        return [f.view(b, t, n_v, *f.shape[1:]) for f in backbone(x)]

    def forward() -> torch.Tensor:
        if t_h > 1 and not encoder.history_grad:  # as pipkit.models.pip: no backward for history images
            split = b * n_v
            past_imgs = imgs.view(b, t_h, n_v, *imgs.shape[1:])[:, :-1].flatten(0, 2)
            with torch.no_grad():
                past = features(past_imgs, t_h - 1)
            cur = features(imgs.view(b, t_h, n_v, *imgs.shape[1:])[:, -1].reshape(split, *imgs.shape[1:]), 1)
            feats = [torch.cat([p, c], dim=1) for p, c in zip(past, cur, strict=True)]
        else:
            feats = features(imgs, t_h)
        return encoder(feats, img_from_ego, ego_from_past, case.image_hw)

    with torch.no_grad():
        fixed = [f.view(b, t_h, n_v, *f.shape[1:]).detach() for f in backbone(imgs)]

    def fwd_only() -> None:
        with torch.no_grad():
            forward()

    def fwd_bwd() -> None:
        backbone.zero_grad(set_to_none=True)
        encoder.zero_grad(set_to_none=True)
        forward().square().mean().backward()

    def enc_fwd_bwd() -> None:
        encoder.zero_grad(set_to_none=True)
        encoder(fixed, img_from_ego, ego_from_past, case.image_hw).square().mean().backward()

    repeat, warm = (1, False) if case.heavy else (repeat, True)
    return {
        "name": case.name,
        "images": f"{b}x{t_h}x{n_v} {case.image_hw[0]}x{case.image_hw[1]}",
        "bb_params_m": sum(p.numel() for p in backbone.parameters()) / 1e6,
        "enc_params_m": sum(p.numel() for p in encoder.parameters()) / 1e6,
        "fwd_s": timed(fwd_only, repeat, device, warm)[0],
        **dict(zip(("fwd_bwd_s", "fwd_bwd_cpu_s"), timed(fwd_bwd, repeat, device, warm), strict=True)),
        "enc_fwd_bwd_s": float("nan") if case.heavy else timed(enc_fwd_bwd, repeat, device)[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", choices=["demo", "paper"], default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cases = [c for c in CASES if args.only is None or args.only in c.tags]
    rows = []
    for case in cases:
        r = run_case(case, args.repeat, device)
        rows.append({k: None if isinstance(v, float) and math.isnan(v) else v for k, v in r.items()})
        print(f"  done {case.name}", flush=True)
    report_table(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads; best of {args.repeat}",
                 rows, {k: ".3f" for k in ("fwd_s", "fwd_bwd_s", "fwd_bwd_cpu_s", "enc_fwd_bwd_s")})

if __name__ == "__main__":
    main()
