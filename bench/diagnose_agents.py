"""What a trained checkpoint perceives of each agent, against the GT it is matched to.

    python bench/diagnose_agents.py CKPT                        # val split, 40 samples
    python bench/diagnose_agents.py CKPT --split train --samples 80
    python bench/diagnose_agents.py CKPT --override data.num_history_frames=3
    python bench/diagnose_agents.py CKPT --head heading_from_velocity_mps=2 --head track_min_score=0.1

Every sample's last-layer detections are Hungarian-matched to its GT centred inside the model's
BEV range (the loss's matching, no score threshold; the model cannot see farther), and the matched *dynamic* agents (every class but barrier and
traffic_cone) with a complete 6 s future are kept. For them the table gives mean and median
of: centre error (m; and its signed part along the GT velocity, < 0: the box lags behind), heading error (rad, and modulo pi), velocity error (m/s), predicted and
GT speed, the norm of the predicted (sin, cos), and the final displacement (m) after
``T_f`` steps of the model's best mode, of its highest-scored mode (what a picture shows
first), of the best of its 3 highest-scored modes (the 3 a picture draws), of standing still, and of constant velocity with the
predicted and with the GT velocity, every path started at the GT centre (so perception of the
position does not enter the FDE columns). The same for the agents faster than 5 m/s, with the
cosine between predicted and GT velocity.

Below the fast agents' table: how many of them have their velocity reversed (cosine < 0) or
near the GT's direction, how often each mode scores highest (and, for a checkpoint whose loss assigns by
anchor, how often that is the score's target, the anchor nearest the GT end), and where each mode ends in the GT
frame (x along the GT velocity), medians: a mode that ends as far ahead as the GT yet far from it
is sent the wrong way by the agent's perceived velocity.

Read it as: ``speed_pred`` near 0 while ``cos_velocity`` is high means the direction is
perceived but not the magnitude (an L1 loss predicts the median speed, 0 when most similar
agents stand); ``|sin,cos|`` near 0 means the heading is not perceived at all.
The data config is composed from ``experiment=demo`` with the checkpoint's history length and
stride (a checkpoint from before 2026-12-17 14:30 UTC records no stride: 1), plus ``--override``;
the model comes from the checkpoint. ``--head KEY=VALUE`` sets a read-out rule (``HEAD_RULES``: the
post-processing's heading from the velocity, applied here to the head's boxes, which otherwise keep
the head's own heading; the pairing options of a head whose velocity part is a ``track``) before the
run, so a checkpoint can be diagnosed with another rule than it was trained or post-processed with. It also prints how many of the GT boxes it read lie inside the grid. A fixed seed picks the samples, so two checkpoints see the same ones.
"""

from __future__ import annotations

import argparse
import math

import torch

from pipkit.config import compose
from pipkit.data.classes import DYNAMIC_LABELS
from pipkit.errors import PipkitError
from pipkit.losses.matching import match_detections
from pipkit.losses.motion import FRAME_YAW_KEY, anchor_winner
from pipkit.models.bev.grid import inside_bev_range
from pipkit.models.motion.frame import rotate_xy
from pipkit.models.output import cumulate
from pipkit.models.postprocess import heading_from_velocity
from pipkit.tasks import build_datamodule, load_checkpoint_model

FAST_MPS = 5.0


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def agent_rows(out, batch, b: int, step_s: float, bev_range_m,
               anchors_m: torch.Tensor | None = None) -> dict[str, torch.Tensor] | None:
    """Per matched dynamic agent of sample ``b`` centred inside ``bev_range_m`` with a full future: one value
    per column. With the checkpoint's ``anchors_m (K, 2)`` (``loss.motion.assignment=anchor``) also the
    mode the score is trained to pick, the anchor nearest the GT endpoint (in the decoder's frame)."""
    inside = inside_bev_range(batch.gt_boxes[b][:, :2], bev_range_m).nonzero()[:, 0]
    match = match_detections(out.det_logits[-1, b], out.det_boxes[-1, b], batch.gt_boxes[b][inside],
                             batch.gt_labels[b][inside])
    gt_idx = inside[match.gt_idx]
    labels = batch.gt_labels[b][gt_idx]
    full = batch.gt_future_valid[b][gt_idx].all(-1)
    dynamic = torch.isin(labels, torch.tensor(DYNAMIC_LABELS))
    keep = full & dynamic
    if not keep.any():
        return None
    q, g = match.pred_idx[keep], gt_idx[keep]
    pred, gt = out.det_boxes[-1, b, q], batch.gt_boxes[b][g]
    start, future = gt[:, :2], batch.gt_future[b][g]
    horizon_s = step_s * future.shape[1]
    heading_err = _wrap(torch.atan2(pred[:, 6], pred[:, 7]) - gt[:, 6]).abs()
    rows = {
        "centre_err_m": (pred[:, :2] - gt[:, :2]).norm(dim=-1),
        "centre_err_along_motion_m": ((pred[:, :2] - gt[:, :2]) * _unit(gt[:, 7:9])).sum(-1),
        "heading_err_rad": heading_err,
        "heading_err_mod_pi": torch.minimum(heading_err, math.pi - heading_err),
        "|sin,cos|": pred[:, 6:8].norm(dim=-1),
        "velocity_err_mps": (pred[:, 8:10] - gt[:, 7:9]).norm(dim=-1),
        "speed_pred_mps": pred[:, 8:10].norm(dim=-1),
        "speed_gt_mps": gt[:, 7:9].norm(dim=-1),
        "cos_velocity": torch.nn.functional.cosine_similarity(pred[:, 8:10], gt[:, 7:9], dim=-1),
        "fde_stand_m": (future[:, -1] - start).norm(dim=-1),
        "fde_cv_pred_m": (start + pred[:, 8:10] * horizon_s - future[:, -1]).norm(dim=-1),
        "fde_cv_gt_m": (start + gt[:, 7:9] * horizon_s - future[:, -1]).norm(dim=-1),
    }
    if out.traj is not None:
        paths = cumulate(out.traj[b, q], start)  # (n, K, T_f, 2)
        fde = (paths[:, :, -1] - future[:, None, -1]).norm(dim=-1)  # (n, K)
        rows["minfde_model_m"] = fde.min(-1).values
        top = out.mode_logits[b, q].argmax(-1)
        rows["fde_top_mode_m"] = fde.gather(1, top[:, None]).squeeze(1)
        top3 = out.mode_logits[b, q].topk(min(3, fde.shape[1]), dim=-1).indices
        rows["minfde_top3_m"] = fde.gather(1, top3).min(-1).values
        # per-mode detail ("_" columns: not in the tables), in the GT frame: x along the GT velocity
        yaw = torch.atan2(gt[:, 8], gt[:, 7])
        ends = rotate_xy(paths[:, :, -1] - start[:, None], -yaw[:, None])  # (n, K, 2)
        rows["_top_mode"], rows["_mode_fde_m"] = top, fde
        rows["_mode_end_ahead_m"], rows["_mode_end_left_m"] = ends[..., 0], ends[..., 1]
        rows["_gt_end_ahead_m"] = rotate_xy(future[:, -1] - start, -yaw)[:, 0]
        if anchors_m is not None:
            frame_yaw = out.extras.get(FRAME_YAW_KEY)
            target, _ = anchor_winner(anchors_m, start, future, batch.gt_future_valid[b][g],
                                      None if frame_yaw is None else frame_yaw[b, q])
            rows["_target_mode"] = target
    return rows


def mode_detail(rows: dict[str, list[torch.Tensor]]) -> str:
    """For the agents of ``rows`` (the fast ones): how their velocity's direction is spread, which mode
    scores highest, and where each mode ends in the GT frame (ahead / to the left, medians)."""
    cos = torch.cat(rows["cos_velocity"])
    lines = [f"velocity cosine to the GT: < 0 (reversed) {int((cos < 0).sum())}, < 0.7 {int((cos < 0.7).sum())}, "
             f"> 0.9 {int((cos > 0.9).sum())} of {len(cos)}"]
    if "_top_mode" not in rows or not rows["_top_mode"]:
        return "\n".join(lines)
    top = torch.cat(rows["_top_mode"])
    fde, ahead, left = (torch.cat(rows[k]) for k in ("_mode_fde_m", "_mode_end_ahead_m", "_mode_end_left_m"))
    lines.append(f"highest-scored mode (count per mode): {torch.bincount(top, minlength=fde.shape[1]).tolist()}")
    if rows.get("_target_mode"):
        target = torch.cat(rows["_target_mode"])
        lines.append(f"score's target, the anchor nearest the GT end (count per mode): "
                     f"{torch.bincount(target, minlength=fde.shape[1]).tolist()}; "
                     f"highest-scored = target for {int((top == target).sum())} of {len(top)}")
    lines.append(f"GT end ahead, median: {torch.cat(rows['_gt_end_ahead_m']).median().item():.1f} m")
    lines.append(f"{'mode':>4s} {'ahead_m':>8s} {'left_m':>8s} {'fde_m':>8s}  (medians, GT frame: x along the GT velocity)")
    for k in range(fde.shape[1]):
        lines.append(f"{k:4d} {ahead[:, k].median().item():8.1f} {left[:, k].median().item():8.1f} "
                     f"{fde[:, k].median().item():8.1f}")
    return "\n".join(lines)


def table(rows: dict[str, list[torch.Tensor]], title: str) -> str:
    lines = [f"{title}", f"{'column':22s} {'mean':>8s} {'median':>8s} {'n':>5s}"]
    for name, parts in rows.items():
        if name.startswith("_"):
            continue
        x = torch.cat(parts) if parts else torch.zeros(0)
        if len(x):
            lines.append(f"{name:22s} {x.mean().item():8.2f} {x.median().item():8.2f} {len(x):5d}")
    return "\n".join(lines)


# the read-out rules that a trained checkpoint can be diagnosed with, and their types
HEAD_RULES = {"heading_from_velocity_mps": float, "track_gate_m": float, "track_min_score": float,
              "track_min_speed_mps": float}


def apply_head_rules(head, items: list[str]) -> float | None:
    """Set ``--head KEY=VALUE`` read-out rules on a loaded det head (see HEAD_RULES) and return the
    ``heading_from_velocity_mps`` to apply to its boxes (None: off); an unknown key or a bad value exits
    with a one-line error."""
    heading_mps = None
    for item in items:
        key, _, value = item.partition("=")
        kind = HEAD_RULES.get(key)
        if kind is None or not value:
            raise SystemExit(f"diagnose_agents: --head {item!r}: expected KEY=VALUE with KEY one of {', '.join(HEAD_RULES)}")
        try:
            parsed = None if value.lower() in ("null", "none") else kind(value)
        except ValueError:
            raise SystemExit(f"diagnose_agents: --head {item!r}: {value!r} is not a number") from None
        if key == "heading_from_velocity_mps":
            heading_mps = parsed
        elif not hasattr(head.velocity, "track"):
            raise SystemExit(f"diagnose_agents: --head {item!r} needs a det head whose velocity part is a track")
        else:
            head.velocity.track[key.removeprefix("track_")] = parsed
    return heading_mps


def checkpoint_and_data(ckpt: str, overrides: list[str], batch_size: int):
    """(the checkpoint's model in eval mode, the set-up ``experiment=demo`` data module with the
    model's history length and stride, then ``overrides``, and the checkpoint's endpoint anchors
    ``(K, 2)`` or None where its loss does not assign by anchor), on 2 threads, with the
    sample-picking seed fixed."""
    torch.set_num_threads(2)
    model, _, hparams = load_checkpoint_model(ckpt)
    own = [f"data.num_history_frames={model.num_history_frames}", f"data.history_stride={model.history_stride}"]
    cfg = compose("train", ["experiment=demo", "data.num_workers=0", f"data.batch_size={batch_size}", *own,
                            *overrides])
    dm = build_datamodule(cfg)
    dm.setup("fit")
    torch.manual_seed(0)
    motion = dict((hparams.get("loss") or {}).get("motion") or {})
    anchors = motion.get("anchors_m") if motion.get("assignment") == "anchor" else None
    return model, dm, None if anchors is None else torch.tensor(anchors, dtype=torch.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--samples", type=int, default=40)
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    parser.add_argument("--head", action="append", default=[], metavar="KEY=VALUE",
                        help=f"a det-head read-out rule to diagnose the checkpoint with (repeatable): {', '.join(HEAD_RULES)}")
    args = parser.parse_args()
    model, dm, anchors = checkpoint_and_data(args.ckpt, args.override, batch_size=2)
    heading_mps = apply_head_rules(model.det_head, args.head)
    loader = dm.dataloader(args.split, shuffle=True)
    step_s = 0.5
    every: dict[str, list[torch.Tensor]] = {}
    fast: dict[str, list[torch.Tensor]] = {}
    seen = gt_total = gt_inside = 0
    with torch.no_grad():
        for batch in loader:
            out = model(batch)
            if heading_mps is not None:
                out.det_boxes = heading_from_velocity(out.det_boxes, heading_mps)
            for b in range(len(batch.gt_boxes)):
                rows = agent_rows(out, batch, b, step_s, model.det_head.bev_range_m, anchors)
                if rows is None:
                    continue
                quick = rows["speed_gt_mps"] > FAST_MPS
                for name, value in rows.items():
                    every.setdefault(name, []).append(value)
                    fast.setdefault(name, []).append(value[quick])
            seen += len(batch.gt_boxes)
            for g in batch.gt_boxes:
                gt_total += len(g)
                gt_inside += int(inside_bev_range(g[:, :2], model.det_head.bev_range_m).sum())
            if seen >= args.samples:
                break
    share = gt_inside / max(1, gt_total)
    print(f"GT boxes centred inside the BEV grid: {gt_inside} of {gt_total} ({100 * share:.0f} %)")
    print(table(every, f"matched dynamic agents, {args.split}, {seen} samples ({args.ckpt})"))
    print()
    print(table(fast, f"of them faster than {FAST_MPS:g} m/s"))
    print()
    print(mode_detail(fast))


if __name__ == "__main__":
    try:
        main()
    except PipkitError as exc:  # a wrong checkpoint or option: one line, no traceback
        raise SystemExit(f"diagnose_agents: {exc}") from None
