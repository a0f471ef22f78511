"""Sigmoid focal loss (Lin et al., RetinaNet) and its matching-cost form, functional."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _reduce(loss: torch.Tensor, reduction: str) -> torch.Tensor:
    """``loss`` as it is (``"none"``), summed or averaged."""
    if reduction == "none":
        return loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    raise ValueError(f"reduction must be 'none', 'sum' or 'mean', got {reduction!r}")


def sigmoid_focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    reduction: str = "sum",
) -> torch.Tensor:
    """Element-wise ``-alpha_t (1 - p_t)^gamma log(p_t)`` with ``p = sigmoid(logits)``.

    Args:
        logits: ``(..., C)`` raw scores.
        targets: same shape, in [0, 1] (one-hot; an all-zero row is background).
        alpha: weight of the positives (``1 - alpha`` for negatives); a negative value
            disables the alpha weighting.
        gamma: focusing exponent.
        reduction: ``"none"`` (same shape as ``logits``), ``"sum"`` or ``"mean"``.

    Returns:
        The loss; ``log(p_t)`` comes from ``binary_cross_entropy_with_logits``, so it is finite
        for any logits.
    """
    targets = targets.to(logits.dtype)
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t).pow(gamma)
    if alpha >= 0:
        loss = loss * (alpha * targets + (1 - alpha) * (1 - targets))
    return _reduce(loss, reduction)


def focal_cost(logits: torch.Tensor, labels: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Classification cost of assigning each prediction to each GT (Deformable DETR's FocalLossCost).

    ``cost[q, g] = focal(logit[q, c_g], positive) - focal(logit[q, c_g], negative)``: how much
    the loss grows when prediction q is made a positive of GT g's class instead of background.

    Args:
        logits: ``(Q, C)``.
        labels: ``(G,)`` long class indices.

    Returns:
        ``(Q, G)``.
    """
    chosen = logits[:, labels]  # (Q, G)
    ones = torch.ones_like(chosen)
    pos = sigmoid_focal_loss(chosen, ones, alpha, gamma, reduction="none")
    neg = sigmoid_focal_loss(chosen, torch.zeros_like(chosen), alpha, gamma, reduction="none")
    return pos - neg


def gaussian_focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    alpha: float = 2.0,
    beta: float = 4.0,
    num_peaks: torch.Tensor | float | None = None,
) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss on a dense heatmap, summed / number of peaks.

    ``-(1 - p)^alpha log p`` where the target is exactly 1 (an object centre) and
    ``-(1 - t)^beta p^alpha log(1 - p)`` elsewhere, so cells near a centre (t close to 1) are
    penalized little; the sum is divided by the number of centres (at least 1).

    Args:
        logits: ``(B, C, H, W)`` raw heatmap scores.
        targets: same shape, Gaussian targets in [0, 1] with peaks of exactly 1.
        num_peaks: the normalizer (default: the number of peaks in ``targets``, at least 1).

    Returns:
        A scalar, finite for any logits (log-probabilities come from ``logsigmoid``).
    """
    targets = targets.to(logits.dtype)
    pos = targets.eq(1.0)
    p = logits.sigmoid()
    log_p, log_not_p = F.logsigmoid(logits), F.logsigmoid(-logits)
    pos_loss = ((1 - p).pow(alpha) * log_p)[pos].sum()
    neg_loss = ((1 - targets).pow(beta) * p.pow(alpha) * log_not_p)[~pos].sum()
    norm = pos.sum().clamp(min=1) if num_peaks is None else num_peaks
    return -(pos_loss + neg_loss) / norm


def varifocal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    alpha: float = 0.75,
    gamma: float = 2.0,
    reduction: str = "sum",
) -> torch.Tensor:
    """Varifocal loss (Zhang et al., VarifocalNet, CVPR 2021), element-wise.

    A positive's target is its quality ``q`` in (0, 1] (how good the matched box is), and it is
    scored by the binary cross-entropy against ``q`` weighted by ``q``, without the focal
    down-weighting: ``-q (q log p + (1 - q) log(1 - p))``. A negative (``q = 0``) is focal:
    ``-alpha p^gamma log(1 - p)``. So a good match is pushed up hard and its probability learns to
    rank by quality, while the easy background is down-weighted as in the focal loss.

    Args:
        logits: ``(..., C)`` raw scores.
        targets: same shape, qualities in [0, 1]; 0 is background.
        alpha, gamma: the negatives' weight and focusing exponent.
        reduction: ``"none"``, ``"sum"`` or ``"mean"``.

    Returns:
        The loss, finite for any logits (the log-probabilities come from
        ``binary_cross_entropy_with_logits``).
    """
    targets = targets.to(logits.dtype)
    p = logits.sigmoid()
    positive = targets > 0
    weight = torch.where(positive, targets, alpha * p.pow(gamma))
    loss = F.binary_cross_entropy_with_logits(logits, targets, reduction="none") * weight
    return _reduce(loss, reduction)


__all__ = ["focal_cost", "gaussian_focal_loss", "sigmoid_focal_loss", "varifocal_loss"]
