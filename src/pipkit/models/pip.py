"""The PIP model: Perceive (backbone -> BEV -> det + map heads), Interact, Predict.

Every part is a registry entry built from its config node; this module only wires them:

    imgs (B, T_h, N_v, 3, H, W) -> backbone -> feats (B, T_h, N_v, C, h, w) per level
    -> bev_encoder -> bev (B, C, H_bev, W_bev)
    -> det_head -> agent queries + boxes,  map_head -> map instances
    -> MotionInteractor (agent + mode queries, normalization, filtering, VectorNet, PE,
       cross-attention) -> traj_decoder -> traj (B, N_A, K, T_f, 2), mode_logits
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from pipkit import registry
from pipkit.data.classes import MAP_CLASSES
from pipkit.data.types import Batch
from pipkit.errors import ConfigError, DataError
from pipkit.models.motion.interactor import MAP_SOURCES
from pipkit.models.output import BEVEncoding, BEVStream, MotionContext, PIPOutput
from pipkit.validation import check_choice

MODEL_SIZES = ("num_cameras", "num_history_frames", "history_stride", "num_modes", "num_future_steps")


def check_model_sizes(model: Mapping[str, Any]) -> None:
    """ConfigError naming the first of :data:`MODEL_SIZES` in ``model`` that is not a positive integer
    (the others are left to :class:`PIP`'s defaults)."""
    for name in MODEL_SIZES:
        value = model.get(name, 1)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"model.{name} must be a positive integer, got {value!r}")


class PIP(nn.Module):
    """The whole model; see the module docstring.

    Args:
        backbone .. traj_decoder: config nodes (``name`` + arguments) of each registry kind;
            ``det_head`` / ``map_head`` may be None to drop that task (the multi-task
            ablation). Without a det head there are no agents and no motion output.
        embed_dims: C of the queries.
        num_agent_queries: N_A (read by the det head's config; kept here for the record).
        num_modes: K.
        num_future_steps: T_f.
        map_range_m: (x_min, x_max, y_min, y_max) the map head covers (the data's range).
        num_cameras, num_history_frames: what a batch must hold (checked on every batch).
        history_stride: key frames between the history frames it was trained on
            (``data.history_stride``); kept so that predicting with a checkpoint can refuse
            data whose frames lie at other intervals (the velocity it reads would be wrong).
        agent_wise_normalization, interaction_pe, motion_map_interaction: the paper's
            ablation switches of the Motion Interactor.
        map_source: ``predicted`` (map queries) or ``gt``: the HD-map row of the paper's Table 2,
            the batch's GT map elements (score 1, each point's feature the one-hot of its
            element's class) go to the interactor in place of the map queries, which filters them
            like predicted ones and, with agent-wise normalization, encodes each agent's
            normalized copy with VectorNet (the table in :mod:`pipkit.models.motion.interactor`);
            the map head still trains if present.
        num_heads: attention heads of the interactor.
    """

    def __init__(
        self,
        backbone: Mapping[str, Any],
        bev_encoder: Mapping[str, Any],
        det_head: Mapping[str, Any] | None,
        map_head: Mapping[str, Any] | None,
        map_encoder: Mapping[str, Any],
        map_filter: Mapping[str, Any],
        traj_decoder: Mapping[str, Any] | None,
        embed_dims: int = 256,
        num_agent_queries: int = 300,
        num_modes: int = 6,
        num_future_steps: int = 12,
        map_range_m: Sequence[float] = (-30.0, 30.0, -15.0, 15.0),
        num_cameras: int = 6,
        num_history_frames: int = 3,
        history_stride: int = 1,
        agent_wise_normalization: bool = True,
        interaction_pe: bool = True,
        motion_map_interaction: bool = True,
        map_source: str = "predicted",
        num_heads: int = 8,
    ) -> None:
        super().__init__()
        check_choice("model.map_source", map_source, MAP_SOURCES, error=ConfigError)
        check_model_sizes({"num_cameras": num_cameras, "num_history_frames": num_history_frames,
                           "history_stride": history_stride, "num_modes": num_modes,
                           "num_future_steps": num_future_steps})
        self.num_cameras = int(num_cameras)
        self.num_history_frames = int(num_history_frames)
        self.history_stride = int(history_stride)
        self.num_modes = int(num_modes)
        self.num_future_steps = int(num_future_steps)
        self.map_source = map_source
        self.map_range_m = tuple(float(v) for v in map_range_m)
        self.backbone = registry.build("backbone", backbone).to(memory_format=torch.channels_last)
        self.bev_encoder = registry.build("bev_encoder", bev_encoder)
        bev_range = tuple(self.bev_encoder.bev_range_m)
        self.det_head = registry.build("det_head", det_head, bev_range_m=bev_range) if det_head else None
        self.map_head = (
            registry.build("map_head", map_head, bev_range_m=bev_range, map_range_m=self.map_range_m)
            if map_head
            else None
        )
        for name, head in (("det_head", self.det_head), ("map_head", self.map_head)):
            try:
                if head is not None:  # a head that cannot work on this BEV is named before any batch
                    head.check_bev_shape(tuple(self.bev_encoder.bev_shape))
            except ValueError as exc:
                raise ConfigError(f"model.{name}: {exc}") from None
        self.interactor = None
        self.traj_decoder = None
        if self.det_head is not None and traj_decoder:
            from pipkit.models.motion.interactor import MotionInteractor

            self.interactor = MotionInteractor(
                embed_dims=embed_dims,
                num_modes=num_modes,
                num_heads=num_heads,
                map_encoder=registry.build("map_encoder", map_encoder),
                map_filter=registry.build("map_filter", map_filter),
                agent_wise_normalization=agent_wise_normalization,
                interaction_pe=interaction_pe,
                motion_map_interaction=motion_map_interaction and self.map_head is not None,
                map_source=map_source,
            )
            feats = int(getattr(self.interactor.map_encoder, "in_point_feats", embed_dims))
            if map_source == "gt" and 0 < feats < len(MAP_CLASSES):
                raise ConfigError(f"model.map_encoder.in_point_feats must be 0 or at least {len(MAP_CLASSES)} with "
                                  f"model.map_source=gt (the GT points carry their class one-hot), got {feats}")
            self.traj_decoder = registry.build("traj_decoder", traj_decoder)

    @property
    def wants_history_bev(self) -> bool:
        """Whether the det head compares the current BEV with the aligned previous one."""
        return bool(getattr(self.det_head, "needs_history_bev", False))

    @property
    def has_motion(self) -> bool:
        return self.traj_decoder is not None

    def check_batch(self, batch: Batch) -> None:
        """Fail naming the field when a batch disagrees with the configuration."""
        imgs = batch.imgs
        if imgs.dim() != 6 or imgs.shape[3] != 3:
            raise DataError(f"batch field imgs must be (B, T_h, N_v, 3, H, W), got {tuple(imgs.shape)}")
        if imgs.shape[2] != self.num_cameras:
            raise DataError(
                f"batch field imgs holds {imgs.shape[2]} cameras, the model is configured for {self.num_cameras}"
            )
        if imgs.shape[1] != self.num_history_frames:
            raise DataError(
                f"batch field imgs holds {imgs.shape[1]} history frames, the model is configured for "
                f"{self.num_history_frames} (data.num_history_frames)"
            )
        expected = {"img_from_ego": imgs.shape[:3] + (4, 4), "ego_from_past": imgs.shape[:2] + (4, 4)}
        for name, shape in expected.items():
            got = tuple(getattr(batch, name).shape)
            if got != tuple(shape):
                raise DataError(f"batch field {name} has shape {got}, expected {tuple(shape)}")

    @property
    def wants_depth(self) -> bool:
        """Whether the BEV encoder returns depth logits for the ``bev_depth`` term."""
        return bool(getattr(self.bev_encoder, "predicts_depth", False))

    @property
    def can_stream(self) -> bool:
        """Whether inference may stream (:meth:`forward` with ``stream``): the encoder streams, there is a
        history to carry (T_h > 1) and no depth logits are wanted (a training output)."""
        return bool(getattr(self.bev_encoder, "streams", False)) and self.num_history_frames > 1 \
            and not self.wants_depth

    def encode(self, batch: Batch, stream: BEVStream | None = None) -> BEVEncoding:
        """Images -> :class:`~pipkit.models.output.BEVEncoding`: the current frame's BEV (B, C, H_bev,
        W_bev), the aligned previous-frame BEV when the det head needs it, else None, the current frame's
        depth logits (B, N_v, D, h, w) when the encoder predicts depth, else None, the views an encoder
        with a per-camera cap dropped, and the state for the next frame where the encoder streams; over
        the history window (``stream`` None), or, streaming, from the current frame's images and the
        previous frame's state (see :meth:`forward`)."""
        return self.encode_features(self.features_for(batch, stream), batch, stream)

    def features_for(self, batch: Batch, stream: BEVStream | None = None) -> list[torch.Tensor]:
        """Backbone levels ``(B, T, N_v, C, h, w)`` of what the encoder reads: every history frame
        (T = T_h; the history without gradients where the encoder's ``history_grad`` is False), or,
        streaming, the current frame alone (T = 1)."""
        t = batch.imgs.shape[1]
        if stream is not None:
            return self._features(batch.imgs[:, -1:])
        if t > 1 and not getattr(self.bev_encoder, "history_grad", True):
            # History frames feed only the (gradient-free) history BEVs: skip their backward.
            with torch.no_grad():
                past = self._features(batch.imgs[:, :-1])
            current = self._features(batch.imgs[:, -1:])
            return [torch.cat([p, c], dim=1) for p, c in zip(past, current, strict=False)]
        return self._features(batch.imgs)

    def encode_features(
        self, feats: list[torch.Tensor], batch: Batch, stream: BEVStream | None = None
    ) -> BEVEncoding:
        """Backbone levels (:meth:`features_for`) -> :class:`~pipkit.models.output.BEVEncoding`. An
        encoder that streams computes the window as a :class:`~pipkit.bases.BEVStep` (the module called
        with ``step=True``: its state and the views it dropped come with the BEV) whether or not this
        model streams."""
        hw = tuple(batch.imgs.shape[-2:])
        if stream is not None or getattr(self.bev_encoder, "streams", False):
            if stream is None:
                step = self.bev_encoder(feats, batch.img_from_ego, batch.ego_from_past, hw, step=True)
            else:
                self._check_stream(stream, batch)
                step = self.bev_encoder(feats, batch.img_from_ego[:, -1:], None, hw, prev_bev=stream.bev,
                                        cur_from_prev=batch.ego_from_past[:, -2])
            history = step.history_bev if self.wants_history_bev else None
            return BEVEncoding(step.bev, history, None, step.dropped_views, step.visible_share,
                               BEVStream(step.state) if self.can_stream else None)
        args = (feats, batch.img_from_ego, batch.ego_from_past, hw)
        if self.wants_depth:
            bev, depth_logits = self.bev_encoder.forward_with_depth(*args)
            history = self.bev_encoder.previous_bev(*args, current=bev) if self.wants_history_bev else None
            return BEVEncoding(bev, history, depth_logits)
        if self.wants_history_bev:
            return BEVEncoding(*self.bev_encoder.forward_with_history(*args))
        return BEVEncoding(self.bev_encoder(*args))

    def _check_stream(self, stream: BEVStream, batch: Batch) -> None:
        """ValueError where this model cannot stream or ``stream`` does not fit the batch."""
        if not self.can_stream:
            raise ValueError(f"this model cannot stream (bev_encoder {type(self.bev_encoder).__name__}, "
                             f"T_h={self.num_history_frames}); call it without a stream")
        want = (len(batch), self.bev_encoder.bev_channels, *self.bev_encoder.bev_shape)
        if tuple(stream.bev.shape) != want:
            raise ValueError(f"stream.bev has shape {tuple(stream.bev.shape)}, expected {want}")

    def run_det_head(self, bev: torch.Tensor, history_bev: torch.Tensor | None) -> dict | None:
        """The det head's outputs (None without one), given the history BEV when it needs it."""
        if self.det_head is None:
            return None
        return self.det_head(bev, history_bev) if self.wants_history_bev else self.det_head(bev)

    def _features(self, imgs: torch.Tensor) -> list[torch.Tensor]:
        """(B, T, N_v, 3, H, W) -> backbone levels (B, T, N_v, C, h, w)."""
        b, t, v = imgs.shape[:3]
        flat = imgs.flatten(0, 2).contiguous(memory_format=torch.channels_last)
        return [f.contiguous().view(b, t, v, *f.shape[1:]) for f in self.backbone(flat)]

    def forward(self, batch: Batch, stream: BEVStream | None = None) -> PIPOutput:
        """The outputs of a batch; :attr:`PIPOutput.stream` is its state for the next frame (where
        :attr:`can_stream`).

        ``stream`` None: the BEV is computed over the batch's whole history window (training, and the
        fallback of inference). Given (streaming inference, BEVFormer's test mode), only the current
        frame's images go through the backbone and the encoder runs one frame, its temporal memory
        being ``stream.bev`` (each sample's previous frame, ``meta["frame_tokens"][-2]``) carried into
        the current ego frame by ``ego_from_past[:, -2]``. With a stream whose first frame had no
        earlier one, T_h streamed frames equal the window over them (tests/test_streaming.py).
        """
        self.check_batch(batch)
        enc = self.encode(batch, stream)
        out = PIPOutput(bev_depth_logits=enc.depth_logits, bev_dropped_views=enc.dropped_views,
                        bev_visible_share=enc.visible_share, stream=enc.stream)
        det = self.run_det_head(enc.bev, enc.history_bev)
        maps = self.map_head(enc.bev) if self.map_head is not None else None
        if det is not None:
            out.det_logits, out.det_boxes = det["det_logits"], det["det_boxes"]
            out.det_heatmap, out.det_query_scores = det.get("det_heatmap"), det.get("det_query_scores")
            out.det_velocity_map = det.get("det_velocity_map")
            out.det_velocity_logits = det.get("det_velocity_logits")
            out.det_logits_aux, out.det_boxes_aux = det.get("det_logits_aux"), det.get("det_boxes_aux")
        if maps is not None:
            out.map_logits, out.map_pts = maps["map_logits"], maps["map_pts"]
            out.map_logits_aux, out.map_pts_aux = maps.get("map_logits_aux"), maps.get("map_pts_aux")
            out.map_bev_seg = maps.get("map_bev_seg")
        if self.has_motion:
            self._predict_motion(out, det, maps, batch)
        return out

    def _motion_map(self, maps: dict | None, batch: Batch, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The map the interactor sees: ``(pts (B, N_I, N_P, 2), point feats (B, N_I, N_P, F),
        scores (B, N_I), valid (B, N_I) | None)``.

        HD map (``map_source=gt``): the GT elements in the ego frame (the interactor normalizes
        them per agent), score 1, and as each point's feature the one-hot of its element's class
        (:data:`pipkit.data.classes.MAP_CLASSES`) padded with zeros to the map encoder's
        ``in_point_feats`` (the map queries' point features fill that slot on the predicted
        path): VectorNet's first Linear then learns one embedding per class."""
        b, c = like.shape[0], like.shape[-1]
        if self.map_source == "gt":
            pts, valid = pad_polylines(batch.gt_map_pts, like)
            width = int(getattr(self.interactor.map_encoder, "in_point_feats", c))
            feats = pts.new_zeros(*pts.shape[:2], width)
            if width > 0:
                labels = pad_labels(batch.gt_map_labels, pts.shape[1], like.device)
                classes = torch.arange(len(MAP_CLASSES), device=like.device)
                feats[..., : len(MAP_CLASSES)] = (labels[..., None] == classes) & valid[..., None]  # no host sync
            return pts, feats[:, :, None].expand(*pts.shape[:3], width), valid.to(pts.dtype), valid
        if maps is not None:
            return (maps["map_pts"][-1], maps["map_point_feats"], maps["map_logits"][-1].sigmoid().amax(dim=-1),
                    None)
        # no map head: one empty instance that every filter drops
        return like.new_zeros(b, 1, 2, 2), like.new_zeros(b, 1, 2, c), like.new_zeros(b, 1), None

    def _predict_motion(self, out: PIPOutput, det: dict, maps: dict | None, batch: Batch) -> None:
        agent_queries = det["agent_queries"]
        agent_xy = det["det_boxes"][-1, ..., :2].detach()
        map_pts, map_feats, map_scores, map_valid = self._motion_map(maps, batch, agent_queries)
        boxes = det["det_boxes"][-1].detach()  # (B, N_A, 10): ... sin, cos, vx, vy
        agent_yaw = torch.atan2(boxes[..., 6], boxes[..., 7])  # the heading the HD map is normalized by
        inter = self.interactor(
            agent_queries=agent_queries,
            agent_xy=agent_xy,
            map_pts=map_pts,
            map_point_feats=map_feats,
            map_scores=map_scores,
            map_valid=map_valid,
            agent_yaw_rad=agent_yaw,
        )
        context = MotionContext(
            agent_xy=agent_xy, map_pts=map_pts, map_mask=inter["mask"], map_scores=map_scores,
            agent_velocity_mps=boxes[..., 8:10], agent_yaw_rad=agent_yaw,
        )
        dec = self.traj_decoder(inter["motion_queries"], context)
        out.traj, out.mode_logits = dec["traj"], dec["mode_logits"]
        out.motion_map_attn, out.motion_map_mask = inter["attn"], inter["mask"]
        out.extras.update({k: v for k, v in dec.items() if k not in ("traj", "mode_logits")})


def pad_polylines(polylines: list[torch.Tensor], like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """B tensors ``(K_b, N_P, 2)`` -> ``(B, max(K_b, 1), N_P, 2)`` zero-padded and ``valid (B, max K_b)``
    bool, on ``like``'s device and dtype (a batch without any element gets one invalid slot)."""
    n_p = max((int(p.shape[1]) for p in polylines if p.dim() == 3 and p.shape[0]), default=2)
    k = max([int(p.shape[0]) for p in polylines] + [1])
    pts = like.new_zeros(len(polylines), k, n_p, 2)
    valid = torch.zeros(len(polylines), k, dtype=torch.bool, device=like.device)
    for b, p in enumerate(polylines):
        if p.shape[0]:
            pts[b, : p.shape[0]] = p.to(pts)
            valid[b, : p.shape[0]] = True
    return pts, valid


def pad_labels(labels: list[torch.Tensor], num_slots: int, device: torch.device) -> torch.Tensor:
    """B tensors ``(K_b,)`` -> ``(B, num_slots)`` long, zero-padded (the slots :func:`pad_polylines` made)."""
    out = torch.zeros(len(labels), num_slots, dtype=torch.long, device=device)
    for b, lab in enumerate(labels):
        if lab.numel():
            out[b, : lab.shape[0]] = lab.to(device=device, dtype=torch.long)
    return out
