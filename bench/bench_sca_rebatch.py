"""BEVFormer's spatial cross-attention, old against new, on CPU: a table.

    python bench/bench_sca_rebatch.py              # the demo's training step and its SCA layer, 12 pairs
    python bench/bench_sca_rebatch.py --paper      # also the SCA layer at the paper's size (slow)
    python bench/bench_sca_rebatch.py --shares     # the largest per-camera visible share of the rigs

old: each layer rebatches every camera's visible queries padded to the batch's largest count, which
it reads on the host (``.item()``, a device-to-host sync in every layer; the encoder before the cap).
new: every camera gathers a fixed K = ceil(``max_visible_share`` * Q) queries, picked once per frame
(:func:`pipkit.models.bev.bevformer.camera_views`) and shared by the layers; no sync.

The two alternate in ONE process (old, new, old, new, ...), after a warm-up pair, and the table gives
the medians over the pairs, the median of the per-pair ratios and the fastest run of each, so that the
load other processes put on the machine hits both alike (on a shared machine the ratio and the minima
are the numbers to read). The demo step is one training step's forward, loss and backward (no
optimizer step) on a real synthetic-world batch, under bf16 autocast where the demo trains in
bf16-mixed (``${cpu_precision:}``); the layer rows time one SpatialCrossAttention forward and backward
on the batch's geometry (the new path's per-frame gather is its own row: it runs once per frame, not
per layer). Needs the demo's world and index (``pipkit synth && pipkit prepare`` or ``make demo``).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from typing import NamedTuple

import numpy as np
import torch

from pipkit.bench import report_table
from pipkit.commands.build import build_datamodule, build_module
from pipkit.config import compose
from pipkit.models.bev import bevformer
from pipkit.models.bev.bevformer import SpatialCrossAttention, camera_views
from pipkit.models.ops.deform_attn import multi_scale_deformable_attention


# ------------------------------------------------------------------------------ the old path
class RawViews(NamedTuple):
    """What the old cross-attention read in every layer: ``ref_cam (B, N_v, Q, D, 2)``, ``visible (B, N_v, Q, D)``."""

    ref_cam: torch.Tensor
    visible: torch.Tensor


def old_rebatch(seen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``seen (N, Q) bool -> idx, keep (N, K)``, K = the largest row count, read on the host."""
    k = max(int(seen.sum(-1).max().item()), 1) if seen.numel() else 1
    order = torch.sort((~seen).to(torch.int32), dim=-1, stable=True).indices[:, :k]
    return order, torch.gather(seen, 1, order)


def old_forward(sca: SpatialCrossAttention, query: torch.Tensor, query_pos: torch.Tensor,
                feats: list[torch.Tensor], views: RawViews) -> torch.Tensor:
    """The cross-attention's forward before the cap: rebatched in every layer."""
    ref_cam, visible = views
    b, q, c = query.shape
    n_v, d = ref_cam.shape[1], ref_cam.shape[3]
    m, lv, p = sca.num_heads, sca.num_levels, sca.num_points
    x = query + query_pos
    offsets = sca.sampling_offsets(x).view(b, q, m * lv * p * d * 2)
    weights = sca.attention_weights(x).view(b, q, m, lv * p * d).softmax(-1).view(b, q, m * lv * p * d)
    seen = visible.any(-1)
    idx, keep = old_rebatch(seen.flatten(0, 1))
    n, k = idx.shape
    rows = torch.arange(n, device=query.device).unsqueeze(1)
    sample_of = torch.div(rows, n_v, rounding_mode="floor")
    offsets = offsets[sample_of, idx].view(n, k, m, lv, p, d, 2)
    weights = weights[sample_of, idx].view(n, k, m, lv, p, d)
    ref = ref_cam.flatten(0, 1)[rows, idx].to(offsets.dtype)
    vis = visible.flatten(0, 1)[rows, idx] & keep.unsqueeze(-1)
    values = sca.project_values(feats)
    sizes = [(v.shape[-1], v.shape[-2]) for v in values]
    scale = torch.tensor(sizes, device=query.device, dtype=offsets.dtype).view(1, 1, 1, lv, 1, 1, 2)
    loc = ref.view(n, k, 1, 1, 1, d, 2) + offsets / scale
    weights = weights * vis.view(n, k, 1, 1, 1, d).to(weights.dtype)
    out = multi_scale_deformable_attention(
        values, loc.reshape(n, k, m, lv, p * d, 2).to(values[0].dtype), weights.reshape(n, k, m, lv, p * d)
    )
    target = (sample_of * q + idx).flatten()
    slots = query.new_zeros(b * q, c).index_add(0, target, out.flatten(0, 1).to(query.dtype))
    slots = slots.view(b, q, c) / seen.sum(1).clamp(min=1).to(query.dtype).view(b, q, 1)
    return sca.dropout(sca.output_proj(slots)) + query


@contextmanager
def rebatched() -> Iterator[None]:
    """The encoder runs the old path inside the block: raw views per frame, rebatched in every layer."""
    views, forward = bevformer.camera_views, SpatialCrossAttention.forward
    bevformer.camera_views = lambda ref_cam, visible, max_cells: RawViews(ref_cam, visible)
    SpatialCrossAttention.forward = old_forward
    try:
        yield
    finally:
        bevformer.camera_views, SpatialCrossAttention.forward = views, forward


# ------------------------------------------------------------------------------ timing
def alternate(old: Callable[[], None], new: Callable[[], None], pairs: int) -> tuple[list[float], list[float]]:
    """Seconds of ``old`` and ``new``, run old, new, old, new, ... after one warm-up pair."""
    times: tuple[list[float], list[float]] = ([], [])
    for i in range(pairs + 1):
        for fn, out in ((old, times[0]), (new, times[1])):
            start = time.perf_counter()
            fn()
            if i:
                out.append(time.perf_counter() - start)
    return times


def row(part: str, old_s: list[float], new_s: list[float], note: str = "") -> dict[str, object]:
    ratios = [n / o for o, n in zip(old_s, new_s, strict=True)]
    return {"part": part, "pairs": len(old_s), "old_ms": 1e3 * statistics.median(old_s),
            "new_ms": 1e3 * statistics.median(new_s), "new/old": statistics.median(ratios),
            "old_min_ms": 1e3 * min(old_s), "new_min_ms": 1e3 * min(new_s), "note": note}


def demo_rows(pairs: int) -> list[dict[str, object]]:
    """The demo's training step and its SCA layer, old against new."""
    cfg = compose("train", ["experiment=demo", "data.num_workers=0"])
    dm = build_datamodule(cfg)
    dm.setup("fit")
    torch.manual_seed(0)
    module = build_module(cfg)
    model, criterion = module.model, module.criterion
    batch = next(iter(dm.train_dataloader()))
    bf16 = str(cfg.trainer.precision).startswith("bf16")
    cast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else nullcontext

    def step() -> None:
        model.zero_grad(set_to_none=True)
        with cast():
            loss = criterion(model(batch), batch)["loss/total"]
        loss.backward()

    def old_step() -> None:
        with rebatched():
            step()

    enc = model.bev_encoder
    with torch.no_grad():
        new_bev = enc.forward_step(*_encoder_args(model, batch)).bev
        with rebatched():
            old_bev = enc.forward_step(*_encoder_args(model, batch)).bev
    old_s, new_s = alternate(old_step, step, pairs)
    rows = [row(f"demo training step ({'bf16 autocast' if bf16 else 'fp32'})", old_s, new_s,
                f"max |new - old| of the BEV (fp32): {float((new_bev - old_bev).abs().max()):.1e}")]
    return rows + layer_rows(enc, batch.img_from_ego[:, -1], tuple(batch.imgs.shape[-2:]),
                             _level_shapes(model, batch), pairs, "demo", cast)


def _encoder_args(model, batch) -> tuple:
    feats = model._features(batch.imgs)
    return feats, batch.img_from_ego, batch.ego_from_past, tuple(batch.imgs.shape[-2:])


def _level_shapes(model, batch) -> list[tuple[int, int]]:
    with torch.no_grad():
        return [tuple(f.shape[-2:]) for f in model._features(batch.imgs[:, -1:])]


def layer_rows(enc: bevformer.BEVFormerEncoder, img_from_ego: torch.Tensor, image_hw: tuple[int, int],
               level_hw: list[tuple[int, int]], pairs: int, label: str, cast=nullcontext) -> list[dict[str, object]]:
    """One SCA layer's forward + backward on this geometry, old against new, and the per-frame gather."""
    sca = enc.layers[0].sca
    ref_cam, visible = enc.project_pillars(img_from_ego, image_hw)
    b, n_v, q = visible.shape[:3]
    c = enc.embed_dims
    g = torch.Generator().manual_seed(0)
    query = torch.randn(b, q, c, generator=g).requires_grad_(True)
    pos = torch.randn(b, q, c, generator=g)
    feats = [torch.randn(b * n_v, c, h, w, generator=g) for h, w in level_hw]
    views = camera_views(ref_cam, visible, enc.max_visible_cells)
    raw = RawViews(ref_cam, visible)

    def run(fn, v) -> Callable[[], None]:
        def once() -> None:
            query.grad = None
            with cast():
                out = fn(sca, query, pos, feats, v)
            out.float().square().mean().backward()
        return once

    old_s, new_s = alternate(run(old_forward, raw), run(SpatialCrossAttention.forward, views), pairs)
    seen = int(visible.any(-1).sum(-1).max())
    note = f"Q {q}, K {enc.max_visible_cells} (cap) vs {seen} (largest count), {n_v} cameras"
    gather_s = alternate(lambda: None, lambda: camera_views(ref_cam, visible, enc.max_visible_cells), pairs)[1]
    return [row(f"{label}: SCA layer forward + backward", old_s, new_s, note),
            {"part": f"{label}: per-frame gather (new, once per frame)", "pairs": pairs, "old_ms": float("nan"),
             "new_ms": 1e3 * statistics.median(gather_s), "new/old": float("nan"), "old_min_ms": float("nan"),
             "new_min_ms": 1e3 * min(gather_s), "note": ""}]


def paper_rows(pairs: int) -> list[dict[str, object]]:
    """The SCA layer at the paper's size: BEV 200 x 200 over +-51.2 m, C 256, 8 heads, one C5 level of
    448 x 800 images (14 x 25), the nuScenes-like rig, batch 1 (the weights as initialized)."""
    from pipkit.geometry import rig_img_from_ego

    enc = bevformer.BEVFormerEncoder(embed_dims=256, num_layers=1, num_levels=1)
    image_hw = (448, 800)
    rig = torch.from_numpy(rig_img_from_ego(image_hw)).float()[None]
    return layer_rows(enc, rig, image_hw, [(14, 25)], pairs, "paper size")


# ------------------------------------------------------------------------------ the rigs' visible share
NUSCENES_CALIBRATION = {  # channel -> translation (m), rotation (w, x, y, z), (f, c_x, c_y) px at 1600 x 900
    "CAM_FRONT": ((1.70079118954, 0.0159456324149, 1.51095763913),
                  (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
                  (1266.417203046554, 816.2670197447984, 491.50706579294757)),
    "CAM_FRONT_RIGHT": ((1.5508477543, -0.493404796419, 1.49574800619),
                        (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
                        (1260.8474446004698, 807.968244525554, 495.3344268742088)),
    "CAM_FRONT_LEFT": ((1.52387798135, 0.494631336551, 1.50932822144),
                       (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
                       (1272.5979470598488, 826.6154927353808, 479.75165386361925)),
    "CAM_BACK": ((0.0283260309358, 0.00345136761476, 1.57910346144),
                 (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
                 (809.2209905677063, 829.2196003259838, 481.77842384512485)),
    "CAM_BACK_LEFT": ((1.03569100218, 0.484795032713, 1.59097014818),
                      (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
                      (1256.7414812095406, 792.1125740759628, 492.7757465151356)),
    "CAM_BACK_RIGHT": ((1.0148780988, -0.480568219723, 1.56239545128),
                       (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
                       (1259.5137405846733, 807.2529053838625, 501.19579884916527)),
}
"""The nuScenes rig's calibrated_sensor records (one of its two vehicles; the other differs by fractions
of a degree), in pipkit's camera order."""


def nuscenes_rig(image_hw: tuple[int, int]) -> np.ndarray:
    """``(6, 4, 4)`` img_from_ego of :data:`NUSCENES_CALIBRATION` scaled to ``image_hw``."""
    from pyquaternion import Quaternion

    from pipkit.data.transforms import img_from_ego, scale_intrinsics

    out = []
    for translation, rotation, (f, cx, cy) in NUSCENES_CALIBRATION.values():
        ego_from_cam = np.eye(4)
        ego_from_cam[:3, :3] = Quaternion(rotation).rotation_matrix
        ego_from_cam[:3, 3] = translation
        k = scale_intrinsics(np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]), image_hw[1] / 1600, image_hw[0] / 900)
        out.append(img_from_ego(k, np.linalg.inv(ego_from_cam)))
    return np.stack(out)


def synthetic_rig(image_hw: tuple[int, int]) -> np.ndarray:
    """``(6, 4, 4)`` img_from_ego of the synthetic world's rig (:func:`pipkit.data.synth.render.camera_rig`)."""
    from pipkit.data.synth.render import camera_rig
    from pipkit.data.transforms import img_from_ego

    return np.stack([img_from_ego(c.intrinsic, np.linalg.inv(c.ego_from_cam))
                     for c in camera_rig(image_hw[1], image_hw[0])])


def largest_shares(img_from_ego: np.ndarray, enc: bevformer.BEVFormerEncoder, image_hw: tuple[int, int],
                   turns_deg: range) -> tuple[float, float]:
    """The largest share of the cells one camera sees, unturned and over the ego frame's turns by ``turns_deg``
    (``data.bev_rotation`` turns the cameras with the ego frame)."""
    best, first = 0.0, None
    for deg in turns_deg:
        yaw = math.radians(deg)
        ego_from_turned = np.eye(4)
        ego_from_turned[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        proj = torch.from_numpy(img_from_ego @ ego_from_turned).float()[None]
        share = float(enc.project_pillars(proj, image_hw)[1].any(-1).float().mean(-1).max())
        first = share if first is None else first
        best = max(best, share)
    return first, best


def share_rows() -> list[dict[str, object]]:
    grids = {  # name -> (bev_shape, bev_range_m, image_hw)
        "paper: 200 x 200, +-51.2 m, 448 x 800": ((200, 200), (-51.2, 51.2, -51.2, 51.2), (448, 800)),
        "demo: 32 x 32, +-32 m, 96 x 176": ((32, 32), (-32.0, 32.0, -32.0, 32.0), (96, 176)),
        "coarse: 12 x 16, +-51.2 m, 96 x 176": ((12, 16), (-51.2, 51.2, -51.2, 51.2), (96, 176)),
    }
    rows = []
    for grid, (shape, bev_range, image_hw) in grids.items():
        enc = bevformer.BEVFormerEncoder(embed_dims=8, num_heads=1, num_layers=1, bev_shape=shape, bev_range_m=bev_range)
        for rig_name, rig in (("synthetic", synthetic_rig), ("nuScenes", nuscenes_rig)):
            unturned, turned = largest_shares(rig(image_hw), enc, image_hw, range(0, 360, 2))
            rows.append({"grid": grid, "rig": rig_name, "largest share": unturned, "any turn": turned,
                         "default cap": enc.max_visible_share})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=12, help="old/new pairs of the demo rows (paper: a third)")
    parser.add_argument("--paper", action="store_true", help="also the SCA layer at the paper's size")
    parser.add_argument("--shares", action="store_true", help="only the rigs' largest per-camera visible share")
    args = parser.parse_args()
    torch.set_num_threads(2)
    if args.shares:
        report_table("largest share of the BEV cells one camera sees (4 pillar heights; turns of 2 deg)",
                     share_rows(), {"largest share": ".3f", "any turn": ".3f", "default cap": ".2f"})
        return
    rows = demo_rows(args.pairs)
    if args.paper:
        rows += paper_rows(max(3, args.pairs // 3))
    report_table(f"BEVFormer cross-attention, old (rebatched, a sync per layer) vs new (fixed cap): threads "
                 f"{torch.get_num_threads()}, medians over alternating pairs", rows,
                 {"old_ms": ".1f", "new_ms": ".1f", "new/old": ".3f", "old_min_ms": ".1f", "new_min_ms": ".1f"})


if __name__ == "__main__":
    main()
