"""Agents of one scene: spawning near the ego route and a simple traffic simulation.

Vehicles and cyclists follow lane centre lines along a randomly chosen route (straight /
left / right at every intersection), slow down for curves, keep a gap to whatever is in
front of them (vehicles, cyclists, pedestrians on a crossing) and sometimes stop.
Pedestrians walk along the walkways and use the ped crossings. Parked vehicles, bicycles
and road works (barriers, cones, a construction vehicle) are static. Global frame, metres,
seconds; ``yaw`` is the heading about +z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString, Point

from pipkit.data.synth.network import WALKWAY_WIDTH_M, Network

KEYFRAME_DT_S = 0.5
SIM_DT_S = 0.1
WARMUP_S = 3.0

# detection class -> (nuScenes category, mean (w, l, h) in metres)
CLASS_INFO: dict[str, tuple[str, tuple[float, float, float]]] = {
    "car": ("vehicle.car", (1.95, 4.62, 1.73)),
    "truck": ("vehicle.truck", (2.51, 6.93, 2.84)),
    "construction_vehicle": ("vehicle.construction", (2.85, 6.37, 3.19)),
    "bus": ("vehicle.bus.rigid", (2.94, 11.2, 3.47)),
    "trailer": ("vehicle.trailer", (2.90, 10.5, 3.87)),
    "barrier": ("movable_object.barrier", (2.53, 0.50, 0.98)),
    "motorcycle": ("vehicle.motorcycle", (0.77, 2.11, 1.47)),
    "bicycle": ("vehicle.bicycle", (0.60, 1.70, 1.28)),
    "pedestrian": ("human.pedestrian.adult", (0.67, 0.73, 1.77)),
    "traffic_cone": ("movable_object.trafficcone", (0.41, 0.41, 1.07)),
}
EGO_SIZE_WLH = (1.85, 4.1, 1.6)

# (class, probability, desired speed range m/s) of moving road users
VEHICLE_MIX: tuple[tuple[str, float, tuple[float, float]], ...] = (
    ("car", 0.70, (7.0, 14.0)),
    ("truck", 0.10, (6.0, 11.0)),
    ("bus", 0.06, (6.0, 10.0)),
    ("motorcycle", 0.06, (8.0, 15.0)),
    ("truck+trailer", 0.05, (5.0, 9.0)),
    ("construction_vehicle", 0.03, (3.0, 6.0)),
)


@dataclass
class Route:
    """A path to follow: poses (P, 3) x, y, yaw (unwrapped), arc length s (P,), and the
    highest speed (P,) allowed at each point given the curves ahead."""

    poses: np.ndarray
    s: np.ndarray
    v_allow: np.ndarray

    def at(self, s: float) -> tuple[float, float, float]:
        s = min(max(s, 0.0), float(self.s[-1]))
        return (float(np.interp(s, self.s, self.poses[:, 0])), float(np.interp(s, self.s, self.poses[:, 1])),
                float(np.interp(s, self.s, self.poses[:, 2])))


@dataclass
class Agent:
    """One road user. ``route`` is None for static agents (pose in ``static_pose``)."""

    cls: str  # detection class name, or "ego"
    size_wlh: tuple[float, float, float]
    kind: str  # "vehicle", "cycle", "ped", "static"
    route: Route | None = None
    s0: float = 0.0
    v_profile: np.ndarray | None = None  # desired speed per sim step
    static_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    follow: int = -1  # index of the agent this one is towed by (trailers)
    gap_m: float = 0.0
    rider: bool = True


def make_route(poses: np.ndarray, a_lat_mps2: float = 2.0, brake_mps2: float = 3.0) -> Route:
    """Route from centre-line poses (P, 3); ``v_allow`` respects lateral acceleration."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) > 1e-6])
    poses = poses[keep].copy()
    poses[:, 2] = np.unwrap(poses[:, 2])
    ds = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    kappa = np.abs(np.diff(poses[:, 2])) / np.maximum(ds, 1e-6)
    v_curve = np.sqrt(a_lat_mps2 / np.maximum(np.concatenate([kappa, kappa[-1:]]), 1e-4))
    v_allow = v_curve.copy()
    for k in range(len(s) - 2, -1, -1):
        v_allow[k] = min(v_curve[k], math.sqrt(v_allow[k + 1] ** 2 + 2 * brake_mps2 * ds[k]))
    return Route(poses, s, v_allow)


def lane_route(net: Network, start_lane: str, length_m: float, rng: np.random.Generator) -> Route:
    """Follow lanes from the start of ``start_lane``, choosing a random successor at each
    branch, until ``length_m`` metres are covered."""
    chunks, total, tok = [], 0.0, start_lane
    while total < length_m:
        lane = net.lanes[tok]
        chunks.append(lane.poses if not chunks else lane.poses[1:])
        total += lane.length_m
        if not lane.outgoing:
            break
        tok = lane.outgoing[int(rng.integers(len(lane.outgoing)))]
    return make_route(np.vstack(chunks))


def speed_profile(v_base: float, n_steps: int, rng: np.random.Generator, stop_prob: float) -> np.ndarray:
    """Desired speed (n_steps,) changing every 3-8 s around ``v_base``, with an optional stop."""
    out = np.empty(n_steps)
    k = 0
    while k < n_steps:
        span = int(rng.uniform(3.0, 8.0) / SIM_DT_S)
        out[k:k + span] = v_base * rng.uniform(0.6, 1.25)
        k += span
    if rng.random() < stop_prob:
        start = int(rng.uniform(0.0, 0.8) * n_steps)
        out[start:start + int(rng.uniform(2.0, 7.0) / SIM_DT_S)] = 0.0
    return out


def jitter_size(cls: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """Class mean size (w, l, h) scaled by up to +-10 %."""
    w, length, h = CLASS_INFO[cls][1]
    f = rng.uniform(0.9, 1.1, size=3)
    return (round(w * f[0], 3), round(length * f[1], 3), round(h * f[2], 3))


def ped_rings(net: Network) -> list[LineString]:
    """Walkway centre line of every city block (closed, as a LineString)."""
    rings = []
    for block in net.blocks:
        inner = block.buffer(-WALKWAY_WIDTH_M / 2, join_style=2)
        rings.append(LineString(np.asarray(inner.exterior.coords)))
    return rings


def _ring_walk(ring: LineString, s_from: float, length: float, direction: int) -> np.ndarray:
    """Points (P, 2) walking ``length`` metres along a closed ring from ``s_from``."""
    n = max(2, int(length) + 1)
    ss = (s_from + direction * np.linspace(0.0, length, n)) % ring.length
    return np.array([ring.interpolate(float(v)).coords[0] for v in ss])


def crossing_links(net: Network, rings: list[LineString]) -> dict[int, list[tuple]]:
    """For every ring, the crossings that start on it: (s_on_ring, other_ring, s_other,
    start_xy (2,), end_xy (2,))."""
    links: dict[int, list[tuple]] = {i: [] for i in range(len(rings))}
    for cr in net.crossings:
        ids = []
        for end in cr.ends:
            dists = [ring.distance(Point(end)) for ring in rings]
            ids.append(int(np.argmin(dists)))
        if ids[0] == ids[1]:
            continue
        s = [rings[r].project(Point(e)) for r, e in zip(ids, cr.ends, strict=False)]
        links[ids[0]].append((s[0], ids[1], s[1], cr.ends[0], cr.ends[1]))
        links[ids[1]].append((s[1], ids[0], s[0], cr.ends[1], cr.ends[0]))
    return links


def ped_route(rings: list[LineString], links: dict[int, list[tuple]], ring_idx: int, s0: float,
              length_m: float, rng: np.random.Generator) -> Route:
    """Walk along a walkway ring, taking crossings (p = 0.6 each) to neighbouring blocks."""
    pts, remaining, r, s = [], length_m, ring_idx, s0
    direction = 1 if rng.random() < 0.5 else -1
    for _ in range(6):
        ring = rings[r]
        best = None
        for sc, other, s_other, pa, pb in links[r]:
            d = ((sc - s) * direction) % ring.length
            if 1.0 < d < remaining and (best is None or d < best[0]):
                best = (d, other, s_other, pa, pb)
        if best is None or rng.random() > 0.6:
            pts.append(_ring_walk(ring, s, remaining, direction))
            break
        d, other, s_other, pa, pb = best
        pts.append(_ring_walk(ring, s, d, direction))
        pts.append(np.array([pa, pb]))
        remaining -= d + float(np.linalg.norm(pb - pa))
        r, s = other, s_other
        direction = 1 if rng.random() < 0.5 else -1
    xy = np.vstack(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
    xy = xy[keep]
    if len(xy) < 2:
        xy = np.vstack([xy, xy + [0.01, 0.0]])
    d = np.diff(xy, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return make_route(np.column_stack([xy, np.concatenate([yaw, yaw[-1:]])]), a_lat_mps2=1e3)


def _front_gaps(xy: np.ndarray, yaw: np.ndarray, w: np.ndarray, length: np.ndarray,
                exclude: np.ndarray) -> np.ndarray:
    """Free distance (N,) in front of each agent to the nearest agent in its path (inf if
    none). When two agents block each other the lower index goes first."""
    c, sn = np.cos(yaw), np.sin(yaw)
    rel = xy[None, :, :] - xy[:, None, :]
    lon = rel[..., 0] * c[:, None] + rel[..., 1] * sn[:, None]
    lat = -rel[..., 0] * sn[:, None] + rel[..., 1] * c[:, None]
    dcos = np.cos(yaw[None, :] - yaw[:, None])
    ext = 0.5 * (np.abs(dcos) * length[None, :] + np.sqrt(np.clip(1 - dcos ** 2, 0, 1)) * w[None, :])
    hit = (lon > 0) & (lon < 40) & (np.abs(lat) < (w[:, None] + w[None, :]) / 2 + 0.3) & (dcos > -0.7) & ~exclude
    idx = np.arange(len(xy))
    hit &= ~(hit & hit.T & (idx[:, None] < idx[None, :]))
    return np.where(hit, lon - length[:, None] / 2 - ext, np.inf).min(axis=1)


@dataclass
class Tracks:
    """Key-frame states of every agent: xy (A, K, 2), yaw (A, K), speed_mps (A, K)."""

    agents: list[Agent]
    xy: np.ndarray
    yaw: np.ndarray
    speed_mps: np.ndarray


class _PackedRoutes:
    """All routes concatenated (with gaps) so one ``np.interp`` serves every agent."""

    def __init__(self, routes: list[Route]) -> None:
        offsets, s_parts, pose_parts, v_parts, off = [], [], [], [], 0.0
        for r in routes:
            offsets.append(off)
            s_parts.append(r.s + off)
            pose_parts.append(r.poses)
            v_parts.append(r.v_allow)
            off += float(r.s[-1]) + 10.0
        self.offsets = np.array(offsets)
        self.length = np.array([float(r.s[-1]) for r in routes])
        self.s = np.concatenate(s_parts)
        self.poses = np.vstack(pose_parts)
        self.v_allow = np.concatenate(v_parts)

    def lookup(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses (N, 3) and allowed speeds (N,) at arc lengths ``s`` (N,)."""
        g = self.offsets + np.clip(s, 0.0, self.length)
        poses = np.column_stack([np.interp(g, self.s, self.poses[:, c]) for c in range(3)])
        return poses, np.interp(g, self.s, self.v_allow)


def simulate(agents: list[Agent], n_keyframes: int) -> Tracks:
    """Run the traffic simulation at 10 Hz and keep the 2 Hz key frames after a warm-up."""
    per_key = int(round(KEYFRAME_DT_S / SIM_DT_S))
    warm = int(round(WARMUP_S / SIM_DT_S))
    n_steps = warm + (n_keyframes - 1) * per_key + 1
    dyn = [i for i, a in enumerate(agents) if a.route is not None]
    packed = _PackedRoutes([agents[i].route for i in dyn])
    v_des_all = np.array([np.resize(agents[i].v_profile, n_steps) for i in dyn]).reshape(len(dyn), n_steps)
    s = np.array([agents[i].s0 for i in dyn], dtype=np.float64)
    v = np.minimum(v_des_all[:, 0], packed.lookup(s)[1])
    w = np.array([agents[i].size_wlh[0] for i in dyn])
    length = np.array([agents[i].size_wlh[1] for i in dyn])
    is_ped = np.array([agents[i].kind == "ped" for i in dyn], dtype=bool)
    pos_of = {i: k for k, i in enumerate(dyn)}
    exclude = np.eye(len(dyn), dtype=bool)
    towed = [(k, pos_of[agents[i].follow], agents[i].gap_m) for k, i in enumerate(dyn) if agents[i].follow >= 0]
    for k, lead, _ in towed:
        exclude[k, lead] = exclude[lead, k] = True
    xy = np.zeros((len(agents), n_keyframes, 2))
    yaw = np.zeros((len(agents), n_keyframes))
    speed = np.zeros((len(agents), n_keyframes))
    for i, a in enumerate(agents):
        if a.route is None:
            xy[i, :] = a.static_pose[:2]
            yaw[i, :] = a.static_pose[2]
    acc_up = np.where(is_ped, 1.5, 2.0) * SIM_DT_S
    acc_dn = np.where(is_ped, 1.5, 5.0) * SIM_DT_S
    for step in range(n_steps):
        poses, v_curve = packed.lookup(s)
        if step >= warm and (step - warm) % per_key == 0:
            kf = (step - warm) // per_key
            xy[dyn, kf] = poses[:, :2]
            yaw[dyn, kf] = poses[:, 2]
            speed[dyn, kf] = v
        gaps = _front_gaps(poses[:, :2], poses[:, 2], w, length, exclude)
        v_follow = np.where(is_ped, np.inf, np.maximum(0.0, (gaps - 2.0) / 1.2))
        target = np.minimum(np.minimum(v_des_all[:, step], v_curve), v_follow)
        v = np.maximum(0.0, v + np.clip(target - v, -acc_dn, acc_up))
        s = s + v * SIM_DT_S
        for k, lead, gap in towed:
            s[k], v[k] = s[lead] - gap, v[lead]
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    return Tracks(agents, xy, yaw, speed)


def _pick_mix(rng: np.random.Generator) -> tuple[str, tuple[float, float]]:
    p = np.array([m[1] for m in VEHICLE_MIX])
    k = int(rng.choice(len(VEHICLE_MIX), p=p / p.sum()))
    return VEHICLE_MIX[k][0], VEHICLE_MIX[k][2]


class _Spawner:
    """Places the agents of one scene around the ego route."""

    def __init__(self, net: Network, rng: np.random.Generator, duration_s: float) -> None:
        self.net, self.rng = net, rng
        self.n_steps = int((WARMUP_S + duration_s) / SIM_DT_S) + 2
        self.horizon_s = WARMUP_S + duration_s
        self.agents: list[Agent] = []
        self.taken: list[np.ndarray] = []  # xy of road users already placed

    def _free(self, xy: np.ndarray, radius_m: float) -> bool:
        return all(np.linalg.norm(xy - t) > radius_m for t in self.taken)

    def spawn_ego(self) -> np.ndarray:
        """Ego on a random lane; returns its route points (P, 2) for placing the others."""
        lanes = [t for t in self.net.street_lanes if self.net.lanes[t].length_m > 12.0]
        tok = lanes[int(self.rng.integers(len(lanes)))]
        v_base = float(self.rng.uniform(5.0, 12.0))
        s0 = float(self.rng.uniform(0.0, self.net.lanes[tok].length_m))
        route = lane_route(self.net, tok, s0 + 1.4 * 15.0 * self.horizon_s + 40.0, self.rng)
        prof = speed_profile(v_base, self.n_steps, self.rng, stop_prob=0.1)
        self.agents.append(Agent("ego", EGO_SIZE_WLH, "vehicle", route, s0, prof))
        self.taken.append(np.asarray(route.at(s0)[:2]))
        end = np.searchsorted(route.s, s0 + 13.0 * self.horizon_s)
        return route.poses[: max(end, 2), :2]

    def near_lanes(self, ego_xy: np.ndarray, radius_m: float, kerb_only: bool = False) -> list[str]:
        pts = ego_xy[:: 10]
        out = []
        for tok in self.net.street_lanes:
            lane = self.net.lanes[tok]
            if kerb_only and not lane.is_kerb:
                continue
            mid = lane.poses[len(lane.poses) // 2, :2]
            if np.min(np.linalg.norm(pts - mid, axis=1)) < radius_m:
                out.append(tok)
        return out

    def spawn_vehicle(self, lanes: list[str], cls: str, v_range: tuple[float, float], kind: str) -> None:
        for _ in range(20):
            tok = lanes[int(self.rng.integers(len(lanes)))]
            lane = self.net.lanes[tok]
            trailer = cls == "truck+trailer"
            size = jitter_size("truck" if trailer else cls, self.rng)
            t_size = jitter_size("trailer", self.rng) if trailer else None
            gap = (size[1] + t_size[1]) / 2 + 0.8 if trailer else 0.0
            s0 = gap + float(self.rng.uniform(0.0, lane.length_m))
            route = lane_route(self.net, tok, s0 + 1.4 * v_range[1] * self.horizon_s + 40.0, self.rng)
            xy = np.asarray(route.at(s0)[:2])
            if not self._free(xy, 9.0 + gap):
                continue
            prof = speed_profile(float(self.rng.uniform(*v_range)), self.n_steps, self.rng, stop_prob=0.2)
            self.agents.append(Agent("truck" if trailer else cls, size, kind, route, s0, prof))
            self.taken.append(xy)
            if trailer:
                self.agents.append(Agent("trailer", t_size, kind, route, s0 - gap, prof,
                                         follow=len(self.agents) - 1, gap_m=gap))
                self.taken.append(np.asarray(route.at(s0 - gap)[:2]))
            return

    def spawn_peds(self, count: int, ego_xy: np.ndarray, rings: list[LineString],
                   links: dict[int, list[tuple]]) -> None:
        near = [k for k, r in enumerate(rings) if min(r.distance(Point(p)) for p in ego_xy[::15]) < 50.0]
        if not near:
            return
        for _ in range(count):
            r = near[int(self.rng.integers(len(near)))]
            anchor = ego_xy[int(self.rng.integers(len(ego_xy)))]
            s0 = (rings[r].project(Point(anchor)) + self.rng.uniform(-40.0, 40.0)) % rings[r].length
            standing = self.rng.random() < 0.25
            speed = 0.0 if standing else float(self.rng.uniform(0.9, 1.7))
            route = ped_route(rings, links, r, s0, speed * self.horizon_s + 5.0, self.rng)
            prof = speed_profile(speed, self.n_steps, self.rng, stop_prob=0.15) if speed > 0 else \
                np.zeros(self.n_steps)
            self.agents.append(Agent("pedestrian", jitter_size("pedestrian", self.rng), "ped", route, 0.0, prof))

    def _kerb_pose(self, tok: str, s: float, offset_m: float) -> tuple[float, float, float]:
        """Pose at ``s`` along lane ``tok`` shifted ``offset_m`` to the right of its centre."""
        lane = self.net.lanes[tok]
        k = min(int(s / 0.5), len(lane.poses) - 1)
        x, y, yaw = lane.poses[k]
        return (float(x + math.sin(yaw) * offset_m), float(y - math.cos(yaw) * offset_m), float(yaw))

    def spawn_parked(self, kerb_lanes: list[str]) -> None:
        tok = kerb_lanes[int(self.rng.integers(len(kerb_lanes)))]
        lane = self.net.lanes[tok]
        cls = str(self.rng.choice(["car", "car", "car", "trailer", "bicycle", "motorcycle"]))
        size = jitter_size(cls, self.rng)
        offset = lane.width_m / 2 + 0.25 + size[0] / 2
        x, y, yaw = self._kerb_pose(tok, float(self.rng.uniform(0.0, lane.length_m)), offset)
        if self.rng.random() < 0.3:
            yaw += math.pi
        self.agents.append(Agent(cls, size, "static", static_pose=(x, y, yaw), rider=False))

    def spawn_road_works(self, kerb_lanes: list[str]) -> None:
        """Cones along the kerb edge of a lane, barriers on the kerb, a construction vehicle."""
        for _ in range(10):
            tok = kerb_lanes[int(self.rng.integers(len(kerb_lanes)))]
            lane = self.net.lanes[tok]
            if lane.length_m > 24.0:
                break
        else:
            return
        s_start = float(self.rng.uniform(4.0, lane.length_m - 18.0))
        for k in range(int(self.rng.integers(4, 7))):
            pose = self._kerb_pose(tok, s_start + 2.5 * k, lane.width_m / 2 - 0.3)
            self.agents.append(Agent("traffic_cone", jitter_size("traffic_cone", self.rng), "static", static_pose=pose))
        for k in range(int(self.rng.integers(2, 4))):
            x, y, yaw = self._kerb_pose(tok, s_start + 1.5 + 3.0 * k, lane.width_m / 2 + 0.5)
            self.agents.append(Agent("barrier", jitter_size("barrier", self.rng), "static",
                                     static_pose=(x, y, yaw + math.pi / 2)))
        size = jitter_size("construction_vehicle", self.rng)
        pose = self._kerb_pose(tok, s_start + 9.0, lane.width_m / 2 + 0.9 + size[0] / 2)
        self.agents.append(Agent("construction_vehicle", size, "static", static_pose=pose))


def spawn_scene(net: Network, rings: list[LineString], links: dict[int, list[tuple]], rng: np.random.Generator,
                duration_s: float, num_vehicles: int, num_pedestrians: int, num_cyclists: int,
                num_parked: int, num_road_works: int) -> list[Agent]:
    """All agents of one scene; index 0 is the ego vehicle."""
    sp = _Spawner(net, rng, duration_s)
    ego_xy = sp.spawn_ego()
    lanes = sp.near_lanes(ego_xy, 90.0)
    kerb = sp.near_lanes(ego_xy, 70.0, kerb_only=True) or lanes
    for _ in range(num_vehicles):
        cls, v_range = _pick_mix(rng)
        sp.spawn_vehicle(lanes, cls, v_range, "vehicle")
    for _ in range(num_cyclists):
        sp.spawn_vehicle(kerb, "bicycle", (3.0, 6.0), "cycle")
    for _ in range(num_road_works):
        sp.spawn_road_works(kerb)
    for _ in range(num_parked):
        sp.spawn_parked(kerb)
    sp.spawn_peds(num_pedestrians, ego_xy, rings, links)
    return sp.agents
