"""pipkit.data.synth: the procedural world in nuScenes format, read by the real devkit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyquaternion import Quaternion

from pipkit.data.classes import DET_CLASSES, MAP_LOCATIONS
from pipkit.data.synth import GENERATOR_VERSION, SynthConfig, generate, read_synth_marker, scene_plans
from pipkit.errors import ConfigError, DataError

MICRO = dict(seed=3, num_train_scenes=1, num_val_scenes=1, scene_duration_s=2.0, image_width=64,
             image_height=36, grid_size=2, num_vehicles=6, num_pedestrians=3, num_cyclists=1, num_parked=1,
             num_road_works=1, lidar_points_ground=100)


@pytest.fixture(scope="module")
def nusc(tiny_synth_root: Path):
    from nuscenes import NuScenes

    return NuScenes(version="v1.0-trainval", dataroot=str(tiny_synth_root), verbose=False)


def _tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_config_rejects_bad_values_and_unknown_keys() -> None:
    """A bad value or an unknown key raises ConfigError naming the field; good dicts round-trip."""
    with pytest.raises(ConfigError, match="image_width"):
        SynthConfig(image_width=5)
    with pytest.raises(ConfigError, match="lanes_per_direction_max"):
        SynthConfig(lanes_per_direction_min=3, lanes_per_direction_max=2)
    with pytest.raises(ConfigError, match="seed"):
        SynthConfig(seed="zero")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="num_trian_scenes"):
        SynthConfig.from_dict({"num_trian_scenes": 3})
    cfg = SynthConfig.from_dict({"seed": 4, "scene_duration_s": 8})
    assert cfg.scene_duration_s == 8.0 and SynthConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.cache_key() != SynthConfig(seed=5).cache_key()
    assert cfg.cache_key() == SynthConfig(seed=4, scene_duration_s=8.0).cache_key()


def test_refuses_foreign_roots_and_other_configs(tmp_path: Path) -> None:
    """A non-empty non-synthetic dir is refused (DataError) even with overwrite; the same
    config is a cached no-op; another config needs overwrite=True."""
    foreign = tmp_path / "real_nuscenes"
    (foreign / "v1.0-trainval").mkdir(parents=True)
    (foreign / "v1.0-trainval" / "scene.json").write_text("[]")
    for overwrite in (False, True):
        with pytest.raises(DataError, match="not a pipkit synthetic root"):
            generate(SynthConfig(**MICRO), foreign, overwrite=overwrite, workers=1)
    assert (foreign / "v1.0-trainval" / "scene.json").read_text() == "[]"

    root = tmp_path / "synth"
    first = generate(SynthConfig(**MICRO), root, workers=1)
    assert first["cached"] is False and read_synth_marker(root)["generator_version"] == GENERATOR_VERSION
    assert generate(SynthConfig(**MICRO), root, workers=1)["cached"] is True
    other = SynthConfig(**dict(MICRO, seed=4))
    with pytest.raises(ConfigError, match="another config"):
        generate(other, root, workers=1)
    generate(other, root, overwrite=True, workers=1)
    assert read_synth_marker(root)["config"]["seed"] == 4
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temp dirs left behind"


def test_generation_is_deterministic_and_worker_independent(tmp_path: Path) -> None:
    """Two generations of one config, in-process and with 2 worker processes, give
    byte-identical files."""
    a = generate(SynthConfig(**MICRO), tmp_path / "a", workers=1)
    generate(SynthConfig(**MICRO), tmp_path / "b", workers=2)
    ha, hb = _tree_hashes(tmp_path / "a"), _tree_hashes(tmp_path / "b")
    assert ha == hb and a["images"] == 2 * 4 * 6
    assert any(k.endswith(".jpg") for k in ha) and any(k.endswith(".pcd.bin") for k in ha)


def test_devkit_loads_tables_and_splits(nusc, tiny_synth_root: Path) -> None:
    """NuScenes loads every table; scene names come from the devkit's train/val lists and
    val scenes drive on a map no train scene uses."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = json.loads((tiny_synth_root / "splits.json").read_text())
    official = create_splits_scenes()
    assert len(nusc.scene) == 3 and len(splits["train"]) == 2 and len(splits["val"]) == 1
    assert set(splits["train"]) <= set(official["train"]) and set(splits["val"]) <= set(official["val"])
    loc = {s["name"]: nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    assert not {loc[n] for n in splits["val"]} & {loc[n] for n in splits["train"]}
    sample = nusc.sample[0]
    assert len(sample["data"]) == 7 and sample["anns"]
    path, boxes, cam_k = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert Path(path).is_file() and cam_k.shape == (3, 3)
    pts = np.fromfile(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]), dtype=np.float32).reshape(-1, 5)
    assert len(pts) > 100
    for ann in nusc.sample_annotation:
        assert len(ann["attribute_tokens"]) <= 1 and ann["num_lidar_pts"] > 0
    inst = nusc.instance[0]
    chain, tok = [], inst["first_annotation_token"]
    while tok:
        chain.append(tok)
        tok = nusc.get("sample_annotation", tok)["next"]
    assert len(chain) == inst["nbr_annotations"] and chain[-1] == inst["last_annotation_token"]


def test_lidar_points_lie_on_annotated_boxes(nusc) -> None:
    """num_lidar_pts counts points of the LIDAR_TOP file that fall inside the box."""
    from nuscenes.utils.geometry_utils import points_in_box

    sample = nusc.sample[3]
    _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    pts = np.fromfile(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]), dtype=np.float32).reshape(-1, 5)
    checked = 0
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        box.wlh = box.wlh * 1.02  # points lie exactly on the faces
        inside = int(points_in_box(box, pts[:, :3].T).sum())
        assert inside >= ann["num_lidar_pts"] * 0.9, (ann["num_lidar_pts"], inside)
        checked += 1
    assert checked > 5


def test_map_expansion_works_with_devkit_map_api(nusc, tiny_synth_root: Path) -> None:
    """NuScenesMap loads all 4 maps; closest lane, lane discretisation, patch queries and
    the MapTR-style layer extraction work, and connectivity chains lanes end to start."""
    from nuscenes.map_expansion.arcline_path_utils import discretize_lane
    from nuscenes.map_expansion.map_api import NuScenesMap

    for loc in MAP_LOCATIONS:
        m = NuScenesMap(dataroot=str(tiny_synth_root), map_name=loc)
        assert m.version >= "1.3" and m.lane and m.lane_connector and m.ped_crossing
        lane = m.lane[0]["token"]
        poses = discretize_lane(m.get_arcline_path(lane), 0.5)
        x, y, _ = poses[len(poses) // 2]
        assert m.get_closest_lane(x, y, radius=2.0) == lane
        for nxt in m.get_outgoing_lane_ids(lane):
            start = discretize_lane(m.get_arcline_path(nxt), 0.5)[0]
            assert np.hypot(start[0] - poses[-1][0], start[1] - poses[-1][1]) < 1e-3
        patch = (x - 40, y - 40, x + 40, y + 40)
        recs = m.get_records_in_patch(patch, ["lane", "lane_connector", "road_divider", "lane_divider",
                                              "ped_crossing", "road_segment", "drivable_area"], mode="intersect")
        assert all(recs[k] for k in ("lane", "lane_connector", "road_divider", "road_segment", "drivable_area"))
        assert m.discretize_lanes(recs["lane_connector"], 1.0)
        polys = m.explorer._get_layer_polygon((x, y, 60.0, 30.0), 30.0, "road_segment")
        lines = m.explorer._get_layer_line((x, y, 60.0, 30.0), 30.0, "road_divider")
        assert polys and lines and all(p.is_valid for p in polys)
    # render_map_patch is not exercised: the devkit draws polygons with `descartes`, which
    # fails on shapely 2 for any map, real or synthetic.


def test_prediction_helper_futures_follow_the_annotations(nusc) -> None:
    """PredictHelper's futures are the next annotations' positions (2 Hz), in global and agent frame."""
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(nusc)
    inst = max(nusc.instance, key=lambda i: i["nbr_annotations"])
    first = nusc.get("sample_annotation", inst["first_annotation_token"])
    fut = helper.get_future_for_agent(inst["token"], first["sample_token"], 2.0, in_agent_frame=False)
    nxt = nusc.get("sample_annotation", first["next"])
    assert fut.shape == (4, 2) and np.allclose(fut[0], nxt["translation"][:2])
    local = helper.get_future_for_agent(inst["token"], first["sample_token"], 2.0, in_agent_frame=True)
    assert local.shape == (4, 2)
    last = nusc.get("sample_annotation", inst["last_annotation_token"])
    past = helper.get_past_for_agent(inst["token"], last["sample_token"], 1.0, in_agent_frame=False)
    assert past.shape == (2, 2)


def test_detection_eval_of_ground_truth_scores_map_one(nusc, tmp_path: Path) -> None:
    """DetectionEval(eval_set='val') on GT boxes submitted as predictions: AP 1 for every
    class with GT in the val split."""
    from nuscenes.eval.common.loaders import load_gt
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval

    gt = load_gt(nusc, "val", DetectionBox)
    results = {tok: [{"sample_token": tok, "translation": list(b.translation), "size": list(b.size),
                      "rotation": list(b.rotation),
                      "velocity": [0.0, 0.0] if np.isnan(b.velocity).any() else list(b.velocity),
                      "detection_name": b.detection_name, "detection_score": 0.9,
                      "attribute_name": b.attribute_name} for b in gt[tok]] for tok in gt.sample_tokens}
    path = tmp_path / "results.json"
    meta = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    path.write_text(json.dumps({"meta": meta, "results": results}))
    ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), eval_set="val",
                       output_dir=str(tmp_path / "eval"), verbose=False)
    metrics, _ = ev.evaluate()
    present = {b.detection_name for tok in ev.gt_boxes.sample_tokens for b in ev.gt_boxes[tok]}
    assert len(present) >= 4
    for name in present:
        assert metrics.mean_dist_aps[name] > 0.99, name


def _class_colour_ok(pixel_rgb: np.ndarray, cls: str) -> bool:
    """The pixel is a shade of ``cls``'s colour and closer to it than to any other class."""
    from pipkit.data.synth.render import CLASS_RGB, FACE_SHADE

    def residual(name: str) -> float:
        c = np.asarray(CLASS_RGB[name], dtype=np.float64)
        return min(float(np.linalg.norm(pixel_rgb - k * c)) for k in FACE_SHADE)

    return residual(cls) < 45.0 and residual(cls) == min(residual(n) for n in CLASS_RGB)


def test_projected_box_centres_land_on_rendered_objects(nusc) -> None:
    """Projecting each unoccluded annotated box centre with the calibration into the JPEG
    hits a pixel of that object's class colour (not road, sky or another class)."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    checked = hits = 0
    for sample in nusc.sample[::2]:
        for channel in ("CAM_FRONT", "CAM_BACK", "CAM_FRONT_LEFT", "CAM_BACK_RIGHT"):
            path, boxes, cam_k = nusc.get_sample_data(sample["data"][channel], box_vis_level=BoxVisibility.ANY)
            img = cv2.imread(path)[:, :, ::-1].astype(np.float64)
            h, w = img.shape[:2]
            hulls = []
            for box in boxes:
                corners = box.corners()
                if corners[2].min() < 0.5:
                    hulls.append(None)
                    continue
                px = view_points(corners, cam_k, normalize=True)[:2].T.astype(np.float32)
                hulls.append((cv2.convexHull(px), float(np.linalg.norm(box.center))))
            for k, box in enumerate(boxes):
                if hulls[k] is None:
                    continue
                hull, dist = hulls[k]
                u, v = view_points(box.center[:, None], cam_k, normalize=True)[:2, 0]
                x0, y0, bw, bh = cv2.boundingRect(hull)
                if not (1 <= u < w - 1 and 1 <= v < h - 1) or min(bw, bh) < 4:
                    continue
                occluded = any(o is not None and j != k and o[1] < dist and
                               cv2.pointPolygonTest(o[0], (float(u), float(v)), True) > -1.5
                               for j, o in enumerate(hulls))
                if occluded:
                    continue
                cls = category_to_detection_name(nusc.get("sample_annotation", box.token)["category_name"])
                checked += 1
                hits += _class_colour_ok(img[int(v), int(u)], cls)
    assert checked >= 20
    assert hits >= 0.9 * checked, (hits, checked)


def test_a_turning_agent_exists(nusc) -> None:
    """Some annotated agent turns: its heading changes by more than 60 degrees along its track."""
    best = 0.0
    for inst in nusc.instance:
        yaws, tok = [], inst["first_annotation_token"]
        while tok:
            ann = nusc.get("sample_annotation", tok)
            yaws.append(Quaternion(ann["rotation"]).yaw_pitch_roll[0])
            tok = ann["next"]
        if len(yaws) > 1:
            best = max(best, float(np.abs(np.unwrap(yaws) - np.unwrap(yaws)[0]).max()))
    assert np.degrees(best) > 60.0


def test_default_config_plans_all_ten_classes() -> None:
    """The default world's first scenes (simulated, not rendered) put every detection class
    within annotation range of the ego."""
    from pipkit.data.synth.scene import plan_agents

    cfg = SynthConfig()
    seen: set[str] = set()
    for plan in scene_plans(cfg)[:4]:
        tracks = plan_agents(cfg, plan)
        dist = np.linalg.norm(tracks.xy[1:] - tracks.xy[:1], axis=2)
        for i in np.flatnonzero((dist <= cfg.annotation_range_m).any(axis=1)):
            seen.add(tracks.agents[i + 1].cls)
    assert seen == set(DET_CLASSES)
