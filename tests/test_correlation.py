"""local_correlation: the cost volume the velocity head can read (pipkit.models.ops.correlation)."""

from __future__ import annotations

import pytest
import torch

from pipkit.models.ops import correlation_shifts, local_correlation


def test_shifts_are_row_major_dy_outer() -> None:
    """radius 1: 9 shifts (-1,-1), (-1,0), ..., (1,1); the centre (0, 0) is channel 4."""
    shifts = correlation_shifts(1)
    assert shifts.tolist() == [[-1, -1], [-1, 0], [-1, 1], [0, -1], [0, 0], [0, 1], [1, -1], [1, 0], [1, 1]]
    assert correlation_shifts(0).tolist() == [[0, 0]]


@pytest.mark.parametrize(("dy", "dx"), [(0, 0), (1, 2), (-2, 1), (2, -2)], ids=["still", "down-right", "up-right", "down-left"])
def test_an_object_moved_by_a_shift_peaks_at_that_shift(dy: int, dx: int) -> None:
    """One feature vector at (4, 5) now, the same vector at (4 + dy, 5 + dx) before, random noise-free
    background of zeros: at (4, 5) the channel of (dy, dx) is 1 (cosine of equal vectors), every other 0."""
    torch.manual_seed(0)
    feature = torch.randn(8)
    current, previous = torch.zeros(1, 8, 10, 12), torch.zeros(1, 8, 10, 12)
    current[0, :, 4, 5] = feature
    previous[0, :, 4 + dy, 5 + dx] = feature
    corr = local_correlation(current, previous, radius=2)
    assert corr.shape == (1, 25, 10, 12)
    k = correlation_shifts(2).tolist().index([dy, dx])
    expected = torch.zeros(25)
    expected[k] = 1.0
    assert torch.allclose(corr[0, :, 4, 5], expected, atol=1e-6)


def test_values_are_cosines_and_zero_outside_the_grid() -> None:
    """Against a hand-computed cosine: cell (0, 0) with its right neighbour before; the shift (-1, 0)
    from row 0 leaves the grid and reads 0; the cosine does not depend on the feature scale."""
    current = torch.tensor([[[1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]]).unsqueeze(0)  # (1, 2, 2, 2)
    previous = torch.tensor([[[0.0, 3.0], [0.0, 0.0]], [[0.0, 4.0], [0.0, 0.0]]]).unsqueeze(0)
    corr = local_correlation(current, 10.0 * previous, radius=1)
    shifts = correlation_shifts(1).tolist()
    assert corr[0, shifts.index([0, 1]), 0, 0].item() == pytest.approx(3.0 / 5.0)
    assert corr[0, shifts.index([-1, 0]), 0, 0].item() == 0.0
    assert corr[0, shifts.index([0, 0]), 0, 0].item() == 0.0


@pytest.mark.parametrize("radius", [0, 1, 3], ids=["r0", "r1", "r3"])
def test_random_grids_equal_the_cosine_cell_by_cell(radius: int) -> None:
    """On random (2, 5, 7, 9) grids every channel at every cell is the cosine of the two feature vectors
    (a loop over shifts and cells), and 0 where the shifted cell leaves the grid."""
    torch.manual_seed(1)
    current, previous = torch.randn(2, 5, 7, 9), torch.randn(2, 5, 7, 9)
    corr = local_correlation(current, previous, radius)
    expected = torch.zeros_like(corr)
    for k, (dy, dx) in enumerate(correlation_shifts(radius).tolist()):
        for i in range(7):
            for j in range(9):
                if 0 <= i + dy < 7 and 0 <= j + dx < 9:
                    expected[:, k, i, j] = torch.cosine_similarity(current[:, :, i, j], previous[:, :, i + dy, j + dx])
    assert torch.allclose(corr, expected, atol=1e-6)


def test_gradient_reaches_both_grids() -> None:
    current = torch.randn(2, 4, 6, 6, requires_grad=True)
    previous = torch.randn(2, 4, 6, 6, requires_grad=True)
    local_correlation(current, previous, 1).square().sum().backward()
    assert current.grad.abs().sum() > 0 and previous.grad.abs().sum() > 0


@pytest.mark.parametrize(("shapes", "radius", "match"), [
    (((1, 4, 6, 6), (1, 4, 6, 5)), 1, "one shape"),
    (((4, 6, 6), (4, 6, 6)), 1, r"\(B, C, H, W\)"),
    (((1, 4, 6, 6), (1, 4, 6, 6)), -1, "radius must be >= 0"),
], ids=["shape-mismatch", "not-4d", "negative-radius"])
def test_bad_input_is_refused(shapes, radius: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        local_correlation(torch.zeros(shapes[0]), torch.zeros(shapes[1]), radius)


def test_shift_targets_are_one_hot_on_whole_shifts_and_bilinear_between() -> None:
    """2 m cells, 0.5 s: (-4, 0) m/s moved -1 row, so it sat at shift (+1, 0): one-hot there; (-2, 3) m/s is
    shift (0.5, -0.75): weights 0.5 * 0.25, 0.5 * 0.75 on the 4 neighbours; every row's expected velocity
    is its GT; 20 m/s along x clamps to the window's edge, 2 cells = 8 m/s."""
    from pipkit.models.heads.velocity import shift_targets, shift_velocities_mps

    grid, bev_range, r = (32, 16), (-32.0, 32.0, -16.0, 16.0), 2
    velocity = torch.tensor([[-4.0, 0.0], [-2.0, 3.0], [20.0, 0.0], [1.3, -2.7]])
    target = shift_targets(velocity, r, grid, bev_range, 0.5)
    shifts = correlation_shifts(r).tolist()
    assert target.shape == (4, 25) and torch.allclose(target.sum(1), torch.ones(4))
    assert target[0, shifts.index([1, 0])] == 1.0
    expected = {(0, -1): 0.5 * 0.75, (0, 0): 0.5 * 0.25, (1, -1): 0.5 * 0.75, (1, 0): 0.5 * 0.25}
    for (dy, dx), weight in expected.items():
        assert target[1, shifts.index([dy, dx])].item() == pytest.approx(weight)
    table = shift_velocities_mps(r, grid, bev_range, 0.5)
    assert torch.allclose(target @ table, torch.tensor([[-4.0, 0.0], [-2.0, 3.0], [8.0, 0.0], [1.3, -2.7]]), atol=1e-5)


def test_det_vel_shift_is_the_cross_entropy_at_the_gt_centre() -> None:
    """A GT box at the centre of cell (20, 10) driving (-4, 0) m/s: logits 0 everywhere give ln 25; a logit
    of 30 on its shift (+1, 0) at that cell gives ~0; the same logit on another shift gives ~30."""
    from pipkit.losses.det_map import DetLoss

    loss = DetLoss(bev_range_m=(-32.0, 32.0, -16.0, 16.0), velocity_shift={"radius": 2, "frame_interval_s": 0.5})
    x, y = -32.0 + 20.5 * 2.0, -16.0 + 10.5 * 2.0
    gt = [torch.tensor([[x, y, 0.0, 2.0, 4.0, 1.5, 0.0, -4.0, 0.0]])]
    logits = torch.zeros(1, 25, 32, 16)
    assert loss.velocity_shift_loss(logits, gt).item() == pytest.approx(torch.log(torch.tensor(25.0)).item())
    right, wrong = logits.clone(), logits.clone()
    right[0, correlation_shifts(2).tolist().index([1, 0]), 20, 10] = 30.0
    wrong[0, correlation_shifts(2).tolist().index([-1, 0]), 20, 10] = 30.0
    assert loss.velocity_shift_loss(right, gt).item() < 1e-6
    assert loss.velocity_shift_loss(wrong, gt).item() == pytest.approx(30.0, abs=1e-3)
    assert loss.velocity_shift_loss(logits, [torch.zeros(0, 9)]).item() == 0.0


def test_det_vel_shift_window_scores_the_cells_around_each_gt_centre() -> None:
    """velocity_shift_window=1, the GT of the test above: a logit of 30 on its shift at the centre cell only
    leaves the 8 neighbours at ln 25, so the GT's mean is 8/9 ln 25; on all 9 cells it is ~0. A GT in the
    grid's corner cell averages over its 4 cells inside the grid (still ln 25 at zero logits, nothing read
    outside). A negative or fractional window is refused, naming the option."""
    from pipkit.losses.det_map import DetLoss

    loss = DetLoss(bev_range_m=(-32.0, 32.0, -16.0, 16.0), velocity_shift={"radius": 2, "frame_interval_s": 0.5},
                   velocity_shift_window=1)
    x, y = -32.0 + 20.5 * 2.0, -16.0 + 10.5 * 2.0
    gt = [torch.tensor([[x, y, 0.0, 2.0, 4.0, 1.5, 0.0, -4.0, 0.0]])]
    k = correlation_shifts(2).tolist().index([1, 0])
    centre_only = torch.zeros(1, 25, 32, 16)
    centre_only[0, k, 20, 10] = 30.0
    ln25 = torch.log(torch.tensor(25.0)).item()
    assert loss.velocity_shift_loss(centre_only, gt).item() == pytest.approx(8 / 9 * ln25, abs=1e-4)
    window = torch.zeros(1, 25, 32, 16)
    window[0, k, 19:22, 9:12] = 30.0
    assert loss.velocity_shift_loss(window, gt).item() < 1e-6
    corner = [torch.tensor([[-32.0 + 0.5 * 2.0, -16.0 + 0.5 * 2.0, 0.0, 2.0, 4.0, 1.5, 0.0, -4.0, 0.0]])]
    assert loss.velocity_shift_loss(torch.zeros(1, 25, 32, 16), corner).item() == pytest.approx(ln25, abs=1e-5)
    corner_right = torch.zeros(1, 25, 32, 16)
    corner_right[0, k, 0:2, 0:2] = 30.0
    assert loss.velocity_shift_loss(corner_right, corner).item() < 1e-6
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="loss.det.velocity_shift_window"):
            DetLoss(bev_range_m=(-32.0, 32.0, -16.0, 16.0), velocity_shift_window=bad)


def test_det_vel_shift_is_the_mean_over_the_gt() -> None:
    """Two GT: one moving at 4 m/s whose shift logit is 30 on a wrong shift (cross-entropy ~30), one standing
    whose zero shift has logit 30 (~0): the term is their mean, 15."""
    from pipkit.losses.det_map import DetLoss

    loss = DetLoss(bev_range_m=(-32.0, 32.0, -16.0, 16.0), velocity_shift={"radius": 2, "frame_interval_s": 0.5})
    shifts = correlation_shifts(2).tolist()
    cell_m = lambda i, j: (-32.0 + (i + 0.5) * 2.0, -16.0 + (j + 0.5) * 2.0)  # noqa: E731
    (xm, ym), (xs, ys) = cell_m(20, 10), cell_m(5, 5)
    gt = [torch.tensor([[xm, ym, 0.0, 2.0, 4.0, 1.5, 0.0, -4.0, 0.0], [xs, ys, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]])]
    logits = torch.zeros(1, 25, 32, 16)
    logits[0, shifts.index([-1, 0]), 20, 10] = 30.0  # the moving GT's shift is (1, 0): this is wrong
    logits[0, shifts.index([0, 0]), 5, 5] = 30.0  # the standing GT's zero shift: right
    assert loss.velocity_shift_loss(logits, gt).item() == pytest.approx(15.0, abs=1e-3)
