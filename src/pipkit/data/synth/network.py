"""Road network of one synthetic map: a street grid with 4-way (and T/L) intersections.

Each map is an axis-aligned grid of ``grid_size`` x ``grid_size`` intersections with
random street spacing and a random lane count and lane width per street. Traffic drives
on the right. Intersections are connected by straight lane connectors and by arc-line
turns (LSL / RSR shapes as the nuScenes map expansion uses them). Everything here is in
nuScenes' global (map) frame, metres.

Conventions: direction vectors E=(1,0), N=(0,1), W=(-1,0), S=(0,-1); lane 0 is the lane
next to the road divider, lane k-1 the kerb lane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

from pipkit.data.synth.util import make_token, rng_for

DIRS: dict[str, tuple[int, int]] = {"E": (1, 0), "N": (0, 1), "W": (-1, 0), "S": (0, -1)}
OPPOSITE: dict[str, str] = {"E": "W", "W": "E", "N": "S", "S": "N"}
CORNER_MARGIN_M = 5.0
"""How far an intersection box reaches past the crossing street's kerb (sets turn radii)."""
WALKWAY_WIDTH_M = 4.0
CROSSING_WIDTH_M = 3.5
MAP_MARGIN_M = 60.0
LANE_RESOLUTION_M = 0.5


@dataclass
class Lane:
    """A lane or lane connector. ``poses`` (P, 3) x, y, yaw sampled every ~0.5 m."""

    token: str
    arcline: list[dict]
    poses: np.ndarray
    width_m: float
    is_connector: bool
    maneuver: str  # "lane", "straight", "left", "right"
    is_kerb: bool = False  # the rightmost lane of its road block
    outgoing: list[str] = field(default_factory=list)
    incoming: list[str] = field(default_factory=list)

    @property
    def length_m(self) -> float:
        return float(sum(sum(p["segment_length"]) for p in self.arcline))


@dataclass
class Crossing:
    """A ped crossing: polygon (4, 2) and the two walk end points (2, 2) on either kerb."""

    token: str
    polygon: np.ndarray
    ends: np.ndarray
    road_segment_token: str


@dataclass
class Network:
    """Everything one map holds, in global coordinates."""

    location: str
    canvas_m: tuple[float, float]
    lanes: dict[str, Lane]
    road_segments: list[dict]  # {"token", "polygon" (K,2), "is_intersection"}
    road_blocks: list[dict]  # {"token", "polygon", "road_segment_token"}
    lane_polygons: dict[str, np.ndarray]  # lane token -> (K, 2), lanes and connectors
    crossings: list[Crossing]
    blocks: list[Polygon]  # kerb outline of each city block (walkway outer edge)
    walkways: list[Polygon]  # walkway rings (block minus its inner part)
    lane_dividers: list[np.ndarray]  # (P, 2) polylines between same-direction lanes
    road_dividers: list[dict]  # {"points" (P,2), "road_segment_token"}
    drivable: Polygon
    street_lanes: list[str] = field(default_factory=list)  # tokens of non-connector lanes


def arc_turn(start: tuple[float, float, float], end: tuple[float, float, float]) -> dict:
    """Arcline path from ``start`` to ``end`` poses (x, y, yaw) whose yaws differ by +-90 deg
    or 0 (straight). Returns the nuScenes ``arcline_path_3`` record."""
    x0, y0, h0 = start
    dx_g, dy_g = end[0] - x0, end[1] - y0
    fwd = dx_g * math.cos(h0) + dy_g * math.sin(h0)
    left = -dx_g * math.sin(h0) + dy_g * math.cos(h0)
    rec = {"start_pose": [x0, y0, h0], "end_pose": list(end)}
    if abs(left) < 1e-6:
        rec.update(shape="LSL", radius=999.0, segment_length=[0.0, fwd, 0.0])
        return rec
    side = abs(left)
    shape = "LSL" if left > 0 else "RSR"
    if fwd >= side:  # straight first, then a quarter circle of radius |left|
        rec.update(shape=shape, radius=side, segment_length=[0.0, fwd - side, side * math.pi / 2])
    else:  # quarter circle of radius fwd, then straight
        rec.update(shape=shape, radius=fwd, segment_length=[fwd * math.pi / 2, side - fwd, 0.0])
    return rec


def lane_polygon(poses: np.ndarray, width_m: float) -> np.ndarray:
    """Outline (K, 2) of a lane of ``width_m`` around centre ``poses`` (P, 3): left side
    forward, then right side backward (counter-clockwise)."""
    pts = poses[:: max(1, len(poses) // 8)] if len(poses) > 10 else poses
    if not np.allclose(pts[-1], poses[-1]):
        pts = np.vstack([pts, poses[-1:]])
    normal = np.stack([-np.sin(pts[:, 2]), np.cos(pts[:, 2])], axis=1)
    left = pts[:, :2] + normal * width_m / 2
    right = pts[:, :2] - normal * width_m / 2
    return np.vstack([left, right[::-1]])


def discretize_arcline(arc: dict, resolution_m: float) -> np.ndarray:
    """Poses (P, 3) x, y, yaw every ~``resolution_m`` along an arcline path (same geometry as
    the devkit's ``discretize_lane``; written here to keep the devkit out of the workers)."""
    signs = {"L": 1.0, "R": -1.0, "S": 0.0}
    x, y, yaw = (float(v) for v in arc["start_pose"])
    out = [(x, y, yaw)]
    for kind, length in zip(arc["shape"], arc["segment_length"], strict=False):
        if length <= 1e-9:
            continue
        curv = signs[kind] / arc["radius"]
        n = max(1, int(math.ceil(length / resolution_m)))
        s = np.linspace(0.0, length, n + 1)[1:]
        if abs(curv) < 1e-9:
            xs, ys, yaws = x + s * math.cos(yaw), y + s * math.sin(yaw), np.full_like(s, yaw)
        else:
            yaws = yaw + curv * s
            xs = x + (np.sin(yaws) - math.sin(yaw)) / curv
            ys = y - (np.cos(yaws) - math.cos(yaw)) / curv
        out.extend(zip(xs.tolist(), ys.tolist(), yaws.tolist(), strict=False))
        x, y, yaw = out[-1]
    return np.asarray(out, dtype=np.float64)


def _make_lane(token: str, arcline: dict, width_m: float, connector: bool, maneuver: str) -> Lane:
    poses = discretize_arcline(arcline, LANE_RESOLUTION_M)
    return Lane(token, [arcline], poses, width_m, connector, maneuver)


@dataclass
class _Grid:
    xs: np.ndarray  # (nx,) street x of each vertical street
    ys: np.ndarray  # (ny,)
    lanes_v: np.ndarray  # lanes per direction of each vertical street
    lanes_h: np.ndarray
    width_v: np.ndarray  # lane width of each vertical street
    width_h: np.ndarray

    def half_road(self, axis: str, idx: int) -> float:
        """Half road width of vertical ('v') or horizontal ('h') street ``idx``."""
        if axis == "v":
            return float(self.lanes_v[idx] * self.width_v[idx])
        return float(self.lanes_h[idx] * self.width_h[idx])

    def box_half(self, i: int, j: int) -> tuple[float, float]:
        """Half extents (x, y) of intersection (i, j)'s box."""
        return self.half_road("v", i) + CORNER_MARGIN_M, self.half_road("h", j) + CORNER_MARGIN_M


def _sample_grid(location: str, seed: int, grid_size: int, block_min_m: float, block_max_m: float,
                 lanes_min: int, lanes_max: int) -> _Grid:
    rng = rng_for("grid", seed, location)
    n = grid_size

    def coords() -> np.ndarray:
        gaps = rng.uniform(block_min_m, block_max_m, size=n - 1)
        return MAP_MARGIN_M + np.concatenate([[0.0], np.cumsum(gaps)])

    xs, ys = coords(), coords()
    lanes_v = rng.integers(lanes_min, lanes_max + 1, size=n)
    lanes_h = rng.integers(lanes_min, lanes_max + 1, size=n)
    width_v = np.round(rng.uniform(3.2, 3.8, size=n), 2)
    width_h = np.round(rng.uniform(3.2, 3.8, size=n), 2)
    return _Grid(xs, ys, lanes_v, lanes_h, width_v, width_h)


def _right_normal(d: tuple[int, int]) -> tuple[int, int]:
    return d[1], -d[0]


def _lane_offset_point(centre: np.ndarray, d: tuple[int, int], lane: int, width_m: float) -> np.ndarray:
    r = np.asarray(_right_normal(d), dtype=np.float64)
    return centre + r * (lane + 0.5) * width_m


class _Builder:
    """Accumulates lanes, segments and per-node lane ends while the grid is walked."""

    def __init__(self, location: str, seed: int, grid: _Grid) -> None:
        self.loc, self.seed, self.g = location, seed, grid
        self.lanes: dict[str, Lane] = {}
        self.lane_polys: dict[str, np.ndarray] = {}
        self.segments: list[dict] = []
        self.blocks_rb: list[dict] = []
        self.lane_dividers: list[np.ndarray] = []
        self.road_dividers: list[dict] = []
        self.ends_in: dict[tuple[int, int, str], list[str]] = {}  # lanes arriving at node via arm
        self.ends_out: dict[tuple[int, int, str], list[str]] = {}  # lanes leaving node via arm
        self.arm_segment: dict[tuple[int, int, str], str] = {}

    def node_xy(self, i: int, j: int) -> np.ndarray:
        return np.array([self.g.xs[i], self.g.ys[j]], dtype=np.float64)

    def street(self, arm: str, i: int, j: int) -> tuple[int, float]:
        """(lanes per direction, lane width) of the street leaving node (i, j) via ``arm``."""
        if arm in ("E", "W"):
            return int(self.g.lanes_h[j]), float(self.g.width_h[j])
        return int(self.g.lanes_v[i]), float(self.g.width_v[i])

    def box_along(self, i: int, j: int, arm: str) -> float:
        ex, ey = self.g.box_half(i, j)
        return ex if arm in ("E", "W") else ey

    def add_segment(self, a: tuple[int, int], arm: str) -> None:
        """Street segment from node ``a`` leaving via ``arm`` to the neighbouring node."""
        d = DIRS[arm]
        b = (a[0] + d[0], a[1] + d[1])
        k, w = self.street(arm, *a)
        dv = np.asarray(d, dtype=np.float64)
        p0 = self.node_xy(*a) + dv * self.box_along(*a, arm)
        p1 = self.node_xy(*b) - dv * self.box_along(*b, OPPOSITE[arm])
        seg_tok = make_token(self.loc, self.seed, "segment", a, arm)
        normal = np.asarray(_right_normal(d), dtype=np.float64)
        half = k * w
        poly = np.array([p0 - normal * half, p1 - normal * half, p1 + normal * half, p0 + normal * half])
        self.segments.append({"token": seg_tok, "polygon": poly, "is_intersection": False})
        self.arm_segment[(a[0], a[1], arm)] = seg_tok
        self.arm_segment[(b[0], b[1], OPPOSITE[arm])] = seg_tok
        self.road_dividers.append({"points": np.array([p0, p1]), "road_segment_token": seg_tok})
        for side, (start, end, dd, na, nb) in enumerate(((p0, p1, d, a, b), (p1, p0, (-d[0], -d[1]), b, a))):
            self._add_direction(seg_tok, side, start, end, dd, na, nb, k, w)

    def _add_direction(self, seg_tok: str, side: int, start: np.ndarray, end: np.ndarray,
                       d: tuple[int, int], na: tuple[int, int], nb: tuple[int, int], k: int, w: float) -> None:
        yaw = math.atan2(d[1], d[0])
        normal = np.asarray(_right_normal(d), dtype=np.float64)
        rb_poly = np.array([start, end, end + normal * k * w, start + normal * k * w])
        self.blocks_rb.append({"token": make_token(self.loc, self.seed, "road_block", seg_tok, side),
                               "polygon": rb_poly, "road_segment_token": seg_tok})
        arm_out = _arm_of(d)
        tokens = []
        for lane in range(k):
            s, e = _lane_offset_point(start, d, lane, w), _lane_offset_point(end, d, lane, w)
            tok = make_token(self.loc, self.seed, "lane", seg_tok, side, lane)
            arc = arc_turn((float(s[0]), float(s[1]), yaw), (float(e[0]), float(e[1]), yaw))
            self.lanes[tok] = _make_lane(tok, arc, w, False, "lane")
            self.lanes[tok].is_kerb = lane == k - 1
            self.lane_polys[tok] = lane_polygon(self.lanes[tok].poses, w)
            tokens.append(tok)
            if lane > 0:
                self.lane_dividers.append(np.array([start + normal * lane * w, end + normal * lane * w]))
        self.ends_out[(na[0], na[1], arm_out)] = tokens
        self.ends_in[(nb[0], nb[1], OPPOSITE[arm_out])] = tokens


def _arm_of(d: tuple[int, int]) -> str:
    return next(name for name, v in DIRS.items() if v == d)


def _turn_lanes(k_in: int, maneuver: str, has: dict[str, bool]) -> list[int]:
    """Incoming lane indices allowed to make ``maneuver`` (0 = next to the divider)."""
    if maneuver == "straight":
        return list(range(k_in))
    other = "right" if maneuver == "left" else "left"
    if has["straight"]:
        return [0] if maneuver == "left" else [k_in - 1]
    if not has[other]:
        return list(range(k_in))
    if maneuver == "left":
        return list(range(max(1, (k_in + 1) // 2)))
    return list(range(k_in // 2, k_in))


def _classify(arm_in: str, arm_out: str) -> str:
    d_in = tuple(-c for c in DIRS[arm_in])
    d_out = DIRS[arm_out]
    if d_out == d_in:
        return "straight"
    return "left" if d_out == (-d_in[1], d_in[0]) else "right"


def _add_intersection(bld: _Builder, i: int, j: int, arms: list[str]) -> None:
    """Intersection road segment plus every lane connector of node (i, j)."""
    ex, ey = bld.g.box_half(i, j)
    c = bld.node_xy(i, j)
    tok = make_token(bld.loc, bld.seed, "intersection", i, j)
    poly = np.array([[c[0] - ex, c[1] - ey], [c[0] + ex, c[1] - ey], [c[0] + ex, c[1] + ey], [c[0] - ex, c[1] + ey]])
    bld.segments.append({"token": tok, "polygon": poly, "is_intersection": True})
    for a in arms:
        ins = bld.ends_in[(i, j, a)]
        outs_by_arm = {b: bld.ends_out[(i, j, b)] for b in arms if b != a}
        has = {"straight": False, "left": False, "right": False}
        for b in outs_by_arm:
            has[_classify(a, b)] = True
        for b, outs in outs_by_arm.items():
            man = _classify(a, b)
            allowed = _turn_lanes(len(ins), man, has)
            for rank, l_in in enumerate(allowed):
                if man == "straight":
                    l_out = min(l_in, len(outs) - 1)
                elif man == "left":
                    l_out = min(rank, len(outs) - 1)
                else:
                    l_out = len(outs) - 1 - min(len(allowed) - 1 - rank, len(outs) - 1)
                _connect(bld, ins[l_in], outs[l_out], man, (i, j, a, b, l_in))


def _connect(bld: _Builder, lane_in: str, lane_out: str, maneuver: str, key: tuple) -> None:
    start = tuple(float(v) for v in bld.lanes[lane_in].arcline[-1]["end_pose"])
    end = tuple(float(v) for v in bld.lanes[lane_out].arcline[0]["start_pose"])
    tok = make_token(bld.loc, bld.seed, "connector", *key)
    width = bld.lanes[lane_in].width_m
    lane = _make_lane(tok, arc_turn(start, end), width, True, maneuver)  # type: ignore[arg-type]
    lane.incoming.append(lane_in)
    lane.outgoing.append(lane_out)
    bld.lanes[tok] = lane
    bld.lane_polys[tok] = lane_polygon(lane.poses, width)
    bld.lanes[lane_in].outgoing.append(tok)
    bld.lanes[lane_out].incoming.append(tok)


def _node_arms(i: int, j: int, n: int) -> list[str]:
    arms = []
    if i < n - 1:
        arms.append("E")
    if j < n - 1:
        arms.append("N")
    if i > 0:
        arms.append("W")
    if j > 0:
        arms.append("S")
    return arms


_ARM_BLOCKS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    "E": ((0, -1), (0, 0)), "N": ((-1, 0), (0, 0)), "W": ((-1, -1), (-1, 0)), "S": ((-1, -1), (0, -1)),
}
"""Offsets of the two city blocks on either side of an intersection arm."""


def _block_polygons(bld: _Builder, n: int) -> dict[tuple[int, int], Polygon]:
    """Kerb outline of every city block: the rectangle between the roads, minus the
    intersection boxes' corners (so turning lanes stay on the road)."""
    g, out = bld.g, {}
    boxes = {}
    for i in range(n):
        for j in range(n):
            ex, ey = g.box_half(i, j)
            boxes[(i, j)] = box(g.xs[i] - ex, g.ys[j] - ey, g.xs[i] + ex, g.ys[j] + ey)
    for i in range(n - 1):
        for j in range(n - 1):
            rect = box(g.xs[i] + g.half_road("v", i), g.ys[j] + g.half_road("h", j),
                       g.xs[i + 1] - g.half_road("v", i + 1), g.ys[j + 1] - g.half_road("h", j + 1))
            cut = unary_union([boxes[(i + di, j + dj)] for di in (0, 1) for dj in (0, 1)])
            out[(i, j)] = rect.difference(cut)
    return out


def _add_crossings(bld: _Builder, n: int, blocks: dict, rng: np.random.Generator) -> list[Crossing]:
    crossings = []
    for i in range(n):
        for j in range(n):
            for arm in _node_arms(i, j, n):
                sides = [(i + di, j + dj) for di, dj in _ARM_BLOCKS[arm]]
                if not all(s in blocks for s in sides) or rng.random() > 0.75:
                    continue
                d = np.asarray(DIRS[arm], dtype=np.float64)
                across = np.array([-d[1], d[0]])
                k, w = bld.street(arm, i, j)
                half = k * w
                near = bld.node_xy(i, j) + d * (bld.box_along(i, j, arm) + 1.0)
                far = near + d * CROSSING_WIDTH_M
                poly = np.array([near - across * half, far - across * half, far + across * half, near + across * half])
                mid = (near + far) / 2
                reach = half + WALKWAY_WIDTH_M * 0.5
                ends = np.array([mid - across * reach, mid + across * reach])
                tok = make_token(bld.loc, bld.seed, "ped_crossing", i, j, arm)
                crossings.append(Crossing(tok, poly, ends, bld.arm_segment[(i, j, arm)]))
    return crossings


def build_network(location: str, seed: int, grid_size: int, block_min_m: float, block_max_m: float,
                  lanes_min: int, lanes_max: int) -> Network:
    """Sample the street grid of ``location`` and derive all map layers from it."""
    grid = _sample_grid(location, seed, grid_size, block_min_m, block_max_m, lanes_min, lanes_max)
    bld, n = _Builder(location, seed, grid), grid_size
    for i in range(n):
        for j in range(n):
            if i < n - 1:
                bld.add_segment((i, j), "E")
            if j < n - 1:
                bld.add_segment((i, j), "N")
    for i in range(n):
        for j in range(n):
            _add_intersection(bld, i, j, _node_arms(i, j, n))
    blocks = _block_polygons(bld, n)
    crossings = _add_crossings(bld, n, blocks, rng_for("crossings", seed, location))
    walkways = [b.difference(b.buffer(-WALKWAY_WIDTH_M, join_style=2)) for b in blocks.values()]
    drivable = unary_union([Polygon(s["polygon"]) for s in bld.segments])
    canvas = (float(grid.xs[-1] + MAP_MARGIN_M), float(grid.ys[-1] + MAP_MARGIN_M))
    street = [t for t, lane in bld.lanes.items() if not lane.is_connector]
    return Network(location, canvas, bld.lanes, bld.segments, bld.blocks_rb, bld.lane_polys, crossings,
                   list(blocks.values()), walkways, bld.lane_dividers, bld.road_dividers, drivable, street)
