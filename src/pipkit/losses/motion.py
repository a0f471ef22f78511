"""Winner-take-all motion loss of the trajectory decoder.

For every GT agent of a dynamic class (:data:`pipkit.data.classes.DYNAMIC_LABELS`) that the
detection loss matched to a query (the last layer's assignment):

- GT per-step offsets start at the GT box centre: ``off_t = pos_t - pos_{t-1}`` with
  ``pos_{-1}`` = the centre; ``off_t`` is valid only where both ends are (the centre always is).
- The winner (``assignment="fde"``, PIP's) is the mode with the smallest final displacement:
  each mode's offsets are cumulated from the GT centre (so detection error does not pick the
  mode) and compared with the GT position at the agent's last valid step. The average
  displacement plays no part.
- ``assignment="anchor"`` (MultiPath / MTR's intention points): the winner is fixed by the GT
  alone, the mode k whose endpoint anchor ``anchors_m[k]`` (metres from the centre, ego-frame
  axes, at the last future step) is nearest the GT displacement, each anchor scaled to the
  agent's last valid step (a straight line at constant speed). The target of ``mode_cls`` then
  does not move with the modes, so the score cannot chase its own regression; mode k learns
  the futures that end near its anchor. ``pipkit anchors`` clusters them from a split.
  With ``anchor_frame="agent"`` the anchors are in each agent's frame (x along the way it moves)
  and the GT displacement is rotated into the frame the decoder predicts in (its
  ``agent_frame_yaw_rad`` output, :mod:`pipkit.models.motion.frame`) before the nearest anchor
  is taken, so mode k means the same manoeuvre for every agent whichever way it heads.
- ``mot_reg``: L1 (summed over x, y) between the winner's offsets and the GT offsets, summed
  over valid offset steps of all agents and divided by the number of valid offset steps.
- ``mode_cls``: cross-entropy of ``mode_logits`` toward the winner, summed over agents with
  at least one valid future step and divided by their number.

No matched dynamic agent -> both terms are 0 with a graph to the inputs (finite, no NaN).
Under DDP both counts are the mean over ranks (:func:`pipkit.losses.normalize.global_count`),
so every agent weighs the same whichever rank holds it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from pipkit.data.classes import DYNAMIC_LABELS
from pipkit.data.types import Batch
from pipkit.losses.normalize import global_count
from pipkit.models.motion.frame import FRAMES, rotate_xy
from pipkit.validation import check_choice


@dataclass
class MatchedAgents:
    """Matched dynamic agents of all samples, concatenated (N of them).

    Attributes:
        traj: ``(N, K, T_f, 2)`` predicted offsets of the matched queries.
        mode_logits: ``(N, K)``.
        centre: ``(N, 2)`` GT box centres.
        future: ``(N, T_f, 2)`` GT absolute future positions.
        valid: ``(N, T_f)`` bool, GT step exists.
        batch_idx, query_idx: ``(N,)`` which sample and agent query each row came from.
        extras: the decoder's extra outputs ``(B, N_A, ...)`` gathered to ``(N, ...)``.
    """

    traj: torch.Tensor
    mode_logits: torch.Tensor
    centre: torch.Tensor
    future: torch.Tensor
    valid: torch.Tensor
    batch_idx: torch.Tensor | None = None
    query_idx: torch.Tensor | None = None
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


def gather_matched(
    traj: torch.Tensor,
    mode_logits: torch.Tensor,
    assignment: Sequence[tuple[torch.Tensor, torch.Tensor]],
    gt_boxes: Sequence[torch.Tensor],
    gt_labels: Sequence[torch.Tensor],
    gt_future: Sequence[torch.Tensor],
    gt_future_valid: Sequence[torch.Tensor],
    dynamic_labels: Sequence[int] = DYNAMIC_LABELS,
    extras: Mapping[str, torch.Tensor] | None = None,
) -> MatchedAgents:
    """Concatenate the matched dynamic agents of the B samples (the only loop is over samples).

    Args:
        traj: ``(B, N_A, K, T_f, 2)``; mode_logits: ``(B, N_A, K)``.
        assignment: per sample ``(pred_idx (P_b,), gt_idx (P_b,))`` long tensors.
        gt_boxes, gt_labels, gt_future, gt_future_valid: per sample ``(M_b, 9)``, ``(M_b,)``,
            ``(M_b, T_f, 2)``, ``(M_b, T_f)``.
        extras: decoder tensors ``(B, N_A, ...)`` to gather as well.
    """
    if len(assignment) != traj.shape[0]:
        raise ValueError(f"motion loss: {len(assignment)} assignments for a batch of {traj.shape[0]}")
    device = traj.device
    dyn = torch.as_tensor(list(dynamic_labels), dtype=torch.long, device=device)
    b_idx, q_idx, centres, futures, valids = [], [], [], [], []
    for b, (pred_idx, gt_idx) in enumerate(assignment):
        pred_idx = pred_idx.to(device=device, dtype=torch.long)
        gt_idx = gt_idx.to(device=device, dtype=torch.long)
        if gt_future[b].dim() != 3 or gt_future[b].shape[1:] != traj.shape[-2:]:
            raise ValueError(
                f"motion loss: sample {b} gt_future is {tuple(gt_future[b].shape)}, the decoder predicts "
                f"T_f x 2 = {tuple(traj.shape[-2:])}"
            )
        keep = torch.isin(gt_labels[b].to(device)[gt_idx], dyn)
        pred_idx, gt_idx = pred_idx[keep], gt_idx[keep]
        b_idx.append(torch.full_like(pred_idx, b))
        q_idx.append(pred_idx)
        centres.append(gt_boxes[b].to(device)[gt_idx, :2])
        futures.append(gt_future[b].to(device)[gt_idx])
        valids.append(gt_future_valid[b].to(device)[gt_idx].to(torch.bool))
    bi, qi = torch.cat(b_idx), torch.cat(q_idx)
    future = torch.cat(futures).to(traj.dtype).reshape(-1, *traj.shape[-2:])
    return MatchedAgents(
        traj=traj[bi, qi],
        mode_logits=mode_logits[bi, qi],
        centre=torch.cat(centres).to(traj.dtype).reshape(-1, 2),
        future=future,
        valid=torch.cat(valids).reshape(future.shape[:2]),
        batch_idx=bi,
        query_idx=qi,
        extras={k: v[bi, qi] for k, v in (extras or {}).items()},
    )


def gt_offsets(centre: torch.Tensor, future: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GT per-step offsets from the box centre.

    Args:
        centre: ``(N, 2)``; future: ``(N, T_f, 2)``; valid: ``(N, T_f)`` bool.

    Returns:
        ``offsets (N, T_f, 2)`` and ``offset_valid (N, T_f)`` (both ends valid).
    """
    prev = torch.cat([centre[:, None], future[:, :-1]], dim=1)
    prev_valid = torch.cat([torch.ones_like(valid[:, :1]), valid[:, :-1]], dim=1)
    return future - prev, valid & prev_valid


def last_valid_displacement(
    centre: torch.Tensor, future: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``last (N,)`` index of each agent's last valid step (0 where none is) and ``(N, 2)`` its GT
    position there minus the centre; centre ``(N, 2)``, future ``(N, T_f, 2)``, valid ``(N, T_f)``."""
    steps = torch.arange(1, valid.shape[1] + 1, device=valid.device)
    last = (valid.long() * steps).argmax(dim=1)
    rows = torch.arange(valid.shape[0], device=valid.device)
    return last, (future - centre[:, None])[rows, last]


def fde_winner(
    traj: torch.Tensor, centre: torch.Tensor, future: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The mode with the smallest displacement at each agent's last valid step.

    Args:
        traj: ``(N, K, T_f, 2)`` offsets; centre ``(N, 2)``; future ``(N, T_f, 2)``; valid ``(N, T_f)``.

    Returns:
        ``winner (N,)`` long and ``has_target (N,)`` bool (the agent has a valid step; the
        winner of one without is 0 and meaningless).
    """
    last, gt_last = last_valid_displacement(centre, future, valid)
    with torch.no_grad():
        pred_rel = traj.detach().cumsum(dim=2)  # (N, K, T_f, 2) relative to the GT centre
        rows = torch.arange(traj.shape[0], device=traj.device)
        pred_last = pred_rel[rows, :, last]  # (N, K, 2)
        fde = (pred_last - gt_last[:, None]).norm(dim=-1)  # (N, K)
        winner = fde.argmin(dim=1) if fde.shape[1] > 0 else torch.zeros_like(last)
    return winner, valid.any(dim=1)


def anchor_winner(
    anchors_m: torch.Tensor, centre: torch.Tensor, future: torch.Tensor, valid: torch.Tensor,
    frame_yaw_rad: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The mode whose endpoint anchor, scaled to each agent's last valid step, is nearest its GT there.

    Args:
        anchors_m: ``(K, 2)`` displacement from the centre at the last of the T_f steps (metres,
            ego-frame axes, or agent-frame axes with ``frame_yaw_rad``); at step t (0-based)
            anchor k stands at ``anchors_m[k] * (t + 1) / T_f``.
        centre: ``(N, 2)``; future: ``(N, T_f, 2)``; valid: ``(N, T_f)`` bool.
        frame_yaw_rad: ``(N,)`` yaw of each agent's frame (ego frame): the GT displacement is
            rotated by minus it before it is compared with the anchors. None: ego axes.

    Returns:
        ``winner (N,)`` long and ``has_target (N,)`` bool, as :func:`fde_winner`.
    """
    last, gt_last = last_valid_displacement(centre, future, valid)
    if frame_yaw_rad is not None:
        gt_last = rotate_xy(gt_last, -frame_yaw_rad.to(gt_last))
    fraction = ((last + 1).to(future.dtype) / valid.shape[1])[:, None, None]  # (N, 1, 1)
    anchors = anchors_m.to(device=future.device, dtype=future.dtype)[None] * fraction  # (N, K, 2)
    winner = (anchors - gt_last[:, None]).norm(dim=-1).argmin(dim=1)
    return winner, valid.any(dim=1)


ASSIGNMENTS = ("fde", "anchor")
"""How the winner-take-all loss picks each agent's winning mode (see the module docstring)."""
ANCHOR_FRAMES = FRAMES
"""The axes of ``anchors_m`` (see the module docstring)."""
FRAME_YAW_KEY = "agent_frame_yaw_rad"
"""The decoder output ``(B, N_A)`` that ``anchor_frame="agent"`` rotates the GT by."""


def check_mode_assignment(mode_assignment: str, anchors_m: torch.Tensor | None, num_modes: int) -> None:
    """ValueError unless ``mode_assignment`` is one of :data:`ASSIGNMENTS` and, for ``"anchor"``,
    ``anchors_m`` is ``(num_modes, 2)`` and finite."""
    check_choice("mode_assignment", mode_assignment, ASSIGNMENTS)
    if mode_assignment == "anchor":
        shape = None if anchors_m is None else tuple(anchors_m.shape)
        if shape != (num_modes, 2) or not bool(torch.isfinite(anchors_m).all()):
            raise ValueError(f"anchor assignment needs {num_modes} finite [x, y] anchors (shape ({num_modes}, 2)), "
                             f"got shape {shape}")


def winner_take_all_loss(
    traj: torch.Tensor,
    mode_logits: torch.Tensor,
    assignment: Sequence[tuple[torch.Tensor, torch.Tensor]],
    gt_boxes: Sequence[torch.Tensor],
    gt_labels: Sequence[torch.Tensor],
    gt_future: Sequence[torch.Tensor],
    gt_future_valid: Sequence[torch.Tensor],
    dynamic_labels: Sequence[int] = DYNAMIC_LABELS,
    mode_assignment: str = "fde",
    anchors_m: torch.Tensor | None = None,
    frame_yaw_rad: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """``{"mot_reg", "mode_cls"}`` scalars; see the module docstring and :func:`gather_matched` for shapes.

    ``mode_assignment``: one of :data:`ASSIGNMENTS`; ``"anchor"`` needs ``anchors_m (K, 2)``.
    ``frame_yaw_rad``: ``(B, N_A)`` each query's agent-frame yaw, for anchors in the agent frame."""
    extras = {FRAME_YAW_KEY: frame_yaw_rad} if frame_yaw_rad is not None else None
    m = gather_matched(traj, mode_logits, assignment, gt_boxes, gt_labels, gt_future, gt_future_valid, dynamic_labels,
                       extras)
    pred = m.traj.float()
    centre, future = m.centre.float(), m.future.float()
    off, off_valid = gt_offsets(centre, future, m.valid)
    check_mode_assignment(mode_assignment, anchors_m, pred.shape[1])
    if mode_assignment == "anchor":
        winner, has_target = anchor_winner(anchors_m, centre, future, m.valid, m.extras.get(FRAME_YAW_KEY))
    else:
        winner, has_target = fde_winner(pred, centre, future, m.valid)
    rows = torch.arange(pred.shape[0], device=pred.device)
    best = pred[rows, winner]  # (N, T_f, 2)
    l1 = (best - off).abs().sum(dim=-1) * off_valid.to(best.dtype)  # (N, T_f)
    mot_reg = l1.sum() / global_count(off_valid.sum()).to(best.dtype)
    ce = F.cross_entropy(m.mode_logits.float(), winner, reduction="none") * has_target.to(best.dtype)
    mode_cls = ce.sum() / global_count(has_target.sum()).to(best.dtype)
    return {"mot_reg": mot_reg, "mode_cls": mode_cls}


def motion_loss(
    traj: torch.Tensor,
    mode_logits: torch.Tensor,
    assignment: Sequence[tuple[torch.Tensor, torch.Tensor]],
    batch: Batch,
    dynamic_labels: Sequence[int] = DYNAMIC_LABELS,
    decoder: nn.Module | None = None,
    extras: Mapping[str, torch.Tensor] | None = None,
    mode_assignment: str = "fde",
    anchors_m: torch.Tensor | None = None,
    anchor_frame: str = "ego",
) -> dict[str, torch.Tensor]:
    """:func:`winner_take_all_loss` with the GT taken from a :class:`~pipkit.data.types.Batch`,
    plus the decoder's own terms (:meth:`pipkit.bases.TrajDecoder.loss`) when it has any.

    Args:
        traj: ``(B, N_A, K, T_f, 2)`` decoder offsets; mode_logits: ``(B, N_A, K)``.
        assignment: the det loss's last-layer matching, per sample ``(pred_idx, gt_idx)``.
        batch: holds ``gt_boxes``, ``gt_labels``, ``gt_future``, ``gt_future_valid``.
        decoder: the trajectory decoder; extras: its extra outputs ``(B, N_A, ...)``.
        mode_assignment, anchors_m: see :func:`winner_take_all_loss`.
        anchor_frame: one of :data:`ANCHOR_FRAMES`; ``"agent"`` reads the frame from
            ``extras[FRAME_YAW_KEY]`` (a decoder with ``agent_frame``).
    """
    check_choice("anchor_frame", anchor_frame, ANCHOR_FRAMES)
    frame_yaw = None
    if anchor_frame == "agent":
        if extras is None or FRAME_YAW_KEY not in extras:
            raise ValueError(f"anchor_frame='agent' needs the decoder output {FRAME_YAW_KEY!r} "
                             "(model.traj_decoder.agent_frame=true)")
        frame_yaw = extras[FRAME_YAW_KEY]
    terms = winner_take_all_loss(
        traj, mode_logits, assignment, batch.gt_boxes, batch.gt_labels, batch.gt_future, batch.gt_future_valid,
        dynamic_labels, mode_assignment, anchors_m, frame_yaw,
    )
    if decoder is not None and getattr(decoder, "loss_terms", ()):
        matched = gather_matched(traj, mode_logits, assignment, batch.gt_boxes, batch.gt_labels, batch.gt_future,
                                 batch.gt_future_valid, dynamic_labels, extras)
        own = decoder.loss(matched)
        missing = sorted(set(decoder.loss_terms) - set(own))
        if missing:
            raise ValueError(f"{type(decoder).__name__}.loss() did not return its terms {missing}")
        terms.update({k: own[k] for k in decoder.loss_terms})
    return terms
