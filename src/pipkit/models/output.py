"""What the PIP model returns (DESIGN.md, "Model contract").

Per-layer fields carry a leading L (decoder layers; the last is used at inference).
Boxes are ``(x, y, z, w, l, h, sin, cos, vx, vy)``: centre and size in metres, heading as
sin/cos, velocity in m/s, all in the current ego frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import torch


@dataclass(frozen=True)
class BEVStream:
    """The encoder state one frame leaves for the next in streaming inference
    (:meth:`pipkit.models.pip.PIP.forward` takes it as ``stream`` and returns the next in
    :attr:`PIPOutput.stream`).

    Attributes:
        bev: ``(B, C, H_bev, W_bev)`` each sample's BEV before temporal fusion, in its own ego frame
            (:attr:`pipkit.bases.BEVStep.state`). The pose that carries it into the next frame is that
            frame's ``ego_from_past[:, -2]``, so the state must be the frame the next sample's history
            names before the current one (``meta["frame_tokens"][-2]``); the caller keys it by token.
    """

    bev: torch.Tensor


@dataclass
class PIPOutput:
    """Raw outputs of one forward pass.

    Attributes:
        det_logits: ``(L_det, B, N_A, 10)`` class logits (sigmoid / focal).
        det_boxes: ``(L_det, B, N_A, 10)`` decoded boxes.
        det_heatmap: ``(B, 10, H_bev, W_bev)`` BEV class-heatmap logits of a head that picks its
            queries from a heatmap (``model/det_head/queries=heatmap``); None otherwise.
        det_query_scores: ``(B, N_A)`` such a head's heatmap probability at each query's peak, or
            ``(B, N_A, 10)`` every class's at the query's cell (``peak_score="every_class"``); no
            gradient; :func:`~pipkit.models.postprocess.postprocess` fuses it into the scores.
        det_velocity_map: ``(B, 2, H_bev, W_bev)`` dense BEV velocity (m/s, ego frame) of a head
            with a velocity map (``model.det_head.velocity``), trained at the GT centres (``det_vel_map``);
            None otherwise.
        det_velocity_logits: ``(B, K, H_bev, W_bev)`` the shift logits behind that map, of a head
            with a cost-volume velocity (``det_vel_shift``); None otherwise.
        det_logits_aux: ``(L_det, B, N_aux, 10)`` logits of a det head's one-to-many auxiliary
            queries (``num_aux_queries`` > 0, training mode only; DetLoss matches them to the GT
            repeated ``aux_repeat`` times); None otherwise. Never used at inference.
        det_boxes_aux: ``(L_det, B, N_aux, 10)`` their decoded boxes; None otherwise.
        map_logits: ``(L_map, B, N_I, 3)`` class logits.
        map_pts: ``(L_map, B, N_I, N_P, 2)`` points, ego frame, metres.
        map_logits_aux: ``(L_map, B, N_aux, 3)`` logits of a map head's one-to-many auxiliary
            queries (``maptr_decoupled``, training mode only; MapLoss matches them to the GT
            repeated ``aux_repeat`` times); None otherwise. Never used at inference.
        map_pts_aux: ``(L_map, B, N_aux, N_P, 2)`` their points; None otherwise.
        map_bev_seg: ``(B, 3, H_bev, W_bev)`` BEV segmentation logits of a map head with
            ``bev_segmentation`` (the GT polylines drawn into the BEV grid, term ``map_seg``); None otherwise.
        bev_depth_logits: ``(B, N_v, D, h, w)`` the current frame's depth logits of an encoder that
            predicts depth (``lss`` with ``depth_supervision``; term ``bev_depth``); None otherwise.
        bev_dropped_views: ``(B,)`` long, the (frame, camera, cell) views an encoder with a per-camera
            cap on the cells it attends (``bevformer``'s ``max_visible_share``) dropped, 0 where every
            camera saw at most its cap; None for the other encoders. The training module warns at a
            logging step where it is not 0.
        bev_visible_share: ``(B,)`` float32, the largest share of the BEV cells one camera of the
            sample saw in one frame (what ``max_visible_share`` must be to drop none); None likewise.
        traj: ``(B, N_A, K, T_f, 2)`` per-step offsets (metres) of each mode; cumulated and
            started at the predicted box centre at inference.
        mode_logits: ``(B, N_A, K)``.
        motion_map_attn: ``(B, N_A, K, N_I)`` cross-attention weights of the Motion
            Interactor (zeros where the filter dropped the instance), for the pictures.
        motion_map_mask: ``(B, N_A, N_I)`` bool, the map filter's keep-mask.
        extras: decoder-specific tensors (e.g. goal or heatmap logits) for their losses.
        stream: the current frame's :class:`BEVStream`, for the next frame's streaming pass, where the
            BEV encoder streams (``PIP.can_stream``); None otherwise.
    """

    det_logits: torch.Tensor | None = None
    det_boxes: torch.Tensor | None = None
    det_heatmap: torch.Tensor | None = None
    det_query_scores: torch.Tensor | None = None
    det_velocity_map: torch.Tensor | None = None
    det_velocity_logits: torch.Tensor | None = None
    det_logits_aux: torch.Tensor | None = None
    det_boxes_aux: torch.Tensor | None = None
    map_logits: torch.Tensor | None = None
    map_pts: torch.Tensor | None = None
    map_logits_aux: torch.Tensor | None = None
    map_pts_aux: torch.Tensor | None = None
    map_bev_seg: torch.Tensor | None = None
    bev_depth_logits: torch.Tensor | None = None
    bev_dropped_views: torch.Tensor | None = None
    bev_visible_share: torch.Tensor | None = None
    traj: torch.Tensor | None = None
    mode_logits: torch.Tensor | None = None
    motion_map_attn: torch.Tensor | None = None
    motion_map_mask: torch.Tensor | None = None
    extras: dict[str, torch.Tensor] = field(default_factory=dict)
    stream: BEVStream | None = None


class BEVEncoding(NamedTuple):
    """What the BEV encoder gives the heads (:meth:`pipkit.models.pip.PIP.encode`).

    Attributes:
        bev: ``(B, C, H_bev, W_bev)`` the current frame's BEV.
        history_bev: ``(B, C, H_bev, W_bev)`` the previous frame's BEV aligned to the current ego frame,
            where a head needs it; else None.
        depth_logits: ``(B, N_v, D, h, w)`` the current frame's depth logits of an encoder that predicts
            depth; else None.
        dropped_views: ``(B,)`` long, see :attr:`PIPOutput.bev_dropped_views`; None where the encoder
            has no per-camera cap.
        visible_share: ``(B,)`` float32, see :attr:`PIPOutput.bev_visible_share`; None likewise.
        stream: the current frame's state for the next frame where the encoder streams
            (:attr:`PIPOutput.stream`), else None.
    """

    bev: torch.Tensor
    history_bev: torch.Tensor | None = None
    depth_logits: torch.Tensor | None = None
    dropped_views: torch.Tensor | None = None
    visible_share: torch.Tensor | None = None
    stream: BEVStream | None = None


@dataclass
class MotionContext:
    """What a trajectory decoder may use besides the motion queries (all ego frame, metres).

    Attributes:
        agent_xy: ``(B, N_A, 2)`` predicted agent centres (detached): trajectories start there.
        map_pts: ``(B, N_I, N_P, 2)`` the map the interactor used (predicted, or GT in HD-map mode).
        map_mask: ``(B, N_A, N_I)`` bool, the map filter's keep-mask (all False without map
            interaction).
        map_scores: ``(B, N_I)`` each instance's max class probability (1 for GT elements).
        agent_velocity_mps: ``(B, N_A, 2)`` the det head's predicted velocity (detached), or None.
        agent_yaw_rad: ``(B, N_A)`` the det head's predicted box yaw (detached), or None.
    """

    agent_xy: torch.Tensor
    map_pts: torch.Tensor
    map_mask: torch.Tensor
    map_scores: torch.Tensor
    agent_velocity_mps: torch.Tensor | None = None
    agent_yaw_rad: torch.Tensor | None = None

    def agent_centric_map(self) -> torch.Tensor:
        """``(B, N_A, N_I, N_P, 2)`` map points relative to each agent (p_M - p_A)."""
        return self.map_pts[:, None] - self.agent_xy[:, :, None, None, :]


def cumulate(traj_offsets: torch.Tensor, start_xy: torch.Tensor) -> torch.Tensor:
    """Absolute positions from per-step offsets.

    Args:
        traj_offsets: ``(..., T_f, 2)``, e.g. ``(B, N_A, K, T_f, 2)``.
        start_xy: ``(..., 2)`` start of each trajectory; its leading dims are aligned from the
            LEFT with those of ``traj_offsets[..., 0, :]`` and missing trailing ones broadcast,
            so ``(B, N_A, 2)`` starts every mode of an agent at its centre.

    Returns:
        ``(..., T_f, 2)``: ``start + cumsum(offsets)``; step 0 is ``start + offset_0``.
    """
    lead = traj_offsets.dim() - 2
    if start_xy.shape[-1] != 2 or start_xy.dim() - 1 > lead:
        raise ValueError(f"cumulate: start_xy {tuple(start_xy.shape)} does not fit traj_offsets {tuple(traj_offsets.shape)}")
    start = start_xy.reshape(*start_xy.shape[:-1], *([1] * (lead - (start_xy.dim() - 1))), 1, 2)
    return traj_offsets.cumsum(dim=-2) + start
