"""Endpoint anchors (k-means) of the motion loss's anchor assignment, and the script that prints them."""

from __future__ import annotations

import numpy as np
import pytest

from pipkit.losses.anchors import endpoint_displacements, kmeans_anchors, symmetric_copies


def test_three_separated_clusters_give_their_means_nearest_the_origin_first() -> None:
    """Points around (0, 0), (30, 0) and (0, -10), 20 each with +-0.5 m jitter: the anchors are the three
    cluster means (to 1e-9 of the hand mean), in order of distance from the origin; the same seed repeats."""
    rng = np.random.default_rng(3)
    centres = np.array([[30.0, 0.0], [0.0, 0.0], [0.0, -10.0]])
    pts = np.concatenate([c + rng.uniform(-0.5, 0.5, size=(20, 2)) for c in centres])
    anchors = kmeans_anchors(pts, 3, seed=0)
    expected = np.stack([pts[20:40].mean(0), pts[40:60].mean(0), pts[0:20].mean(0)])
    np.testing.assert_allclose(anchors, expected, atol=1e-9)
    np.testing.assert_array_equal(kmeans_anchors(pts, 3, seed=0), anchors)


def test_one_anchor_is_the_mean_and_k_equal_to_n_returns_the_points() -> None:
    pts = np.array([[1.0, 2.0], [3.0, 4.0], [-2.0, 0.0]])
    np.testing.assert_allclose(kmeans_anchors(pts, 1), [[2.0 / 3.0, 2.0]])
    np.testing.assert_allclose(kmeans_anchors(pts, 3), [[-2.0, 0.0], [1.0, 2.0], [3.0, 4.0]])  # norms 2, 2.24, 5


@pytest.mark.parametrize(
    ("points", "k", "message"),
    [
        (np.zeros((4, 3)), 2, r"must be \(N, 2\)"),
        (np.array([[0.0, np.nan], [1.0, 1.0]]), 1, "finite"),
        (np.zeros((2, 2)), 3, "k must be in 1..2"),
        (np.zeros((2, 2)), 0, "k must be in 1..2"),
    ],
    ids=["three-columns", "nan", "k-above-n", "k-zero"],
)
def test_bad_points_or_k_are_a_value_error(points: np.ndarray, k: int, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        kmeans_anchors(points, k)


def test_endpoint_displacements_keep_dynamic_in_range_agents_with_a_full_future() -> None:
    """Of five agents two are kept: the car at (1, 2) ending at (7, 2), and the one at x = 32 on the grid's
    edge (kept, as the detection loss keeps it) ending at (30, 1). The cone (class 9) is static, the
    pedestrian (8) misses a step, the car at x = 40 lies outside x <= 32. A record without agents adds nothing."""
    boxes = np.zeros((5, 9))
    boxes[:, :2] = [[1, 2], [0, 0], [3, 3], [40, 0], [32, 0]]
    future = np.zeros((5, 2, 2))
    future[0] = [[4, 2], [7, 2]]
    future[4] = [[31, 0], [30, 1]]
    valid = np.ones((5, 2), bool)
    valid[2, 1] = False
    rec = {"gt_boxes": boxes, "gt_labels": np.array([0, 9, 8, 0, 0]), "gt_future": future, "gt_future_valid": valid}
    empty = {"gt_boxes": np.zeros((0, 9)), "gt_labels": np.zeros(0, int), "gt_future": np.zeros((0, 2, 2)),
             "gt_future_valid": np.zeros((0, 2), bool)}
    got = endpoint_displacements([rec, empty], (-32.0, 32.0, -32.0, 32.0))
    np.testing.assert_allclose(got, [[6.0, 0.0], [-2.0, 1.0]])


def test_endpoint_displacements_in_the_agent_frame_rotate_by_the_velocity_or_the_yaw() -> None:
    """frame=agent: a car driving along -x at 8 m/s ends (-40, +3) from its centre: forward 40 m, 3 m to
    its right, i.e. (40, -3) in its frame. A car standing (0.5 m/s < 1 m/s) with yaw +pi/2 ends (-2, 1):
    its frame's x is the ego +y, so (1, 2). The ego-frame call returns the raw displacements."""
    boxes = np.zeros((2, 9))
    boxes[0, 7:9] = [-8.0, 0.0]
    boxes[1, 6], boxes[1, 7:9] = np.pi / 2, [0.0, 0.5]
    future = np.zeros((2, 2, 2))
    future[0, -1], future[1, -1] = [-40.0, 3.0], [-2.0, 1.0]
    rec = {"gt_boxes": boxes, "gt_labels": np.array([0, 0]), "gt_future": future,
           "gt_future_valid": np.ones((2, 2), bool)}
    bev = (-32.0, 32.0, -32.0, 32.0)
    np.testing.assert_allclose(endpoint_displacements([rec], bev, frame="agent"), [[40.0, -3.0], [1.0, 2.0]],
                               atol=1e-9)
    np.testing.assert_allclose(endpoint_displacements([rec], bev), [[-40.0, 3.0], [-2.0, 1.0]])
    with pytest.raises(ValueError, match="frame must be ego or agent"):
        endpoint_displacements([rec], bev, frame="world")


@pytest.mark.parametrize(
    ("symmetry", "expected"),
    [
        ("none", [[3.0, 1.0]]),
        ("mirror", [[3.0, 1.0], [3.0, -1.0]]),
        ("rot4", [[3.0, 1.0], [-1.0, 3.0], [-3.0, -1.0], [1.0, -3.0]]),
    ],
    ids=["none", "mirror", "rot4"],
)
def test_symmetric_copies_by_hand(symmetry: str, expected: list[list[float]]) -> None:
    """(3, 1) mirrored is (3, -1); turned left by 90, 180, 270 degrees it is (-1, 3), (-3, -1), (1, -3)."""
    np.testing.assert_allclose(symmetric_copies(np.array([[3.0, 1.0]]), symmetry), expected, atol=1e-12)


def test_rot4_anchors_cover_a_direction_the_points_lack() -> None:
    """Endpoints only standing or 30 m ahead give no anchor to the left; with rot4 copies, K = 5 gives
    the standing cluster and one anchor 30 m along each of the four axes."""
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(0, 0.3, (40, 2)), [30.0, 0.0] + rng.normal(0, 0.3, (40, 2))])
    plain = kmeans_anchors(pts, 2, seed=0)
    assert not (plain[:, 1] > 10).any()
    anchors = kmeans_anchors(symmetric_copies(pts, "rot4"), 5, seed=0)
    assert np.linalg.norm(anchors[0]) < 0.5
    ends = sorted(map(tuple, np.round(anchors[1:] / 30.0)))
    assert ends == [(-1.0, 0.0), (0.0, -1.0), (0.0, 1.0), (1.0, 0.0)]


def test_unknown_symmetry_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="symmetry must be one of none, mirror, rot4"):
        symmetric_copies(np.zeros((1, 2)), "rot8")
