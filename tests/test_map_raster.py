"""The GT map drawn into the BEV grid (pipkit.losses.map_raster), from hand-computed cells."""

from __future__ import annotations

import pytest
import torch

from pipkit.losses.map_raster import map_segmentation_loss, rasterize_polylines

GRID, RANGE = (32, 32), (-32.0, 32.0, -32.0, 32.0)  # 2 m cells; row = floor((x + 32) / 2), col likewise in y


def _cells(mask: torch.Tensor) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in idx) for idx in mask.nonzero()}


@pytest.mark.parametrize(
    ("pts", "label", "expected"),
    [
        # x from -10 to 10 at y = 1: rows 11 (x in [-10, -8)) .. 21 (x = 10), column 16 (y in [0, 2))
        ([[-10.0, 1.0], [10.0, 1.0]], 0, {(0, r, 16) for r in range(11, 22)}),
        # a boundary along y at x = -31: row 0, columns 15 .. 17
        ([[-31.0, -2.0], [-31.0, 3.0]], 2, {(2, 0, c) for c in (15, 16, 17)}),
        # leaves the grid at x = 32: only the cells inside (rows 30, 31) are drawn
        ([[28.0, 0.5], [40.0, 0.5]], 1, {(1, 30, 16), (1, 31, 16)}),
    ],
    ids=["along-x", "along-y-boundary", "clipped-at-the-edge"],
)
def test_straight_lines_fill_exactly_their_cells(pts, label: int, expected) -> None:
    mask = rasterize_polylines(torch.tensor([pts]), torch.tensor([label]), 3, GRID, RANGE)
    assert mask.shape == (3, 32, 32) and _cells(mask) == expected


def test_a_long_diagonal_has_no_gap_and_an_empty_map_is_blank() -> None:
    """A 2-point diagonal 40 m long: every drawn cell touches the next (8-neighbourhood), end to end."""
    mask = rasterize_polylines(torch.tensor([[[-20.0, -20.0], [20.0, 20.0]]]), torch.tensor([0]), 3, GRID, RANGE)
    cells = sorted((r, c) for _, r, c in _cells(mask))
    assert cells[0] == (6, 6) and cells[-1] == (26, 26)
    assert all(abs(r2 - r1) <= 1 and abs(c2 - c1) <= 1 for (r1, c1), (r2, c2) in zip(cells, cells[1:], strict=False))
    assert rasterize_polylines(torch.zeros(0, 20, 2), torch.zeros(0, dtype=torch.long), 3, GRID, RANGE).sum() == 0


def test_the_loss_is_low_for_the_drawn_map_and_high_for_its_opposite() -> None:
    pts, labels = [torch.tensor([[[-10.0, 1.0], [10.0, 1.0]]])], [torch.tensor([0])]
    target = rasterize_polylines(pts[0], labels[0], 3, GRID, RANGE)[None]
    right = map_segmentation_loss((target * 2 - 1) * 8.0, pts, labels, RANGE)
    wrong = map_segmentation_loss((1 - target * 2) * 8.0, pts, labels, RANGE)
    assert right < 1e-4 < 1.0 < wrong
    with pytest.raises(ValueError, match="map_bev_seg holds 1 samples, the batch 2"):
        map_segmentation_loss(target, pts * 2, labels * 2, RANGE)


def test_a_batch_draws_each_sample_into_its_own_mask() -> None:
    """Samples with and without elements: the batched targets equal each sample drawn alone."""
    from pipkit.losses.map_raster import map_segmentation_targets

    pts = [torch.tensor([[[-10.0, 1.0], [10.0, 1.0]]]), torch.zeros(0, 2, 2),
           torch.tensor([[[-31.0, -2.0], [-31.0, 3.0]], [[-20.0, -20.0], [20.0, 20.0]]])]
    labels = [torch.tensor([0]), torch.zeros(0, dtype=torch.long), torch.tensor([2, 1])]
    batched = map_segmentation_targets(pts, labels, 3, GRID, RANGE)
    alone = torch.stack([rasterize_polylines(p, lab, 3, GRID, RANGE) for p, lab in zip(pts, labels, strict=True)])
    assert batched.shape == (3, 3, 32, 32) and torch.equal(batched, alone) and batched[1].sum() == 0
    assert map_segmentation_targets([torch.zeros(0, 2, 2)], [torch.zeros(0, dtype=torch.long)], 3, GRID, RANGE).sum() == 0
