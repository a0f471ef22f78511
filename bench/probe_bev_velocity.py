"""Does a checkpoint's BEV carry the agents' velocity? Small probes trained on frozen BEVs.

    python bench/probe_bev_velocity.py CKPT
    python bench/probe_bev_velocity.py CKPT --train-samples 240 --override data.num_history_frames=3

The checkpoint's ``bevformer`` encoder is run (no gradients) on train and val samples; for
each sample it keeps the current frame's BEV (after any temporal fusion), the last layer's
output before fusion and the previous frame's BEV aligned to the current ego frame. Small
heads are then trained to regress each GT agent's velocity (m/s, ego frame) at its centre
cell, and scored on val:

- ``zero``: predicts 0 (the level a head that learned nothing reaches);
- ``own_map``: the checkpoint's own dense velocity map (``model.det_head.dense_velocity``);
- ``current``: two 3x3 convs on the encoder's output BEV (what the det head sees);
- ``concat``: the same on concat(current layer output, aligned previous BEV);
- ``fusion``: the model's own path, trained from scratch: ``temporal_conv_layers=3`` fusion of
  (layer output, aligned previous BEV) added to the layer output, then the ``dense_velocity`` head;
- ``corr``: a correlation volume between the two (1x1 projections, displacements within
  +-``--radius`` cells) plus the current BEV, then the convs.

If ``concat`` or ``corr`` beat ``zero`` clearly on val while the checkpoint's own velocity
outputs sit at 0, the BEV carries the motion and the training does not reach it; if
no probe beats ``zero``, the BEV does not carry it.
"""

from __future__ import annotations

import argparse
import math

import torch
import torch.nn.functional as F
from diagnose_agents import checkpoint_and_data  # bench/ is on sys.path when a script there runs
from torch import nn

from pipkit.data.classes import DYNAMIC_LABELS
from pipkit.losses.heatmap import centre_cells
from pipkit.models.bev.bevformer import temporal_fusion_convs

FAST_MPS = 5.0


def collect(model, loader, samples: int) -> dict[str, torch.Tensor]:
    """Frozen BEVs and the velocity targets at GT centre cells of ``samples`` samples."""
    enc = model.bev_encoder
    seen: dict[str, torch.Tensor] = {}
    pre = enc.layers[0].register_forward_pre_hook(lambda m, args: seen.__setitem__("prev", args[2]))
    post = enc.layers[-1].register_forward_hook(lambda m, args, out: seen.__setitem__("layer", out))
    h, w = enc.bev_shape
    cur, lay, prv, idx, vel, own = [], [], [], [], [], []
    velocity = getattr(model.det_head, "velocity", None)
    # the conv head of a dense velocity map (a cost volume's is no conv over the BEVs)
    head = getattr(velocity, "map_head", None) if type(velocity).__name__ == "DenseVelocityMap" else None
    n = 0
    try:
        with torch.no_grad():
            for batch in loader:
                seen.clear()
                bev, history, _ = model.encode_with_history(batch)
                layer = seen["layer"].transpose(1, 2).reshape(bev.shape)
                prev = seen.get("prev")
                prev = layer if prev is None else prev.transpose(1, 2).reshape(bev.shape)
                if head is not None:
                    own.append(velocity(bev, history if velocity.needs_history_bev else None).velocity_mps)
                for b in range(bev.shape[0]):
                    boxes, labels = batch.gt_boxes[b], batch.gt_labels[b]
                    cell, inside = centre_cells(boxes[:, :2], (h, w), enc.bev_range_m)
                    keep = inside & torch.isin(labels, torch.tensor(DYNAMIC_LABELS))
                    k = len(cur)
                    cur.append(bev[b])
                    lay.append(layer[b])
                    prv.append(prev[b])
                    idx.append(torch.stack([torch.full_like(cell[keep, 0], k), cell[keep, 0], cell[keep, 1]], -1))
                    vel.append(boxes[keep, 7:9])
                n += bev.shape[0]
                if n >= samples:
                    break
    finally:
        pre.remove()
        post.remove()
    out = {"current": torch.stack(cur), "layer": torch.stack(lay), "prev": torch.stack(prv),
           "idx": torch.cat(idx), "vel": torch.cat(vel)}
    if own:
        out["own"] = torch.cat(own)[: len(cur)]
    return out


class Probe(nn.Module):
    def __init__(self, kind: str, c: int, radius: int, hidden: int = 64) -> None:
        super().__init__()
        self.kind, self.radius = kind, radius
        if kind == "fusion":  # the model's own path: zero-init BEVDet4D fusion, then the dense-velocity head
            self.fusion = temporal_fusion_convs(c, 3)
            self.head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(math.gcd(32, c), c), nn.ReLU(),
                                      nn.Conv2d(c, 2, 1))
            return
        if kind == "corr":
            self.q, self.k = nn.Conv2d(c, 32, 1), nn.Conv2d(c, 32, 1)
            c_in = c + (2 * radius + 1) ** 2
        else:
            c_in = 2 * c if kind == "concat" else c
        self.head = nn.Sequential(nn.Conv2d(c_in, hidden, 3, padding=1), nn.ReLU(),
                                  nn.Conv2d(hidden, hidden, 3, padding=2, dilation=2), nn.ReLU(),
                                  nn.Conv2d(hidden, 2, 1))

    def forward(self, d: dict[str, torch.Tensor], sel: torch.Tensor) -> torch.Tensor:
        if self.kind == "fusion":
            layer = d["layer"][sel]
            x = layer + self.fusion(torch.cat([layer, d["prev"][sel]], 1))
        elif self.kind == "current":
            x = d["current"][sel]
        elif self.kind == "concat":
            x = torch.cat([d["layer"][sel], d["prev"][sel]], 1)
        else:
            x = torch.cat([d["current"][sel], correlation(self.q(d["layer"][sel]), self.k(d["prev"][sel]),
                                                          self.radius)], 1)
        return self.head(x)


def correlation(a: torch.Tensor, b: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, C, H, W) x2 -> (B, (2r+1)^2, H, W): <a(p), b(p + d)> / sqrt(C) for every displacement d."""
    h, w = a.shape[-2:]
    pad = F.pad(b, (radius,) * 4)
    out = [(a * pad[..., i:i + h, j:j + w]).sum(1) for i in range(2 * radius + 1) for j in range(2 * radius + 1)]
    return torch.stack(out, 1) / a.shape[1] ** 0.5


def fit(kind: str, train: dict, val: dict, args: argparse.Namespace) -> dict[str, float]:
    torch.manual_seed(0)
    c = train["current"].shape[1]
    probe = Probe(kind, c, args.radius)
    opt = torch.optim.Adam(probe.parameters(), lr=args.lr)
    n = train["current"].shape[0]
    for _ in range(args.steps):
        sel = torch.randperm(n)[: args.batch]
        loss = _loss(probe, train, sel)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return score(lambda s: _predict(probe, val, s), val)


def _gather(pred: torch.Tensor, d: dict, sel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    where = torch.full((d["current"].shape[0],), -1, dtype=torch.long)
    where[sel] = torch.arange(len(sel))
    rows = where[d["idx"][:, 0]]
    ok = rows >= 0
    i = d["idx"][ok]
    return pred[rows[ok], :, i[:, 1], i[:, 2]], d["vel"][ok]


def _loss(probe: Probe, d: dict, sel: torch.Tensor) -> torch.Tensor:
    p, t = _gather(probe(d, sel), d, sel)
    return (p - t).abs().sum(-1).mean() if len(t) else p.sum() * 0


def _predict(probe: Probe, d: dict, sel: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return probe(d, sel)


def score(predict, d: dict) -> dict[str, float]:
    sel = torch.arange(d["current"].shape[0])
    p, t = _gather(predict(sel), d, sel)
    fast = t.norm(dim=-1) > FAST_MPS
    cos = F.cosine_similarity(p[fast], t[fast], dim=-1)
    return {"l1_mps": (p - t).abs().sum(-1).mean().item(), "err_mps": (p - t).norm(dim=-1).mean().item(),
            "fast_err_mps": (p[fast] - t[fast]).norm(dim=-1).mean().item(),
            "fast_speed_pred": p[fast].norm(dim=-1).mean().item(), "fast_speed_gt": t[fast].norm(dim=-1).mean().item(),
            "fast_cos": cos.mean().item() if len(cos) else float("nan"), "n": float(len(t)), "n_fast": float(fast.sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--train-samples", type=int, default=200)
    parser.add_argument("--val-samples", type=int, default=60)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--batch", type=int, default=16, help="samples per probe step")
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--radius", type=int, default=3)
    parser.add_argument("--probes", nargs="+", default=["current", "concat", "corr", "fusion"],
                        choices=["current", "concat", "corr", "fusion"])
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    model, dm, _ = checkpoint_and_data(args.ckpt, args.override, batch_size=4)
    train = collect(model, dm.dataloader("train", shuffle=True), args.train_samples)
    val = collect(model, dm.dataloader("val", shuffle=True), args.val_samples)
    rows = {"zero": score(lambda s: torch.zeros(len(s), 2, *val["current"].shape[-2:]), val)}
    if "own" in val:
        rows["own_map"] = score(lambda s: val["own"][s], val)
    for kind in args.probes:
        rows[kind] = fit(kind, train, val, args)
    cols = list(rows["zero"])
    print(f"velocity probes on frozen BEVs of {args.ckpt} (val; fast = GT speed > {FAST_MPS:g} m/s)")
    print(f"{'probe':8s} " + " ".join(f"{c:>15s}" for c in cols))
    for name, r in rows.items():
        print(f"{name:8s} " + " ".join(f"{r[c]:15.2f}" for c in cols))


if __name__ == "__main__":
    main()
