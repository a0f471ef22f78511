"""How the ``detr`` det head's agent queries start: the ``det_query_init`` kind.

Each entry is built by the head (:class:`~pipkit.models.heads.det.DETRDetHead`) from its
``queries`` config node, with the head's ``embed_dims`` (C), ``num_queries`` (N_A) and
``num_classes``, and returns a :class:`QueryStart` per forward.

- ``learned`` (BEVFormer / ViP3D): N_A learned content vectors and positional embeddings, and
  N_A learned reference points.
- ``heatmap`` (TransFusion / CenterPoint-style): a small convolutional head predicts a dense BEV
  class heatmap ``(B, num_classes, u * H_bev, u * W_bev)`` (logits, trained with a Gaussian focal
  loss, :func:`pipkit.losses.det_map.center_heatmap_targets`); its N_A highest local maxima
  (max-pool NMS, :func:`heatmap_peaks`) give the reference points (the cell centres), and each
  query's content is the BEV feature at its cell plus an embedding of the peak's class. The
  selection is not differentiable (the indices are detached); the heatmap learns from its own
  loss. The peak's heatmap probability is returned as ``peak_scores`` and fused into the final
  scores by :func:`pipkit.models.postprocess.postprocess` (TransFusion multiplies the two;
  pipkit takes their geometric mean, which keeps a probability's scale). Queries start on
  likely objects, so the decoder only has to refine, which is what makes detection learn in
  minutes on a CPU.

Both take H-DETR's one-to-many auxiliary queries (``num_aux_queries`` > 0, decoded in training
mode only, matched to the GT repeated ``aux_repeat`` times): learned ones have their own
embeddings and reference points, heatmap ones start on the top peaks of the same heatmap picked
with ``aux_peak_mode``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from pipkit.bases import DetQueryInit
from pipkit.models.heads.common import bias_for_prior, inverse_sigmoid
from pipkit.registry import register
from pipkit.validation import check_choice, check_nonnegative_int, check_positive_int

PEAK_MODES: tuple[str, ...] = ("per_class", "class_agnostic")
PEAK_SCORES: tuple[str, ...] = ("peak_class", "every_class")


class QueryStart(NamedTuple):
    """What a :class:`~pipkit.bases.DetQueryInit` hands the decoder (Q = N_A, or N_A + N_aux with the
    auxiliary queries, which follow the primary ones).

    Attributes:
        pos_embed: ``(B, Q, C)`` positional embedding (added to the reference point's).
        content: ``(B, Q, C)`` the queries' content.
        reference_uv: ``(B, Q, 2)`` normalized reference points (ego order: u along x, v along y).
        heatmap: ``(B, num_classes, H, W)`` class heatmap logits, or None (no heatmap).
        peak_scores: heatmap probabilities for the post-processing to fuse with the class
            probabilities: ``(B, Q)`` (each query's peak class) or ``(B, Q, num_classes)`` (every
            class at the query's cell); no gradient; None without a heatmap.
    """

    pos_embed: torch.Tensor
    content: torch.Tensor
    reference_uv: torch.Tensor
    heatmap: torch.Tensor | None = None
    peak_scores: torch.Tensor | None = None


def _check_aux(num_aux_queries: int, aux_repeat: int) -> tuple[int, int]:
    return check_nonnegative_int("num_aux_queries", num_aux_queries), check_positive_int("aux_repeat", aux_repeat)


def max_peaks(num_classes: int, bev_shape: Sequence[int], mode: str) -> int:
    """How many peaks :func:`heatmap_peaks` can pick in ``mode`` from a ``num_classes`` x H x W heatmap:
    one per cell and class (``"per_class"``) or one per cell (``"class_agnostic"``)."""
    check_choice("peak mode", mode, PEAK_MODES)
    cells = int(bev_shape[0]) * int(bev_shape[1])
    return cells * num_classes if mode == "per_class" else cells


def heatmap_peaks(
    heatmap_logits: torch.Tensor, k: int, kernel: int = 3, mode: str = "per_class"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k highest local maxima of a class heatmap, over all classes.

    Args:
        heatmap_logits: ``(B, C, H, W)``.
        k: peaks per sample (at most ``C * H * W``, or ``H * W`` with ``"class_agnostic"``).
        kernel: max-pool NMS window (odd); 1 disables NMS.
        mode: ``"per_class"`` (TransFusion): each class's heatmap is NMS-ed on its own, so one
            cell can give a query per class; ``"class_agnostic"`` (CenterPoint's one heatmap): the
            NMS runs on the max over classes, so no two queries lie within ``kernel // 2`` cells of
            each other.

    Returns:
        ``(cell_index (B, k) long, row-major over H*W; class_index (B, k) long)``, by
        descending score; no gradient.
    """
    b, c, h, w = heatmap_logits.shape
    limit = max_peaks(c, (h, w), mode)
    if k > limit:
        raise ValueError(f"cannot pick {k} peaks from a heatmap of {c}x{h}x{w} cells with peak mode {mode!r}")
    heat = heatmap_logits.detach().sigmoid()
    if mode == "class_agnostic":
        heat, classes = heat.max(dim=1, keepdim=True)  # (B, 1, H, W)
    if kernel > 1:
        pooled = F.max_pool2d(heat, kernel, stride=1, padding=kernel // 2)
        heat = heat * (heat == pooled)
    top = heat.flatten(1).topk(k, dim=1).indices  # (B, k) over C*H*W (per_class) or H*W
    if mode == "per_class":
        return top % (h * w), top // (h * w)
    return top, classes.flatten(1).gather(1, top)


def cell_uv(cell_index: torch.Tensor, bev_shape: Sequence[int]) -> torch.Tensor:
    """Row-major cell index ``(...)`` -> normalized (u along ego x = rows, v along ego y = cols) of
    the cell centre ``(..., 2)`` (the reference-point convention of the det head)."""
    h, w = int(bev_shape[0]), int(bev_shape[1])
    row, col = cell_index // w, cell_index % w
    return torch.stack([(row.float() + 0.5) / h, (col.float() + 0.5) / w], dim=-1)


@register("det_query_init", "learned")
class LearnedQueries(DetQueryInit):
    """N_A learned queries (BEVFormer / ViP3D); see the module docstring.

    Args:
        embed_dims, num_queries, num_classes: given by the head (``num_classes`` is not used: a learned
            query has no class until the decoder gives it one).
        num_aux_queries: N_aux one-to-many auxiliary queries with their own embeddings; 0: off.
        aux_repeat: how often the loss repeats each sample's GT for them (H-DETR: k = 6).
    """

    def __init__(self, embed_dims: int, num_queries: int, num_classes: int, *, num_aux_queries: int = 0,
                 aux_repeat: int = 6) -> None:
        super().__init__()
        self.num_aux_queries, self.aux_repeat = _check_aux(num_aux_queries, aux_repeat)
        self.embed_dims, self.num_queries = int(embed_dims), int(num_queries)
        self.query_embedding = nn.Embedding(num_queries, 2 * embed_dims)  # (positional, content)
        # at the BEV's centre until reset_parameters, which the head calls once all its modules exist (so a
        # seed draws the same initial weights as a head that held these parameters itself)
        self.reference_logits = nn.Parameter(torch.zeros(num_queries, 2))
        if num_aux_queries:
            self.aux_query_embedding = nn.Embedding(num_aux_queries, 2 * embed_dims)
            self.aux_reference_logits = nn.Parameter(torch.zeros(num_aux_queries, 2))

    def reset_parameters(self) -> None:
        """Reference points uniform over the BEV."""
        with torch.no_grad():
            self.reference_logits.copy_(inverse_sigmoid(torch.rand(self.num_queries, 2)))
            if self.num_aux_queries:
                self.aux_reference_logits.copy_(inverse_sigmoid(torch.rand(self.num_aux_queries, 2)))

    def forward(self, bev: torch.Tensor, with_aux: bool = False) -> QueryStart:
        """``bev (B, C, H, W)`` (only its batch size is read) -> :class:`QueryStart` without a heatmap."""
        embedding, reference_logits = self.query_embedding.weight, self.reference_logits
        if with_aux:
            embedding = torch.cat([embedding, self.aux_query_embedding.weight])
            reference_logits = torch.cat([reference_logits, self.aux_reference_logits])
        pos_embed, content = embedding.split(self.embed_dims, dim=-1)
        batch = bev.shape[0]
        return QueryStart(pos_embed.unsqueeze(0).expand(batch, -1, -1), content.unsqueeze(0).expand(batch, -1, -1),
                          reference_logits.sigmoid().unsqueeze(0).expand(batch, -1, -1))


@register("det_query_init", "heatmap")
class HeatmapQueries(DetQueryInit):
    """Queries on the peaks of a BEV class heatmap (TransFusion / CenterPoint-style); see the module docstring.

    Args:
        embed_dims, num_queries, num_classes: given by the head.
        nms_kernel: max-pool window (odd) of the peak selection; 1: no NMS.
        upsample: u >= 1: the heatmap (and the queries' start cells and content) lives on the BEV
            upsampled u times (bilinear; the heatmap's conv runs on the interpolated BEV), so that with
            2 m BEV cells and u = 2 two objects 2-3 m apart fall in cells that the NMS window does not
            merge; the targets follow the finer grid.
        peak_mode: how the peaks are NMS-ed: ``"per_class"`` or ``"class_agnostic"`` (:func:`heatmap_peaks`).
        peak_score: what :attr:`QueryStart.peak_scores` holds: ``"peak_class"``, the heatmap probability of
            the peak's own class ``(B, Q)`` (every class is scaled by it), or ``"every_class"``, the heatmap
            probability of every class at the query's cell ``(B, Q, num_classes)``, so that each class is
            scored by both classifiers, the decoder's and the heatmap's.
        num_aux_queries: N_aux one-to-many auxiliary queries on further peaks; 0: off.
        aux_repeat: how often the loss repeats each sample's GT for them (H-DETR: k = 6).
        aux_peak_mode: the ``peak_mode`` that picks the auxiliary queries' peaks (``"per_class"`` gives an
            object several queries).
    """

    def __init__(
        self,
        embed_dims: int,
        num_queries: int,
        num_classes: int,
        *,
        nms_kernel: int = 3,
        upsample: int = 1,
        peak_mode: str = "per_class",
        peak_score: str = "peak_class",
        num_aux_queries: int = 0,
        aux_repeat: int = 6,
        aux_peak_mode: str = "per_class",
    ) -> None:
        super().__init__()
        self.peak_mode = check_choice("peak_mode", peak_mode, PEAK_MODES)
        self.peak_score = check_choice("peak_score", peak_score, PEAK_SCORES)
        self.aux_peak_mode = check_choice("aux_peak_mode", aux_peak_mode, PEAK_MODES)
        if check_positive_int("nms_kernel", nms_kernel) % 2 == 0:
            raise ValueError(f"nms_kernel must be a positive odd integer, got {nms_kernel}")
        self.nms_kernel, self.upsample = int(nms_kernel), check_positive_int("upsample", upsample)
        self.num_aux_queries, self.aux_repeat = _check_aux(num_aux_queries, aux_repeat)
        self.num_queries, self.num_classes = int(num_queries), int(num_classes)
        self.heatmap_head = nn.Sequential(
            nn.Conv2d(embed_dims, embed_dims, 3, padding=1),
            nn.GroupNorm(math.gcd(32, embed_dims), embed_dims),
            nn.ReLU(inplace=True),
            nn.Conv2d(embed_dims, num_classes, 1),
        )
        self.class_embedding = nn.Embedding(num_classes, embed_dims)

    def reset_parameters(self) -> None:
        """The heatmap's last bias for a 0.01 prior (CenterNet)."""
        nn.init.constant_(self.heatmap_head[-1].bias, bias_for_prior(0.01))

    def check_bev_shape(self, bev_shape: tuple[int, int]) -> None:
        """``num_queries`` (and ``num_aux_queries``) peaks must fit the (upsampled) grid: at most one per cell
        and class (``per_class``) or one per cell (``class_agnostic``)."""
        u = self.upsample
        grid = (bev_shape[0] * u, bev_shape[1] * u)
        where = f"{grid[0]}x{grid[1]} BEV" + (f" (a {bev_shape[0]}x{bev_shape[1]} BEV upsampled {u}x)" if u > 1 else "")
        for name, count, mode_name, mode in (("num_queries", self.num_queries, "peak_mode", self.peak_mode),
                                             ("num_aux_queries", self.num_aux_queries, "aux_peak_mode",
                                              self.aux_peak_mode)):
            limit = max_peaks(self.num_classes, grid, mode)
            if count > limit:
                raise ValueError(f"{name}={count} heatmap queries do not fit a {where} with {mode_name}={mode!r} "
                                 f"(at most {limit})")

    def forward(self, bev: torch.Tensor, with_aux: bool = False) -> QueryStart:
        """``bev (B, C, H, W)`` -> :class:`QueryStart` on its heatmap's peaks: Q = N_A peaks picked with
        ``peak_mode``, then with ``with_aux`` N_aux more picked with ``aux_peak_mode``. With ``upsample``
        u > 1 the heatmap, the cells and their features are those of the BEV upsampled u times."""
        if self.upsample > 1:
            bev = F.interpolate(bev, scale_factor=self.upsample, mode="bilinear", align_corners=False)
        heatmap = self.heatmap_head(bev)
        b, c = bev.shape[:2]
        h, w = heatmap.shape[-2:]
        cells, classes = heatmap_peaks(heatmap, self.num_queries, self.nms_kernel, self.peak_mode)
        if with_aux:
            aux_cells, aux_classes = heatmap_peaks(heatmap, self.num_aux_queries, self.nms_kernel, self.aux_peak_mode)
            cells, classes = torch.cat([cells, aux_cells], dim=1), torch.cat([classes, aux_classes], dim=1)
        reference = cell_uv(cells, (h, w)).to(bev.dtype)
        content = bev.flatten(2).transpose(1, 2).gather(1, cells[..., None].expand(-1, -1, c))  # (B, Q, C)
        content = content + self.class_embedding(classes)
        pos_embed = bev.new_zeros(b, cells.shape[1], c)  # position comes from the reference point alone
        index = cells[:, None, :].expand(-1, self.num_classes, -1)
        cell_logits = heatmap.detach().flatten(2).gather(2, index).transpose(1, 2)  # (B, Q, num_classes)
        if self.peak_score == "every_class":
            peak_scores = cell_logits.sigmoid()
        else:
            peak_scores = cell_logits.gather(2, classes[..., None]).squeeze(2).sigmoid()
        return QueryStart(pos_embed, content, reference, heatmap, peak_scores)


__all__ = ["PEAK_MODES", "PEAK_SCORES", "HeatmapQueries", "LearnedQueries", "QueryStart", "cell_uv",
           "heatmap_peaks", "max_peaks"]
