"""Lift-Splat-Shoot BEV encoder (Philion & Fidler, ECCV 2020), and the base class it shares with
:mod:`pipkit.models.bev.ipm`.

**Lift.** On one feature level (``feature_level``, default 0: the finest), a 1x1 conv head maps
each camera pixel's C features to D depth logits and ``context_channels`` context features; the
softmax over the D depth bins times the context is a frustum of D features per pixel. Depth bin
k is represented by its centre, ``d_min + (k + 0.5) * step`` metres along the optical axis
(``depth_bins_m = [d_min, d_max, step]``, D = ceil((d_max - d_min) / step)). The frustum
points' ego coordinates are ``inv(img_from_ego) @ (u * d, v * d, d, 1)`` with (u, v) the pixel
centre of the feature cell in the resized image (pixel-edge convention: feature cell (i, j) of
an (h, w) map covers [j, j + 1] * W / w horizontally, the convention of ``grid_sample`` with
``align_corners=False`` that BEVFormer and IPM sample with).

**Splat.** Frustum points inside the BEV range and ``z_range_m`` are sum-pooled into the cell
that contains them with one ``index_add`` over a flattened (frame, cell) index: no loop over
samples, frames, cameras or points. Points outside get a zero depth weight (no boolean
selection, so no host-device synchronisation).

**History** (``temporal=True``, shared with IPM through :class:`LiftedBEVEncoder`): every history
frame is lifted in its own ego frame (all frames in one batched pass), warped into the current
ego frame with its pose ``ego_from_past[:, t]`` (:func:`pipkit.models.bev.grid.warp_bev`, one
resampling per frame, no chained warps), and the aligned history BEVs are averaged (so any T_h
works; zeros when T_h = 1); the BEV conv sees ``concat(current, history mean)``, as BEVDet4D
fuses an aligned previous BEV. ``history_grad=False`` lifts the history frames without
gradients, as BEVFormer builds its history BEVs. ``temporal=False``: only the current frame is
lifted (the history features are ignored and ``history_grad`` reads False, so the model skips
their backward).

**Shoot** is the heads' job; here a small BEV conv (``num_layers`` x conv3x3 + BatchNorm + ReLU)
maps the lifted channels to ``embed_dims``, followed by dropout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from pipkit.bases import BEVEncoder
from pipkit.errors import ConfigError
from pipkit.models.bev.grid import check_bev_grid, ego_xy_to_cell, invert_transforms, warp_bev
from pipkit.registry import register
from pipkit.validation import check_bool


def _check_common(
    owner: str,
    embed_dims: int,
    bev_shape: Sequence[int],
    bev_range_m: Sequence[float],
    feature_level: int,
    num_layers: int,
    dropout: float,
) -> tuple[tuple[int, int], tuple[float, float, float, float]]:
    """Validate the arguments every lifted encoder has; returns (bev_shape, bev_range_m)."""
    if int(embed_dims) < 1:
        raise ValueError(f"{owner}: embed_dims must be >= 1, got {embed_dims}")
    try:
        shape, rng = check_bev_grid(bev_shape, bev_range_m)
    except ValueError as exc:
        raise ValueError(f"{owner}: {exc}") from None
    if int(feature_level) < 0:
        raise ValueError(f"{owner}: feature_level must be >= 0, got {feature_level}")
    if int(num_layers) < 1:
        raise ValueError(f"{owner}: num_layers (BEV conv blocks) must be >= 1, got {num_layers}")
    if not 0.0 <= float(dropout) < 1.0:
        raise ValueError(f"{owner}: dropout must be in [0, 1), got {dropout}")
    return (shape[0], shape[1]), rng  # type: ignore[return-value]


def bev_conv(in_channels: int, out_channels: int, num_layers: int) -> nn.Sequential:
    """``num_layers`` x (conv3x3 -> BatchNorm -> ReLU): ``(B, in, H, W) -> (B, out, H, W)``."""
    layers: list[nn.Module] = []
    for i in range(num_layers):
        layers += [
            nn.Conv2d(in_channels if i == 0 else out_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        ]
    return nn.Sequential(*layers)


class LiftedBEVEncoder(BEVEncoder):
    """Base of the encoders that lift each frame on its own, then align, fuse and convolve.

    A subclass sets ``lift_channels`` and implements :meth:`lift`; this class picks the feature
    level, lifts the current frame (and, with ``temporal``, the history frames, aligned into
    the current ego frame and averaged; see :mod:`pipkit.models.bev.lss`), and applies the BEV
    conv. Attributes of the :class:`~pipkit.bases.BEVEncoder` contract: ``bev_channels`` (=
    ``embed_dims``), ``bev_shape``, ``bev_range_m``; and ``history_grad`` (False when
    ``temporal`` is off: no history BEV needs a gradient then).
    """

    owner = "lifted"

    def __init__(
        self,
        embed_dims: int,
        bev_shape: Sequence[int],
        bev_range_m: Sequence[float],
        lift_channels: int,
        feature_level: int,
        num_layers: int,
        dropout: float,
        temporal: bool,
        history_grad: bool,
    ) -> None:
        super().__init__()
        self.bev_shape, self.bev_range_m = _check_common(
            self.owner, embed_dims, bev_shape, bev_range_m, feature_level, num_layers, dropout
        )
        self.embed_dims = self.bev_channels = int(embed_dims)
        self.feature_level = int(feature_level)
        self.temporal = bool(temporal)
        self.history_grad = bool(history_grad) and self.temporal
        self.lift_channels = int(lift_channels)
        in_channels = self.lift_channels * (2 if self.temporal else 1)
        self.bev_conv = bev_conv(in_channels, self.embed_dims, int(num_layers))
        self.dropout = nn.Dropout(float(dropout))

    def lift(
        self, feats: torch.Tensor, img_from_ego: torch.Tensor, image_size_hw: Sequence[int]
    ) -> torch.Tensor:
        """One frame's BEV before the conv, in that frame's ego frame.

        ``feats (N, N_v, C, h, w)``, ``img_from_ego (N, N_v, 4, 4)`` -> ``(N, lift_channels,
        H_bev, W_bev)``; N is any number of (sample, frame) pairs.
        """
        raise NotImplementedError

    def _check_inputs(
        self, feats: list[torch.Tensor], img_from_ego: torch.Tensor, ego_from_past: torch.Tensor
    ) -> torch.Tensor:
        """The level this encoder lifts, ``(B, T_h, N_v, C, h, w)``; mismatches fail naming the key."""
        if not 0 <= self.feature_level < len(feats):
            raise ConfigError(
                f"{self.owner} was built with feature_level={self.feature_level} but got {len(feats)} feature "
                "levels (set bev_encoder.feature_level below the backbone's num_levels)"
            )
        f = feats[self.feature_level]
        if f.dim() != 6 or f.shape[3] != self.embed_dims:
            raise ConfigError(
                f"{self.owner} expects features (B, T_h, N_v, {self.embed_dims}, h, w), got {tuple(f.shape)} "
                "(backbone out_channels must equal bev_encoder embed_dims)"
            )
        b, t, n_v = f.shape[:3]
        if tuple(img_from_ego.shape) != (b, t, n_v, 4, 4) or tuple(ego_from_past.shape) != (b, t, 4, 4):
            raise ValueError(
                f"{self.owner}: img_from_ego {tuple(img_from_ego.shape)} / ego_from_past "
                f"{tuple(ego_from_past.shape)} do not match features with (B, T_h, N_v) = {(b, t, n_v)}"
            )
        return f

    def lift_frames(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> torch.Tensor:
        """The BEV conv's input: ``(B, lift_channels * (2 if temporal else 1), H_bev, W_bev)``.

        Channels ``[:lift_channels]`` are the current frame's lifted BEV; with ``temporal`` the
        rest are the history frames' lifted BEVs warped into the current ego frame and averaged
        (zeros when T_h = 1). Arguments as in :meth:`forward`.
        """
        return self._lift_frames(feats, img_from_ego, ego_from_past, image_size_hw, with_depth=False)[0]

    def _lift_frames(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
        with_depth: bool,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`lift_frames`' output and, with ``with_depth``, the current frame's depth logits
        (:meth:`lift_with_depth`), else None."""
        f = self._check_inputs(feats, img_from_ego, ego_from_past)
        b, t_h = f.shape[:2]
        if with_depth:
            current, depth_logits = self.lift_with_depth(f[:, -1], img_from_ego[:, -1], image_size_hw)
        else:
            current, depth_logits = self.lift(f[:, -1], img_from_ego[:, -1], image_size_hw), None
        if not self.temporal:
            return current, depth_logits
        if t_h == 1:
            return torch.cat([current, torch.zeros_like(current)], dim=1), depth_logits
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.history_grad):
            past = self.lift(f[:, :-1].flatten(0, 1), img_from_ego[:, :-1].flatten(0, 1), image_size_hw)
            aligned = warp_bev(past, ego_from_past[:, :-1].flatten(0, 1), self.bev_range_m)
            history = aligned.view(b, t_h - 1, *aligned.shape[1:]).mean(1)
        return torch.cat([current, history], dim=1), depth_logits

    def lift_with_depth(
        self, feats: torch.Tensor, img_from_ego: torch.Tensor, image_size_hw: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`lift` and the depth logits ``(N, N_v, D, h, w)`` behind it; only for an encoder whose
        ``predicts_depth`` is True."""
        raise NotImplementedError(f"{type(self).__name__} predicts no depth")

    def forward_with_depth(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(bev, depth_logits (B, N_v, D, h, w))``: :meth:`forward` and the current frame's depth
        logits (see :meth:`pipkit.bases.BEVEncoder.forward_with_depth`)."""
        if not self.predicts_depth:
            return super().forward_with_depth(feats, img_from_ego, ego_from_past, image_size_hw)
        x, depth_logits = self._lift_frames(feats, img_from_ego, ego_from_past, image_size_hw, with_depth=True)
        return self.dropout(self.bev_conv(x)), depth_logits

    def forward(
        self,
        feats: list[torch.Tensor],
        img_from_ego: torch.Tensor,
        ego_from_past: torch.Tensor,
        image_size_hw: Sequence[int],
    ) -> torch.Tensor:
        """The current frame's BEV.

        Args:
            feats: per level ``(B, T_h, N_v, C, h_l, w_l)``, finest first, oldest frame first;
                only level ``feature_level`` is used.
            img_from_ego: ``(B, T_h, N_v, 4, 4)``, frame t's ego (x, y, z, 1) -> (u*d, v*d, d, 1)
                pixels of its resized images.
            ego_from_past: ``(B, T_h, 4, 4)``, each frame's ego pose in the current ego frame.
            image_size_hw: (H, W) of the images.

        Returns:
            ``(B, embed_dims, H_bev, W_bev)`` in the current ego frame.
        """
        x = self.lift_frames(feats, img_from_ego, ego_from_past, image_size_hw)
        return self.dropout(self.bev_conv(x))


def depth_bin_centers(depth_bins_m: Sequence[float]) -> torch.Tensor:
    """Centres of the bins of ``[d_min, d_max, step]``: ``(D,)`` metres, D = ceil((d_max - d_min) / step)."""
    d_min, d_max, step = (float(v) for v in depth_bins_m)
    n = math.ceil((d_max - d_min) / step - 1e-9)
    return d_min + (torch.arange(n, dtype=torch.float64) + 0.5) * step


def frustum_points_ego(
    img_from_ego: torch.Tensor,
    depths_m: torch.Tensor,
    feat_hw: Sequence[int],
    image_size_hw: Sequence[int],
) -> torch.Tensor:
    """Ego coordinates of every (camera, depth bin, feature pixel) of a frustum.

    Args:
        img_from_ego: ``(N, N_v, 4, 4)``: ego (x, y, z, 1) -> (u*d, v*d, d, 1), pixels of the
            resized image; its last row must be (0, 0, 0, 1) (intrinsics @ cam_from_ego).
        depths_m: ``(D,)`` depths along the optical axis.
        feat_hw: (h, w) of the feature map; its cell (i, j) is centred at pixel
            ((j + 0.5) * W / w, (i + 0.5) * H / h) (pixel-edge convention).
        image_size_hw: (H, W) of the image.

    Returns:
        ``(N, N_v, D, h, w, 3)`` ego (x, y, z), float32 or wider.
    """
    work = torch.promote_types(img_from_ego.dtype, torch.float32)
    dev = img_from_ego.device
    h, w = int(feat_hw[0]), int(feat_hw[1])
    img_h, img_w = float(image_size_hw[0]), float(image_size_hw[1])
    u = (torch.arange(w, device=dev, dtype=work) + 0.5) * (img_w / w)
    v = (torch.arange(h, device=dev, dtype=work) + 0.5) * (img_h / h)
    d = depths_m.to(device=dev, dtype=work)
    dd, vv, uu = torch.meshgrid(d, v, u, indexing="ij")  # (D, h, w)
    homo = torch.stack([uu * dd, vv * dd, dd, torch.ones_like(dd)], dim=-1)  # (D, h, w, 4)
    ego_from_img = invert_transforms(img_from_ego.to(work))  # (N, N_v, 4, 4)
    return torch.einsum("nvij,dhwj->nvdhwi", ego_from_img[..., :3, :], homo)


@register("bev_encoder", "lss")
class LSSEncoder(LiftedBEVEncoder):
    """Lift-Splat-Shoot; see the module docstring and :class:`pipkit.bases.BEVEncoder`.

    Args:
        embed_dims: C of the image features (the backbone's ``out_channels``) and of the BEV.
        bev_shape: (H_bev, W_bev) cells (rows: ego x, columns: ego y).
        bev_range_m: (x_min, x_max, y_min, y_max) of the ego frame that the grid covers.
        depth_bins_m: [d_min, d_max, step] of the depth distribution (bin centres are used).
        z_range_m: [z_min, z_max) ego heights of the frustum points that are splatted.
        context_channels: C_ctx of the frustum features (the lifted BEV's channels).
        feature_level: which backbone level is lifted (0: the finest).
        num_layers: conv3x3 + BatchNorm + ReLU blocks of the BEV conv.
        dropout: on the BEV conv's output.
        temporal: fuse the history frames' aligned BEVs (see the module docstring).
        history_grad: backpropagate through the history frames' lifts (True) or lift them
            without gradients (False: cheaper; the history images then get no gradient).
        depth_supervision: the model also returns the current frame's depth logits
            (``bev_depth_logits``, :meth:`forward_with_depth`) for the ``bev_depth`` loss term, which
            trains them on the LIDAR_TOP points (BEVDepth's explicit depth supervision, training
            only: the model still reads cameras alone).
    """

    owner = "lss"

    def __init__(
        self,
        embed_dims: int = 256,
        bev_shape: Sequence[int] = (200, 200),
        bev_range_m: Sequence[float] = (-51.2, 51.2, -51.2, 51.2),
        depth_bins_m: Sequence[float] = (1.0, 60.0, 1.0),
        z_range_m: Sequence[float] = (-5.0, 3.0),
        context_channels: int = 64,
        feature_level: int = 0,
        num_layers: int = 2,
        dropout: float = 0.0,
        temporal: bool = True,
        history_grad: bool = True,
        depth_supervision: bool = False,
    ) -> None:
        bins = tuple(float(v) for v in depth_bins_m)
        if len(bins) != 3 or not (0.0 < bins[0] < bins[1] and bins[2] > 0.0):
            raise ValueError(
                f"lss: depth_bins_m must be [d_min, d_max, step] with 0 < d_min < d_max and step > 0, "
                f"got {list(depth_bins_m)}"
            )
        z_range = tuple(float(v) for v in z_range_m)
        if len(z_range) != 2 or not z_range[1] > z_range[0]:
            raise ValueError(
                f"lss: z_range_m must be [z_min, z_max] with z_min < z_max, got {list(z_range_m)}"
            )
        if int(context_channels) < 1:
            raise ValueError(f"lss: context_channels must be >= 1, got {context_channels}")
        super().__init__(
            embed_dims,
            bev_shape,
            bev_range_m,
            int(context_channels),
            feature_level,
            num_layers,
            dropout,
            temporal,
            history_grad,
        )
        self.depth_bins_m, self.z_range_m = bins, z_range
        self.register_buffer("depths_m", depth_bin_centers(bins).float(), persistent=False)
        self.num_depth_bins = int(self.depths_m.numel())
        self.depth_head = nn.Conv2d(self.embed_dims, self.num_depth_bins + self.lift_channels, 1)
        self.predicts_depth = check_bool("lss: depth_supervision", depth_supervision)

    def depth_and_context(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M, C, h, w)`` -> depth logits ``(M, D, h, w)`` (softmax over D: the depth distribution)
        and context ``(M, C_ctx, h, w)``."""
        out = self.depth_head(x)
        return out[:, : self.num_depth_bins], out[:, self.num_depth_bins :]

    def splat_index(
        self, img_from_ego: torch.Tensor, feat_hw: Sequence[int], image_size_hw: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat target cell of every frustum point and whether it is splatted.

        ``img_from_ego (N, N_v, 4, 4)`` -> ``index (N, N_v, D, h, w)`` long, ``n * H_bev * W_bev
        + row * W_bev + col`` (0 where not kept), and ``keep`` bool of the same shape: inside the
        BEV range and ``z_range_m``.
        """
        pts = frustum_points_ego(img_from_ego, self.depths_m, feat_hw, image_size_hw)
        cell = torch.floor(ego_xy_to_cell(pts[..., :2], self.bev_shape, self.bev_range_m) + 0.5)
        h_bev, w_bev = self.bev_shape
        row, col, z = cell[..., 0], cell[..., 1], pts[..., 2]
        keep = (row >= 0) & (row < h_bev) & (col >= 0) & (col < w_bev)
        keep &= (z >= self.z_range_m[0]) & (z < self.z_range_m[1])
        frame = torch.arange(pts.shape[0], device=pts.device).view(-1, 1, 1, 1, 1)
        index = frame * (h_bev * w_bev) + (row * w_bev + col).long()
        return torch.where(keep, index, torch.zeros_like(index)), keep

    def lift(
        self, feats: torch.Tensor, img_from_ego: torch.Tensor, image_size_hw: Sequence[int]
    ) -> torch.Tensor:
        """Lift-splat of N frames: ``feats (N, N_v, C, h, w)``, ``img_from_ego (N, N_v, 4, 4)`` ->
        ``(N, context_channels, H_bev, W_bev)`` sum-pooled frustum features, in each frame's ego."""
        return self.lift_with_depth(feats, img_from_ego, image_size_hw)[0]

    def lift_with_depth(
        self, feats: torch.Tensor, img_from_ego: torch.Tensor, image_size_hw: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`lift` and its depth logits ``(N, N_v, D, h, w)`` over :attr:`depths_m`."""
        n, n_v, c, h, w = feats.shape
        h_bev, w_bev = self.bev_shape
        depth_logits, context = self.depth_and_context(feats.reshape(n * n_v, c, h, w))
        index, keep = self.splat_index(img_from_ego, (h, w), image_size_hw)
        acc = torch.promote_types(feats.dtype, torch.float32)
        depth_logits = depth_logits.reshape(n, n_v, self.num_depth_bins, h, w)
        depth = depth_logits.to(acc).softmax(dim=2) * keep.to(acc)
        context = context.reshape(n, n_v, 1, self.lift_channels, h, w).to(acc)
        frustum = depth.unsqueeze(-1) * context.permute(0, 1, 2, 4, 5, 3)  # (N, N_v, D, h, w, C_ctx)
        bev = frustum.new_zeros(n * h_bev * w_bev, self.lift_channels)
        bev = bev.index_add(0, index.flatten(), frustum.reshape(-1, self.lift_channels))
        bev = bev.view(n, h_bev, w_bev, self.lift_channels).permute(0, 3, 1, 2).contiguous().to(feats.dtype)
        return bev, depth_logits


__all__ = ["LSSEncoder", "LiftedBEVEncoder", "bev_conv", "depth_bin_centers", "frustum_points_ego"]
