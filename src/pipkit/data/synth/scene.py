"""Generate one scene: simulate, render the six cameras and LIDAR_TOP at every key frame,
write the sensor files and return the scene's table rows (nuScenes schema)."""

from __future__ import annotations

import datetime
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipkit.data.synth.agents import (
    CLASS_INFO,
    KEYFRAME_DT_S,
    Tracks,
    crossing_links,
    ped_rings,
    simulate,
    spawn_scene,
)
from pipkit.data.synth.config import SynthConfig
from pipkit.data.synth.lidar import sweep
from pipkit.data.synth.network import Network, build_network
from pipkit.data.synth.render import (
    FAR_M,
    LIDAR_ROTATION,
    LIDAR_TRANSLATION,
    Camera,
    GroundLayers,
    background,
    box_corners,
    camera_rig,
    ground_layers,
    render_camera,
)
from pipkit.data.synth.util import make_token, rnd, rng_for
from pipkit.geometry import quat_from_yaw, se3

BASE_TIMESTAMP_US = 1_533_000_000_000_000
SCENE_SPACING_US = 1_000_000_000
VISIBILITY_LEVELS = (("1", "v0-40", 0.4), ("2", "v40-60", 0.6), ("3", "v60-80", 0.8), ("4", "v80-100", 1.01))

LOG_DATE = datetime.date(2018, 8, 1)
"""The ``date_captured`` of every synthetic log (the devkit reads it; any fixed date would do)."""


@dataclass(frozen=True)
class ScenePlan:
    """Which scene to make: its index (seeds the RNG), split, name and map location."""

    index: int
    split: str
    name: str
    location: str


@functools.lru_cache(maxsize=4)
def world(location: str, seed: int, grid_size: int, block_min_m: float, block_max_m: float,
          lanes_min: int, lanes_max: int) -> tuple[Network, list, dict, GroundLayers]:
    """Network, walkway rings, crossing links and drawable ground of one map (cached per process)."""
    net = build_network(location, seed, grid_size, block_min_m, block_max_m, lanes_min, lanes_max)
    rings = ped_rings(net)
    return net, rings, crossing_links(net, rings), ground_layers(net)


def world_for(cfg: SynthConfig, location: str) -> tuple[Network, list, dict, GroundLayers]:
    return world(location, cfg.seed, cfg.grid_size, cfg.block_min_m, cfg.block_max_m,
                 cfg.lanes_per_direction_min, cfg.lanes_per_direction_max)


def num_keyframes(cfg: SynthConfig) -> int:
    return max(2, int(round(cfg.scene_duration_s / KEYFRAME_DT_S)))


def plan_agents(cfg: SynthConfig, plan: ScenePlan) -> Tracks:
    """Spawn and simulate the agents of a scene (no rendering)."""
    net, rings, links, _ = world_for(cfg, plan.location)
    rng = rng_for("scene", cfg.seed, plan.index)
    agents = spawn_scene(net, rings, links, rng, cfg.scene_duration_s, cfg.num_vehicles, cfg.num_pedestrians,
                         cfg.num_cyclists, cfg.num_parked, cfg.num_road_works)
    return simulate(agents, num_keyframes(cfg))


def attribute_name(cls: str, kind: str, rider: bool, speed_mps: float) -> str | None:
    """The one nuScenes attribute of an annotation (None for barriers and cones)."""
    if cls in ("barrier", "traffic_cone"):
        return None
    if cls == "pedestrian":
        return "pedestrian.moving" if speed_mps > 0.3 else "pedestrian.standing"
    if cls in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if rider else "cycle.without_rider"
    if kind == "static":
        return "vehicle.parked"
    return "vehicle.moving" if speed_mps > 0.5 else "vehicle.stopped"


def visibility_token(frac: float) -> str:
    return next(tok for tok, _, upper in VISIBILITY_LEVELS if frac < upper)


def sensor_token(channel: str) -> str:
    return make_token("sensor", channel)


def calibrated_rows(cfg: SynthConfig, plan: ScenePlan, rig: list[Camera]) -> dict[str, dict]:
    """calibrated_sensor rows of a scene's log, by channel."""
    rows = {}
    for cam in rig:
        rows[cam.channel] = {
            "token": make_token("calibrated_sensor", cfg.seed, plan.index, cam.channel),
            "sensor_token": sensor_token(cam.channel),
            "translation": [rnd(v, 6) for v in cam.ego_from_cam[:3, 3]],
            "rotation": [rnd(v, 8) for v in cam.rotation_wxyz],
            "camera_intrinsic": [[rnd(v, 6) for v in row] for row in cam.intrinsic],
        }
    rows["LIDAR_TOP"] = {
        "token": make_token("calibrated_sensor", cfg.seed, plan.index, "LIDAR_TOP"),
        "sensor_token": sensor_token("LIDAR_TOP"),
        "translation": list(LIDAR_TRANSLATION), "rotation": [rnd(v, 8) for v in LIDAR_ROTATION],
        "camera_intrinsic": [],
    }
    return rows


def _frame_boxes(tracks: Tracks, k: int, ego_xy: np.ndarray) -> list[dict]:
    """Every non-ego agent within render range at key frame ``k`` (global frame)."""
    out = []
    for i in range(1, len(tracks.agents)):
        xy = tracks.xy[i, k]
        dist = float(np.linalg.norm(xy - ego_xy))
        if dist > FAR_M:
            continue
        a = tracks.agents[i]
        yaw = float(tracks.yaw[i, k])
        out.append({"agent": i, "cls": a.cls, "xy": xy, "yaw": yaw, "size_wlh": a.size_wlh, "dist": dist,
                    "corners": box_corners(float(xy[0]), float(xy[1]), yaw, a.size_wlh)})
    return out


def _write_jpeg(path: Path, img: np.ndarray, quality: int) -> None:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    path.write_bytes(buf.tobytes())


class _SceneRows:
    """Collects the rows one scene contributes to each table."""

    def __init__(self) -> None:
        self.tables: dict[str, list[dict]] = {t: [] for t in (
            "log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sample_annotation",
            "instance")}
        self.ann_by_agent: dict[int, list[dict]] = {}
        self.last_sd: dict[str, dict] = {}

    def add_sample_data(self, row: dict, channel: str) -> None:
        prev = self.last_sd.get(channel)
        row["prev"] = prev["token"] if prev else ""
        row["next"] = ""
        if prev:
            prev["next"] = row["token"]
        self.last_sd[channel] = row
        self.tables["sample_data"].append(row)

    def link_annotations(self, cfg: SynthConfig, plan: ScenePlan, tracks: Tracks) -> None:
        for agent, anns in sorted(self.ann_by_agent.items()):
            for a, b in zip(anns[:-1], anns[1:], strict=False):
                a["next"], b["prev"] = b["token"], a["token"]
            cat = CLASS_INFO[tracks.agents[agent].cls][0]
            self.tables["instance"].append({
                "token": anns[0]["instance_token"], "category_token": make_token("category", cat),
                "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                "last_annotation_token": anns[-1]["token"]})


def _annotate(rows: _SceneRows, cfg: SynthConfig, plan: ScenePlan, tracks: Tracks, sample_tok: str,
              boxes: list[dict], query: list[int], num_pts: np.ndarray, vis: np.ndarray, k: int) -> int:
    count = 0
    for qi, bi in enumerate(query):
        if num_pts[qi] <= 0:
            continue
        b = boxes[bi]
        agent = tracks.agents[b["agent"]]
        attr = attribute_name(agent.cls, agent.kind, agent.rider, float(tracks.speed_mps[b["agent"], k]))
        row = {
            "token": make_token("sample_annotation", cfg.seed, plan.index, b["agent"], k),
            "sample_token": sample_tok,
            "instance_token": make_token("instance", cfg.seed, plan.index, b["agent"]),
            "visibility_token": visibility_token(float(vis[qi])),
            "attribute_tokens": [make_token("attribute", attr)] if attr else [],
            "translation": [rnd(b["xy"][0], 4), rnd(b["xy"][1], 4), rnd(agent.size_wlh[2] / 2, 4)],
            "size": [float(v) for v in agent.size_wlh],
            "rotation": [rnd(v, 8) for v in quat_from_yaw(b["yaw"])],
            "prev": "", "next": "",
            "num_lidar_pts": int(num_pts[qi]), "num_radar_pts": 0,
        }
        rows.tables["sample_annotation"].append(row)
        rows.ann_by_agent.setdefault(b["agent"], []).append(row)
        count += 1
    return count


def _frame(rows: _SceneRows, cfg: SynthConfig, plan: ScenePlan, tracks: Tracks, k: int, ctx: dict) -> None:
    """Sensors, sample and annotations of key frame ``k``."""
    ts = BASE_TIMESTAMP_US + plan.index * SCENE_SPACING_US + k * int(KEYFRAME_DT_S * 1e6)
    sample_tok = make_token("sample", cfg.seed, plan.index, k)
    ego_xy, ego_yaw = tracks.xy[0, k], float(tracks.yaw[0, k])
    quat = [rnd(v, 8) for v in quat_from_yaw(ego_yaw)]
    trans = [rnd(ego_xy[0], 4), rnd(ego_xy[1], 4), 0.0]
    global_from_ego = se3(quat, trans)
    boxes = _frame_boxes(tracks, k, ego_xy)
    rng = rng_for("frame", cfg.seed, plan.index, k)
    query = [i for i, b in enumerate(boxes) if b["dist"] <= cfg.annotation_range_m]
    lidar_pose = global_from_ego @ se3(LIDAR_ROTATION, LIDAR_TRANSLATION)
    sw = sweep(lidar_pose, boxes, query, cfg.lidar_points_ground, rng)
    draw = [(b["cls"], b["corners"]) for b in boxes]
    root: Path = ctx["root"]
    for channel in [c.channel for c in ctx["rig"]] + ["LIDAR_TOP"]:
        sd_tok = make_token("sample_data", cfg.seed, plan.index, channel, k)
        ext = "pcd.bin" if channel == "LIDAR_TOP" else "jpg"
        filename = f"samples/{channel}/{plan.name}__{channel}__{ts}.{ext}"
        if channel == "LIDAR_TOP":
            (root / filename).write_bytes(sw.points_lidar.tobytes())
            width = height = 0
        else:
            cam = next(c for c in ctx["rig"] if c.channel == channel)
            _write_jpeg(root / filename, render_camera(cam, global_from_ego, ctx["layers"], draw, ctx["bg"][channel]),
                        cfg.jpeg_quality)
            width, height = cam.width, cam.height
        rows.tables["ego_pose"].append({"token": sd_tok, "timestamp": ts, "rotation": quat, "translation": trans})
        rows.add_sample_data({
            "token": sd_tok, "sample_token": sample_tok, "ego_pose_token": sd_tok,
            "calibrated_sensor_token": ctx["calib"][channel]["token"], "timestamp": ts,
            "fileformat": "pcd" if channel == "LIDAR_TOP" else "jpg", "is_key_frame": True,
            "height": height, "width": width, "filename": filename}, channel)
    n_keys = ctx["n_keys"]
    rows.tables["sample"].append({
        "token": sample_tok, "timestamp": ts, "scene_token": ctx["scene_token"],
        "prev": make_token("sample", cfg.seed, plan.index, k - 1) if k > 0 else "",
        "next": make_token("sample", cfg.seed, plan.index, k + 1) if k < n_keys - 1 else ""})
    _annotate(rows, cfg, plan, tracks, sample_tok, boxes, query, sw.num_pts, sw.visible_frac, k)


def generate_scene(cfg: SynthConfig, plan: ScenePlan, root: str) -> dict[str, list[dict]]:
    """Write the sensor files of one scene under ``root`` and return its table rows."""
    cv2.setNumThreads(1)
    tracks = plan_agents(cfg, plan)
    _, _, _, layers = world_for(cfg, plan.location)
    rig = camera_rig(cfg.image_width, cfg.image_height)
    calib = calibrated_rows(cfg, plan, rig)
    n_keys = num_keyframes(cfg)
    scene_tok = make_token("scene", cfg.seed, plan.index)
    log_tok = make_token("log", cfg.seed, plan.index)
    ctx = {"root": Path(root), "rig": rig, "calib": calib, "layers": layers, "n_keys": n_keys,
           "scene_token": scene_tok,
           "bg": {c.channel: background(cfg.image_width, cfg.image_height, c.intrinsic[1, 2]) for c in rig}}
    rows = _SceneRows()
    rows.tables["calibrated_sensor"] = list(calib.values())
    for k in range(n_keys):
        _frame(rows, cfg, plan, tracks, k, ctx)
    rows.link_annotations(cfg, plan, tracks)
    rows.tables["log"].append({"token": log_tok, "logfile": f"synth-{cfg.seed}-{plan.name}", "vehicle": "synth-ego",
                               "date_captured": LOG_DATE.isoformat(), "location": plan.location})
    heading = np.unwrap(tracks.yaw[0])
    turn = math.degrees(float(heading[-1] - heading[0]))
    rows.tables["scene"].append({
        "token": scene_tok, "log_token": log_tok, "nbr_samples": n_keys,
        "first_sample_token": make_token("sample", cfg.seed, plan.index, 0),
        "last_sample_token": make_token("sample", cfg.seed, plan.index, n_keys - 1),
        "name": plan.name,
        "description": f"synthetic {plan.location}, {len(tracks.agents) - 1} agents, ego turns {turn:+.0f} deg"})
    return rows.tables
