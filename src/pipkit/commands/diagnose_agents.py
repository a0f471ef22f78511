"""``pipkit diagnose-agents ckpt_path=CKPT``: what a trained checkpoint perceives of each agent, against its GT.

Every sample's last-layer detections are Hungarian-matched to its GT centred inside the model's BEV
range (the loss's matching, no score threshold; the model cannot see farther), and the matched
*dynamic* agents (every class but barrier and traffic_cone) with a complete future are kept. For them
the table gives mean and median of: centre error (m; and its signed part along the GT velocity, < 0:
the box lags behind), heading error (rad, and modulo pi), velocity error (m/s), predicted and GT speed,
the norm of the predicted (sin, cos), and the final displacement (m) after ``T_f`` steps of the model's
best mode, of its highest-scored mode (what a picture shows first), of the best of its 3
highest-scored modes (the 3 a picture draws), of standing still, and of constant velocity with the
predicted and with the GT velocity, every path started at the GT centre (so perception of the position
does not enter the FDE columns). The same for the agents faster than 5 m/s, with the cosine between
predicted and GT velocity.

Below the fast agents' table: how many of them have their velocity reversed (cosine < 0) or near the
GT's direction, how often each mode scores highest (and, for a checkpoint whose loss assigns by anchor,
how often that is the score's target, the anchor nearest the GT end), and where each mode ends in the
GT frame (x along the GT velocity), medians. Read it as: ``speed_pred`` near 0 while ``cos_velocity``
is high means the direction is perceived but not the magnitude; ``|sin,cos|`` near 0 means the heading
is not perceived at all.

The data is the command's config (``experiment=demo`` unless overridden) with the checkpoint's history
length and stride; the model comes from the checkpoint. ``head.<rule>=VALUE`` sets a read-out rule
(:data:`HEAD_RULES`: the post-processing's heading from the velocity, applied here to the head's boxes,
or the pairing options of a track velocity) before the run, so a checkpoint can be diagnosed with
another rule than it was trained or post-processed with. A fixed seed picks the samples (:func:`pipkit.diagnostics.checkpoint_and_data`),
so two checkpoints see the same ones.
"""

from __future__ import annotations

import math

import torch
from omegaconf import DictConfig

from pipkit.commands.checkpoint import resolve_ckpt
from pipkit.config import KEY_FRAME_INTERVAL_S
from pipkit.errors import ConfigError
from pipkit.validation import check_choice, check_finite, check_positive_int

FAST_MPS = 5.0
SPLITS = ("train", "val")
HEAD_RULES = ("heading_from_velocity_mps", "track_gate_m", "track_min_score", "track_min_speed_mps")
"""The read-out rules a trained checkpoint can be diagnosed with (``head.<rule>``, numbers): the
post-processing's heading from the velocity, and the pairing options of a head whose velocity is a track."""


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def agent_rows(out, batch, b: int, step_s: float, bev_range_m,
               anchors_m: torch.Tensor | None = None) -> dict[str, torch.Tensor] | None:
    """Per matched dynamic agent of sample ``b`` centred inside ``bev_range_m`` with a full future: one value
    per column (``(n,)`` each; columns starting with ``_`` are per-mode detail, not tabulated). With the
    checkpoint's ``anchors_m (K, 2)`` also the mode the score is trained to pick, the anchor nearest the GT
    endpoint (in the decoder's frame). None without such an agent."""
    from pipkit.data.classes import DYNAMIC_LABELS
    from pipkit.losses.matching import match_detections
    from pipkit.models.bev.grid import inside_bev_range

    inside = inside_bev_range(batch.gt_boxes[b][:, :2], bev_range_m).nonzero()[:, 0]
    match = match_detections(out.det_logits[-1, b], out.det_boxes[-1, b], batch.gt_boxes[b][inside],
                             batch.gt_labels[b][inside])
    gt_idx = inside[match.gt_idx]
    full = batch.gt_future_valid[b][gt_idx].all(-1)
    keep = full & torch.isin(batch.gt_labels[b][gt_idx], torch.tensor(DYNAMIC_LABELS))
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
        rows.update(_mode_rows(out, batch, b, q, g, anchors_m))
    return rows


def _mode_rows(out, batch, b: int, q: torch.Tensor, g: torch.Tensor,
               anchors_m: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """The trajectory columns of :func:`agent_rows` for predictions ``q`` matched to GT ``g`` of sample ``b``."""
    from pipkit.losses.motion import FRAME_YAW_KEY, anchor_winner
    from pipkit.models.motion.frame import rotate_xy
    from pipkit.models.output import cumulate

    gt, future = batch.gt_boxes[b][g], batch.gt_future[b][g]
    start = gt[:, :2]
    paths = cumulate(out.traj[b, q], start)  # (n, K, T_f, 2)
    fde = (paths[:, :, -1] - future[:, None, -1]).norm(dim=-1)  # (n, K)
    top = out.mode_logits[b, q].argmax(-1)
    top3 = out.mode_logits[b, q].topk(min(3, fde.shape[1]), dim=-1).indices
    yaw = torch.atan2(gt[:, 8], gt[:, 7])  # the GT frame: x along the GT velocity
    ends = rotate_xy(paths[:, :, -1] - start[:, None], -yaw[:, None])  # (n, K, 2)
    rows = {"minfde_model_m": fde.min(-1).values, "fde_top_mode_m": fde.gather(1, top[:, None]).squeeze(1),
            "minfde_top3_m": fde.gather(1, top3).min(-1).values, "_top_mode": top, "_mode_fde_m": fde,
            "_mode_end_ahead_m": ends[..., 0], "_mode_end_left_m": ends[..., 1],
            "_gt_end_ahead_m": rotate_xy(future[:, -1] - start, -yaw)[:, 0]}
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
    if not rows.get("_top_mode"):
        return "\n".join(lines)
    top = torch.cat(rows["_top_mode"])
    fde, ahead, left = (torch.cat(rows[k]) for k in ("_mode_fde_m", "_mode_end_ahead_m", "_mode_end_left_m"))
    lines.append(f"highest-scored mode (count per mode): {torch.bincount(top, minlength=fde.shape[1]).tolist()}")
    if rows.get("_target_mode"):
        target = torch.cat(rows["_target_mode"])
        lines.append(f"score's target, the anchor nearest the GT end (count per mode): "
                     f"{torch.bincount(target, minlength=fde.shape[1]).tolist()}; "
                     f"highest-scored = target for {int((top == target).sum())} of {len(top)}")
    lines.append(f"GT end ahead, median: {float(torch.cat(rows['_gt_end_ahead_m']).median()):.1f} m")
    lines.append(f"{'mode':>4s} {'ahead_m':>8s} {'left_m':>8s} {'fde_m':>8s}  (medians, GT frame: x along the GT velocity)")
    for k in range(fde.shape[1]):
        lines.append(f"{k:4d} {float(ahead[:, k].median()):8.1f} {float(left[:, k].median()):8.1f} "
                     f"{float(fde[:, k].median()):8.1f}")
    return "\n".join(lines)


def table(rows: dict[str, list[torch.Tensor]], title: str) -> str:
    """Mean, median and count of every tabulated column of ``rows``, one line each, under ``title``."""
    lines = [f"{title}", f"{'column':22s} {'mean':>8s} {'median':>8s} {'n':>5s}"]
    for name, parts in rows.items():
        x = torch.cat(parts) if parts and not name.startswith("_") else torch.zeros(0)
        if len(x):
            lines.append(f"{name:22s} {float(x.mean()):8.2f} {float(x.median()):8.2f} {len(x):5d}")
    return "\n".join(lines)


def apply_head_rules(head, rules: dict) -> float | None:
    """Set the non-null ``rules`` (``{rule: value}`` of :data:`HEAD_RULES`) on a loaded det head and return
    the ``heading_from_velocity_mps`` to apply to its boxes (None: off; the post-processing's rule, which
    the head's own boxes do not follow). An unknown rule, a bad value or a pairing rule for a head whose
    velocity part is no ``track`` is a one-line ConfigError naming ``head.<rule>``."""
    heading_mps = None
    for key, value in rules.items():
        if value is None:
            continue
        check_choice("head", key, HEAD_RULES, error=ConfigError)
        name = f"head.{key}"
        value = check_finite(name, value, error=ConfigError)
        if key == "heading_from_velocity_mps":
            heading_mps = value
            continue
        track = getattr(head.velocity, "track", None)
        if not isinstance(track, dict):
            raise ConfigError(f"{name}: the checkpoint's det head has no track velocity to set it on")
        track[key.removeprefix("track_")] = value
    return heading_mps


def _collect(model, loader, samples: int, anchors_m: torch.Tensor | None, heading_mps: float | None):
    """(rows of every matched agent, rows of the fast ones, samples seen, GT boxes, GT boxes inside the grid)."""
    from pipkit.models.bev.grid import inside_bev_range
    from pipkit.models.postprocess import heading_from_velocity

    bev_range_m = model.det_head.bev_range_m
    every: dict[str, list[torch.Tensor]] = {}
    fast: dict[str, list[torch.Tensor]] = {}
    seen = gt_total = gt_inside = 0
    with torch.no_grad():
        for batch in loader:
            out = model(batch)
            if heading_mps is not None:
                out.det_boxes = heading_from_velocity(out.det_boxes, heading_mps)
            for b in range(len(batch.gt_boxes)):
                rows = agent_rows(out, batch, b, KEY_FRAME_INTERVAL_S, bev_range_m, anchors_m)
                if rows is None:
                    continue
                quick = rows["speed_gt_mps"] > FAST_MPS
                for name, value in rows.items():
                    every.setdefault(name, []).append(value)
                    fast.setdefault(name, []).append(value[quick])
            seen += len(batch.gt_boxes)
            for boxes in batch.gt_boxes:
                gt_total += len(boxes)
                gt_inside += int(inside_bev_range(boxes[:, :2], bev_range_m).sum())
            if seen >= samples:
                break
    return every, fast, seen, gt_total, gt_inside


def diagnose_agents(cfg: DictConfig) -> None:
    """``pipkit diagnose-agents ckpt_path=CKPT [split=val] [samples=40] [head.<rule>=VALUE]``: see the module
    docstring."""
    from pipkit.commands.preflight import check_overrides_match_checkpoint
    from pipkit.diagnostics import checkpoint_and_data

    split = check_choice("split", cfg.split, SPLITS, error=ConfigError)
    samples = check_positive_int("samples", cfg.samples, error=ConfigError)
    ckpt = resolve_ckpt(cfg.ckpt_path, cfg)
    run = checkpoint_and_data(ckpt, batch_size=int(cfg.data.batch_size), cfg=cfg, seed=int(cfg.seed))
    check_overrides_match_checkpoint(run.hparams, cfg, ckpt)
    heading_mps = apply_head_rules(run.model.det_head, dict(cfg.head or {}))
    every, fast, seen, gt_total, gt_inside = _collect(run.model, run.datamodule.dataloader(split, shuffle=True),
                                                      samples, run.anchors_m, heading_mps)
    if not every:
        raise ConfigError(f"split={split}: no matched dynamic agent with a complete future in {seen} samples")
    print(f"GT boxes centred inside the BEV grid: {gt_inside} of {gt_total} ({100 * gt_inside / max(1, gt_total):.0f} %)")
    print(table(every, f"matched dynamic agents, {split}, {seen} samples ({ckpt})"))
    print()
    print(table(fast, f"of them faster than {FAST_MPS:g} m/s"))
    print()
    print(mode_detail(fast))
