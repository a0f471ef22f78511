"""Local correlation (a FlowNet / PWC-Net cost volume) between two aligned feature grids.

A moving object that sits at cell (i, j) now and at (i + dy, j + dx) one frame earlier
gives a peak of ``local_correlation(current, previous, r)`` at cell (i, j) in the channel of
the shift (dy, dx): the displacement, hence the velocity, becomes a position in a small
channel vector instead of something convs must find by comparing two 64-channel maps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def correlation_shifts(radius: int) -> torch.Tensor:
    """The ``(K, 2)`` shifts (dy, dx) in cells of the channels of :func:`local_correlation`,
    ``K = (2 radius + 1)**2``, row-major: dy outer, dx inner, both from -radius to radius."""
    if radius < 0:
        raise ValueError(f"correlation radius must be >= 0, got {radius}")
    r = torch.arange(-radius, radius + 1)
    return torch.stack(torch.meshgrid(r, r, indexing="ij"), dim=-1).reshape(-1, 2)


def local_correlation(current: torch.Tensor, previous: torch.Tensor, radius: int) -> torch.Tensor:
    """Cosine similarity of each cell of ``current`` with the cells of ``previous`` around it.

    Args:
        current: ``(B, C, H, W)``.
        previous: ``(B, C, H, W)``, on the same grid (e.g. the previous BEV aligned to the
            current ego frame).
        radius: r, in cells; the window is ``(2r + 1) x (2r + 1)``.

    Returns:
        ``(B, K, H, W)``, ``K = (2r + 1)**2``: channel k at (i, j) is the cosine between
        ``current[:, :, i, j]`` and ``previous[:, :, i + dy, j + dx]`` with ``(dy, dx) =
        correlation_shifts(r)[k]``; 0 where that cell lies outside the grid.
    """
    if current.dim() != 4 or current.shape != previous.shape:
        raise ValueError(
            f"local_correlation needs two (B, C, H, W) grids of one shape, got {tuple(current.shape)} "
            f"and {tuple(previous.shape)}"
        )
    if radius < 0:
        raise ValueError(f"correlation radius must be >= 0, got {radius}")
    n = 2 * radius + 1
    b, c, h, w = current.shape
    cur = F.normalize(current, dim=1).unsqueeze(-1)  # (B, C, H, W, 1)
    padded = F.pad(F.normalize(previous, dim=1), (radius,) * 4)  # zeros outside: cosine 0 there
    out = cur.new_empty(b, n, n, h, w)
    # One window row (dy) at a time, its n column shifts a strided view of the padded rows: each
    # (B, C, H, W, n) product is 1/n of what one F.unfold of all n^2 shifts made, and stays in cache.
    for row in range(n):
        window = padded[:, :, row:row + h, :].unfold(3, n, 1)  # (B, C, H, W, n): dx = -r .. r
        out[:, row] = (cur * window).sum(dim=1).permute(0, 3, 1, 2)
    return out.view(b, n * n, h, w)


__all__ = ["correlation_shifts", "local_correlation"]
