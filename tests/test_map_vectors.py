"""GT vectorized map: frame (ego, x forward, y left), classes, closure and clipping.

The tests write a tiny map-expansion JSON of their own (one road divider, one road segment,
one crossing, at known global coordinates) and read it with the real devkit NuScenesMap.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap

from pipkit.data.map_vectors import vectorize_map
from pipkit.geometry import quat_from_yaw, se3

LAYERS = (
    "polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
    "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light", "lane_connector",
)  # fmt: skip
RANGE = (-30.0, 30.0, -15.0, 15.0)
EGO_XY = (120.0, 198.0)


class _MapWriter:
    def __init__(self) -> None:
        self.m: dict = {k: [] for k in LAYERS}
        self.m.update(version="1.3", canvas_edge=[1000.0, 1000.0], arcline_path_3={}, connectivity={})

    def _nodes(self, pts):
        tokens = []
        for x, y in pts:
            tokens.append(f"n{len(self.m['node'])}")
            self.m["node"].append({"token": tokens[-1], "x": x, "y": y})
        return tokens

    def line(self, layer: str, pts) -> None:
        tok = f"l{len(self.m['line'])}"
        self.m["line"].append({"token": tok, "node_tokens": self._nodes(pts)})
        self.m[layer].append({"token": f"{layer}-{len(self.m[layer])}", "line_token": tok})

    def polygon(self, layer: str, pts) -> None:
        tok = f"p{len(self.m['polygon'])}"
        self.m["polygon"].append({"token": tok, "exterior_node_tokens": self._nodes(pts), "holes": []})
        self.m[layer].append({"token": f"{layer}-{len(self.m[layer])}", "polygon_token": tok})


@pytest.fixture(scope="module")
def tiny_map(tmp_path_factory) -> NuScenesMap:
    """Divider y=200 for x in [100, 150]; road x in [90, 160], y in [195, 210]; crossing
    x in [120, 124], y in [197, 203] (global metres)."""
    root = tmp_path_factory.mktemp("tinymap")
    w = _MapWriter()
    w.line("road_divider", [(100.0, 200.0), (150.0, 200.0)])
    w.polygon("road_segment", [(90.0, 195.0), (160.0, 195.0), (160.0, 210.0), (90.0, 210.0)])
    w.polygon("ped_crossing", [(120.0, 197.0), (124.0, 197.0), (124.0, 203.0), (120.0, 203.0)])
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "expansion" / "boston-seaport.json").write_text(json.dumps(w.m))
    return NuScenesMap(dataroot=str(root), map_name="boston-seaport")


def _pose(yaw_rad: float) -> np.ndarray:
    return se3(quat_from_yaw(yaw_rad), [EGO_XY[0], EGO_XY[1], 0.0])


def _expected_ego(global_xy: np.ndarray, yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    d = np.asarray(global_xy, float) - EGO_XY
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, 30.0])
def test_divider_appears_at_expected_ego_offset(tiny_map, yaw_deg: float) -> None:
    """The divider's resampled points lie on the known global line mapped into the ego frame
    (x forward, y left) for three ego headings; fails if the frame is rotated, mirrored or
    offset, or if the clipping to the range is wrong."""
    yaw = math.radians(yaw_deg)
    pts, labels = vectorize_map(tiny_map, _pose(yaw), RANGE, 20)
    assert pts.dtype == np.float32 and pts.shape[1:] == (20, 2) and labels.dtype == np.int64
    dividers = pts[labels == 0]
    assert len(dividers) == 1
    line = dividers[0]
    # every point is on the ego-frame image of the divider y_global = 200
    a = _expected_ego(np.array([100.0, 200.0]), yaw)
    b = _expected_ego(np.array([150.0, 200.0]), yaw)
    direction = (b - a) / np.linalg.norm(b - a)
    rel = line - a
    offset = rel[:, 0] * direction[1] - rel[:, 1] * direction[0]
    np.testing.assert_allclose(offset, 0.0, atol=1e-4)
    assert np.all(line[:, 0] >= RANGE[0] - 1e-4) and np.all(line[:, 0] <= RANGE[1] + 1e-4)
    assert np.all(line[:, 1] >= RANGE[2] - 1e-4) and np.all(line[:, 1] <= RANGE[3] + 1e-4)
    if yaw_deg == 0.0:  # 2 m to the left, spanning the whole x range it covers
        np.testing.assert_allclose(line[:, 1], 2.0, atol=1e-5)
        assert {round(float(line[0, 0]), 3), round(float(line[-1, 0]), 3)} == {-20.0, 30.0}
    if yaw_deg == 90.0:  # 2 m ahead, crossing from left to right
        np.testing.assert_allclose(line[:, 0], 2.0, atol=1e-5)


def test_crossing_is_a_closed_ring_at_the_right_place(tiny_map) -> None:
    """The crossing comes out as one closed ring (first == last point) whose bounding box is the
    known rectangle in the ego frame; fails if rings are left open or mislocated."""
    yaw = math.radians(90.0)
    pts, labels = vectorize_map(tiny_map, _pose(yaw), RANGE, 21)
    rings = pts[labels == 1]
    assert len(rings) == 1
    ring = rings[0]
    np.testing.assert_array_equal(ring[0], ring[-1])
    corners = _expected_ego(np.array([[120.0, 197.0], [124.0, 203.0]]), yaw)
    np.testing.assert_allclose(ring.min(0), corners.min(0), atol=1e-4)
    np.testing.assert_allclose(ring.max(0), corners.max(0), atol=1e-4)


def test_boundary_drops_patch_edges_and_is_open(tiny_map) -> None:
    """The road extends beyond the patch, so its outline is cut into the two kerb lines
    (y = -3 and y = +12 in the ego frame at yaw 0), open, with no segment along the patch
    border; fails if the patch-border edges of the clipped polygon leak in as boundaries."""
    pts, labels = vectorize_map(tiny_map, _pose(0.0), RANGE, 10)
    bounds = pts[labels == 2]
    assert len(bounds) == 2
    ys = sorted(float(b[:, 1].mean()) for b in bounds)
    np.testing.assert_allclose(ys, [-3.0, 12.0], atol=1e-4)
    for b in bounds:
        assert not np.array_equal(b[0], b[-1])
        np.testing.assert_allclose(b[:, 1], b[0, 1], atol=1e-4)


def test_nothing_in_range_gives_empty_arrays(tiny_map) -> None:
    """An ego far from every element gets (0, N_P, 2) points and (0,) labels, not an error."""
    pose = se3(quat_from_yaw(0.0), [800.0, 800.0, 0.0])
    pts, labels = vectorize_map(tiny_map, pose, RANGE, 20)
    assert pts.shape == (0, 20, 2) and labels.shape == (0,)
