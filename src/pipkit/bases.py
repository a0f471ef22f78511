"""Base classes of the registry's kinds; each docstring is that kind's contract.

A component is any subclass registered under its kind (see :mod:`pipkit.registry`).
Tensors follow DESIGN.md: the ego frame of the current key frame, metres, and the paper's
symbols (B batch, T_h history frames, N_v cameras, N_A agent queries, N_I map instances,
N_P points per instance, K modes, T_f future steps, C channels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.utils.data import Dataset


class Backbone(nn.Module):
    """Image feature extractor shared by every camera and history frame.

    ``forward(imgs (N, 3, H, W)) -> list[Tensor]`` of multi-scale feature maps
    ``(N, C, H / s, W / s)``, finest first, where N = B * T_h * N_v. Exposes
    ``out_channels: int`` (C of every level) and ``strides: tuple[int, ...]``. It never
    downloads weights: a ``pretrained`` argument is a local checkpoint path.
    """


@dataclass(frozen=True)
class BEVStep:
    """What a streaming BEV encoder gives for one frame (:meth:`BEVEncoder.forward_step`,
    :meth:`BEVEncoder.stream_step`); every tensor ``(B, C, H_bev, W_bev)``.

    Attributes:
        bev: the current frame's BEV (after any temporal fusion), what the heads read.
        history_bev: the previous frame's BEV aligned to the current ego frame (the current frame's
            own pre-fusion BEV when there is no previous frame), for heads that compare the two.
        state: the current frame's BEV before fusion, in its own ego frame: what the next frame's
            :meth:`BEVEncoder.stream_step` takes as ``prev_bev``.
        dropped_views: ``(B,)`` long, the camera views an encoder with a per-camera cap left out
            (:attr:`pipkit.models.output.PIPOutput.bev_dropped_views`); None where it has no cap.
        visible_share: ``(B,)`` float32, the largest share of the cells one camera saw
            (:attr:`pipkit.models.output.PIPOutput.bev_visible_share`); None likewise.
    """

    bev: torch.Tensor
    history_bev: torch.Tensor
    state: torch.Tensor
    dropped_views: torch.Tensor | None = None
    visible_share: torch.Tensor | None = None


class BEVEncoder(nn.Module):
    """Lifts multi-view image features to a bird's-eye-view grid in the current ego frame.

    ``forward(feats: list[(B, T_h, N_v, C, h_l, w_l)], img_from_ego (B, T_h, N_v, 4, 4),
    ego_from_past (B, T_h, 4, 4), image_size_hw: (H, W)) -> Tensor (B, C, H_bev, W_bev)``:
    the BEV of the current (last) frame; ``feats`` is the backbone's list with the leading
    N split into (B, T_h, N_v); ``img_from_ego[:, t]`` projects frame t's own ego
    coordinates into the (resized) images of frame t. Exposes ``bev_channels``,
    ``bev_shape`` (H_bev, W_bev) and ``bev_range_m`` (x_min, x_max, y_min, y_max); row i
    of the grid covers ego x increasing with i, column j ego y increasing with j.

    :meth:`forward_with_history` also gives the previous frame's BEV aligned to the current ego
    frame, for heads that compare the two frames. An encoder whose ``predicts_depth`` is True (lss
    with ``depth_supervision``) also has :meth:`forward_with_depth`, which gives the current frame's
    per-pixel depth logits with its BEV, for the ``bev_depth`` loss term.

    An encoder whose ``streams`` is True reaches the history only through one recurrent state, the
    previous frame's BEV (BEVFormer: frame t's layers read frame t-1's BEV warped into frame t). Its
    :meth:`forward_step` computes the window as :meth:`forward` does and also returns the current
    frame's state; :meth:`stream_step` computes one frame from the current frame's features and the
    previous frame's state, so inference over a scene in time order costs one BEV a frame. An encoder
    whose history is a window of frames (lss / ipm with ``temporal``: the mean of every aligned history
    BEV) cannot be rebuilt from one state and leaves ``streams`` False: the model then always recomputes.
    The model reaches both through the module call, so that hooks on the encoder see them: a streaming
    encoder's ``forward`` also takes the keywords ``step=True`` (the window's :class:`BEVStep`) and
    ``prev_bev`` / ``cur_from_prev`` (one streamed frame's :class:`BEVStep`, ``ego_from_past`` None).
    """

    predicts_depth: bool = False
    streams: bool = False

    def forward_step(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> BEVStep:
        """The window's :class:`BEVStep` (``bev`` equal to :meth:`forward`'s). Only where ``streams``."""
        raise NotImplementedError(f"{type(self).__name__} does not stream (streams=False)")

    def stream_step(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        prev_bev: torch.Tensor | None,
        cur_from_prev: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> BEVStep:
        """One frame from its own features and the previous frame's state. Only where ``streams``.

        Args:
            feats: per level ``(B, 1, N_v, C, h_l, w_l)``, the current frame only.
            img_from_ego: ``(B, 1, N_v, 4, 4)``.
            prev_bev: ``(B, C, H_bev, W_bev)`` the previous frame's :attr:`BEVStep.state`, or None for a
                frame with no previous one.
            cur_from_prev: ``(B, 4, 4)`` the previous frame's ego pose in the current ego frame.
            image_size_hw: (H, W) of the images.
        """
        raise NotImplementedError(f"{type(self).__name__} does not stream (streams=False)")

    def forward_with_history(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(bev, history_bev)``, both ``(B, C, H_bev, W_bev)``: the current frame's BEV and the
        previous frame's, warped into the current ego frame (:meth:`previous_bev`). An encoder that
        already builds the latter (bevformer) returns its own."""
        bev = self(feats, img_from_ego, ego_from_past, image_size_hw)
        return bev, self.previous_bev(feats, img_from_ego, ego_from_past, image_size_hw, current=bev)

    def previous_bev(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
        current: torch.Tensor,
    ) -> torch.Tensor:
        """The previous frame's BEV alone (one more pass of this encoder, without gradients), warped
        into the current ego frame, ``(B, C, H_bev, W_bev)``; with T_h = 1 it is ``current``, the
        current frame's BEV."""
        from pipkit.models.bev.grid import warp_bev

        if feats[0].shape[1] == 1:
            return current
        with torch.no_grad():
            own_pose = torch.eye(4, dtype=ego_from_past.dtype, device=ego_from_past.device)
            prev = self([f[:, -2:-1] for f in feats], img_from_ego[:, -2:-1],
                        own_pose.expand(ego_from_past.shape[0], 1, 4, 4), image_size_hw)
            return warp_bev(prev, ego_from_past[:, -2], self.bev_range_m)

    def forward_with_depth(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(bev, depth_logits (B, N_v, D, h, w))``: the BEV and the current frame's depth logits over
        the encoder's ``depth_bins_m`` on the lifted feature level. Only where ``predicts_depth``."""
        raise NotImplementedError(f"{type(self).__name__} predicts no depth (predicts_depth=False)")


class DetHead(nn.Module):
    """3D agent detection from the BEV with N_A agent queries.

    Built with ``bev_range_m`` of the BEV encoder. ``forward(bev (B, C, H_bev, W_bev))
    -> dict`` with per-layer ``det_logits (L, B, N_A, 10)`` and ``det_boxes (L, B, N_A,
    10)`` (x, y, z, w, l, h in metres, sin, cos of the yaw, vx, vy in m/s; ego frame) and
    the last layer's ``agent_queries (B, N_A, C)`` that the Motion Interactor starts from.

    A head whose ``needs_history_bev`` is True is called ``forward(bev, history_bev)`` with the
    encoder's aligned previous-frame BEV (:meth:`BEVEncoder.forward_with_history`).
    Optional keys: ``det_logits_aux`` / ``det_boxes_aux`` (one-to-many queries, training only; a
    head that returns them has an ``aux_repeat``, the GT repeats the loss matches them to).
    """

    needs_history_bev: bool = False

    def check_bev_shape(self, bev_shape: tuple[int, int]) -> None:
        """Raise ``ValueError`` naming the option when the head cannot work on a BEV of ``bev_shape``
        (H_bev, W_bev); the model assembler calls it once, before any batch. The base accepts any."""


class DetQueryInit(nn.Module):
    """How a det head's N_A agent queries start (the ``detr`` head's ``queries`` node).

    Built by the head with its ``embed_dims`` (C), ``num_queries`` (N_A) and ``num_classes``.
    ``forward(bev (B, C, H_bev, W_bev), with_aux: bool) ->``
    :class:`~pipkit.models.heads.det_queries.QueryStart`: ``pos_embed`` and ``content`` ``(B, Q, C)``,
    ``reference_uv (B, Q, 2)`` (normalized, ego order) and, for a part with a heatmap, its logits
    ``(B, num_classes, H, W)`` and the peak scores the post-processing fuses; Q = N_A, plus, with
    ``with_aux``, the ``num_aux_queries`` one-to-many auxiliary queries after them (H-DETR; the loss
    matches them to the GT repeated ``aux_repeat`` times). The head calls :meth:`reset_parameters`
    once all its modules exist and :meth:`check_bev_shape` before any batch.
    """

    num_aux_queries: int = 0
    aux_repeat: int = 1

    def reset_parameters(self) -> None:
        """(Re-)initialize the part's parameters; the base has none to set."""

    def check_bev_shape(self, bev_shape: tuple[int, int]) -> None:
        """Raise ``ValueError`` naming the option when the part cannot start its queries on a BEV of
        ``bev_shape`` (H_bev, W_bev). The base accepts any."""


class DetVelocity(nn.Module):
    """Where a det head's box velocity comes from besides each box's own regression (the ``detr``
    head's ``velocity`` node).

    Built by the head with its ``embed_dims`` (C) and ``bev_range_m``. ``forward(bev (B, C, H_bev,
    W_bev), history_bev (B, C, H_bev, W_bev) | None) ->``
    :class:`~pipkit.models.heads.det_velocity.VelocityMap`: a dense velocity map ``(B, 2, H_bev,
    W_bev)`` (m/s, loss term ``det_vel_map``) and a cost volume's shift logits ``(B, K, H_bev, W_bev)``
    (``det_vel_shift``), each None where the part has none. ``history_bev`` is the previous frame's BEV
    aligned to the current ego frame, given exactly when ``needs_history_bev``. With ``from_map`` each
    box adds the map at its centre to its own velocity; ``shift_window``
    (:class:`~pipkit.models.heads.det_velocity.ShiftWindow`) is the cost volume's, for the loss.
    :meth:`refine` may then replace the last layer's velocities, given the BEV of the previous frame
    and a function that detects in it.
    """

    needs_history_bev: bool = False
    from_map: bool = False
    shift_window = None

    def refine(self, boxes: torch.Tensor, history_bev: torch.Tensor | None, detect) -> torch.Tensor:
        """``boxes (B, Q, 10)`` with their final velocity; ``detect(history_bev)`` gives the previous frame's
        :class:`~pipkit.models.heads.det_velocity.PreviousDetections`. The base changes nothing."""
        return boxes


class MapHead(nn.Module):
    """Online vectorized map from the BEV with N_I instance x N_P point queries.

    Built with ``bev_range_m`` of the BEV encoder and ``map_range_m`` (the area its
    points may cover). ``forward(bev (B, C, H_bev, W_bev)) -> dict`` with per-layer
    ``map_logits (L, B, N_I, 3)`` and ``map_pts (L, B, N_I, N_P, 2)`` (ego frame, metres),
    and the last layer's ``map_point_feats (B, N_I, N_P, C)``: the same contract for every
    map head, so the interactor, the filters and the map encoder work with any of them.
    Optional keys: ``map_logits_aux`` / ``map_pts_aux`` (one-to-many queries, training only) and
    ``map_bev_seg (B, 3, H_bev, W_bev)`` (a head with ``bev_segmentation``; loss term ``map_seg``).
    """

    def check_bev_shape(self, bev_shape: tuple[int, int]) -> None:
        """Raise ``ValueError`` naming the option when the head cannot work on a BEV of ``bev_shape``
        (H_bev, W_bev); the model assembler calls it once, before any batch. The base accepts any."""


class MapEncoder(nn.Module):
    """Encodes map polylines to one feature per instance (VectorNet-style).

    ``forward(pts (..., N_I, N_P, 2), point_feats (..., N_I, N_P, C) | None) ->
    (..., N_I, C)``. Points may be agent-centric; the encoder does not care which frame.
    """


class MapFilter(nn.Module):
    """Agent-wise selection of the map instances each agent may attend to.

    ``forward(map_scores (B, N_I), closest_dist_m (B, N_A, N_I)) -> mask (B, N_A, N_I)``
    bool, True where the instance is kept. Parameter-free filters are still modules so
    that every kind builds and moves the same way.
    """


class TrajDecoder(nn.Module):
    """Multi-modal trajectories from the interacted motion queries.

    ``forward(motion_queries (B, N_A, K, C_m), context: MotionContext | None = None) -> dict``
    with ``traj (B, N_A, K, T_f, 2)`` per-step offsets (metres, ego-frame axes, starting at the
    agent) and ``mode_logits (B, N_A, K)``; ``context``
    (:class:`pipkit.models.output.MotionContext`) carries the agents' centres and the map the
    interactor used, for decoders that place goals on it. Decoder-specific tensors with a
    leading ``(B, N_A)`` go in the same dict; they reach :attr:`PIPOutput.extras` and, gathered
    at the matched agents, the decoder's own :meth:`loss`.

    Every decoder is trained with the winner-take-all ``mot_reg`` / ``mode_cls`` on its
    ``traj`` / ``mode_logits``; one with more terms names them in ``loss_terms`` with default
    weights in ``default_loss_weights`` (``loss.weights.<term>`` overrides; 0 switches a term
    off) and computes them in ``loss(matched)`` from a
    :class:`pipkit.losses.motion.MatchedAgents` (its ``extras`` hold the gathered tensors).
    """

    loss_terms: tuple[str, ...] = ()
    default_loss_weights: dict[str, float] = {}

    def loss(self, matched) -> dict:
        """The decoder's own terms (keys = :attr:`loss_terms`) for the matched agents."""
        return {}


class DatasetBase(Dataset):
    """A map-style dataset of :class:`pipkit.data.types.Sample` key frames.

    ``__getitem__(i) -> Sample`` in the current ego frame, ``__len__``; constructed from the
    ``data`` config node. A missing or unreadable file raises
    :class:`pipkit.errors.DataFileError` naming it.
    """

    def complete_history(self) -> list[bool]:
        """``[N]`` per sample, whether all its history frames are real, not padding (``meta["history_valid"]``;
        a sample without that key counts as complete). This default reads every sample; a dataset with an
        index overrides it."""
        return [all(self[i].meta.get("history_valid", [True])) for i in range(len(self))]
