"""multi_scale_deformable_attention against hand-computed samples and a loop over every point.

The convention (Deformable DETR's, grid_sample's ``align_corners=False``): a normalized location
(x, y) in [0, 1] is the pixel position (x * W - 0.5, y * H - 0.5), so cell (i, j)'s centre is
((j + 0.5) / W, (i + 0.5) / H); the value is bilinear in the four nearest cells, zero outside.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipkit.models.ops import multi_scale_deformable_attention


def bilinear_reference(value: np.ndarray, x: float, y: float) -> np.ndarray:
    """``value (D, H, W)`` at normalized (x, y), zero padding, by the four corner cells one by one."""
    d, h, w = value.shape
    px, py = x * w - 0.5, y * h - 0.5
    x0, y0 = int(np.floor(px)), int(np.floor(py))
    out = np.zeros(d)
    for yi, wy in ((y0, 1 - (py - y0)), (y0 + 1, py - y0)):
        for xi, wx in ((x0, 1 - (px - x0)), (x0 + 1, px - x0)):
            if 0 <= yi < h and 0 <= xi < w:
                out += wy * wx * value[:, yi, xi]
    return out


def loop_reference(values: list[np.ndarray], locations: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``(N, Q, M * D)`` by a Python loop over batch, query, head, level and point."""
    n, q, m, num_levels, num_points, _ = locations.shape
    d = values[0].shape[2]
    out = np.zeros((n, q, m, d))
    for b in range(n):
        for qi in range(q):
            for hi in range(m):
                for lv in range(num_levels):
                    for pt in range(num_points):
                        x, y = locations[b, qi, hi, lv, pt]
                        out[b, qi, hi] += weights[b, qi, hi, lv, pt] * bilinear_reference(values[lv][b, hi], x, y)
    return out.reshape(n, q, m * d)


def one_level(value: torch.Tensor, xy: tuple[float, float]) -> torch.Tensor:
    """The (D,) sample of one head and one point at ``xy`` with weight 1 of a ``(D, H, W)`` value."""
    loc = torch.tensor(xy, dtype=value.dtype).view(1, 1, 1, 1, 1, 2)
    return multi_scale_deformable_attention([value[None, None]], loc, torch.ones(1, 1, 1, 1, 1))[0, 0]


@pytest.mark.parametrize(
    ("xy", "expected"),
    [
        ((0.5 / 4, 0.5 / 2), 0.0),  # the centre of cell (0, 0): its value
        ((2.5 / 4, 1.5 / 2), 6.0),  # the centre of cell (1, 2)
        ((1.0 / 4, 0.5 / 2), 0.5),  # halfway between cells (0, 0) and (0, 1)
        ((1.0 / 4, 1.0 / 2), 2.5),  # the corner of cells (0, 0), (0, 1), (1, 0), (1, 1): their mean
        ((0.0, 0.5 / 2), 0.0),  # half a cell left of cell (0, 0): half its value and half the zero padding
        ((3.5 / 4, 0.5 / 2), 3.0),  # the centre of the last column
        ((4.0 / 4, 0.5 / 2), 1.5),  # the right edge: half of cell (0, 3)
        ((1.5, 0.5), 0.0),  # far outside: zero
    ],
    ids=["cell-00", "cell-12", "between-columns", "four-cell-corner", "left-edge", "last-column", "right-edge",
         "outside"],
)
def test_hand_computed_samples(xy: tuple[float, float], expected: float) -> None:
    """A 2 x 4 grid holding 0..7 row by row: cell centres give their own value, a point between cells the
    bilinear mix, and the border mixes with zeros (grid_sample's zero padding, ``align_corners=False``)."""
    value = torch.arange(8, dtype=torch.float64).view(1, 2, 4)
    assert one_level(value, xy).item() == pytest.approx(expected)


def test_weights_sum_points_and_levels_per_head() -> None:
    """Two levels, two points: the output is the weighted sum of the four samples, and each head reads its own
    channels of the output (head 1's value is head 0's plus 100)."""
    level0 = torch.arange(8, dtype=torch.float64).view(1, 1, 1, 2, 4).repeat(1, 2, 1, 1, 1)
    level0[:, 1] += 100.0
    level1 = torch.full((1, 2, 1, 1, 1), 10.0, dtype=torch.float64)  # a 1 x 1 level: 10 at its centre
    loc = torch.tensor([[[0.5 / 4, 0.5 / 2], [2.5 / 4, 1.5 / 2]], [[0.5, 0.5], [0.5, 0.5]]], dtype=torch.float64)
    loc = loc.view(1, 1, 1, 2, 2, 2).repeat(1, 1, 2, 1, 1, 1)  # (N, Q, M, L, P, 2)
    w = torch.tensor([[0.1, 0.2], [0.3, 0.4]], dtype=torch.float64).view(1, 1, 1, 2, 2).repeat(1, 1, 2, 1, 1)
    out = multi_scale_deformable_attention([level0, level1], loc, w)
    head0 = 0.1 * 0.0 + 0.2 * 6.0 + 0.3 * 10.0 + 0.4 * 10.0
    head1 = 0.1 * 100.0 + 0.2 * 106.0 + 0.3 * 10.0 + 0.4 * 10.0
    assert out.shape == (1, 1, 2)
    assert out[0, 0].tolist() == pytest.approx([head0, head1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_inputs_equal_a_loop_over_every_point(seed: int) -> None:
    """Batch 2, 3 queries, 2 heads of 3 channels, levels 5 x 7 and 2 x 3, 4 points, locations partly outside
    [0, 1]: the output equals the point-by-point loop to float64 rounding, and gradients reach the values, the
    locations and the weights."""
    rng = np.random.default_rng(seed)
    n, q, m, d, p = 2, 3, 2, 3, 4
    shapes = [(5, 7), (2, 3)]
    values_np = [rng.normal(size=(n, m, d, h, w)) for h, w in shapes]
    loc_np = rng.uniform(-0.2, 1.2, size=(n, q, m, len(shapes), p, 2))
    w_np = rng.uniform(size=(n, q, m, len(shapes), p))
    values = [torch.tensor(v, requires_grad=True) for v in values_np]
    loc = torch.tensor(loc_np, requires_grad=True)
    w = torch.tensor(w_np, requires_grad=True)
    out = multi_scale_deformable_attention(values, loc, w)
    np.testing.assert_allclose(out.detach().numpy(), loop_reference(values_np, loc_np, w_np), rtol=1e-10, atol=1e-12)
    out.square().sum().backward()
    for name, t in (("level 0", values[0]), ("level 1", values[1]), ("locations", loc), ("weights", w)):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name


def test_a_level_count_mismatch_is_named() -> None:
    value = torch.zeros(1, 1, 1, 2, 2)
    with pytest.raises(ValueError, match="1 value levels but sampling locations for 2"):
        multi_scale_deformable_attention([value], torch.zeros(1, 1, 1, 2, 1, 2), torch.ones(1, 1, 1, 2, 1))
