"""``generate``: plan the scenes, run them (optionally in worker processes), write the
nuScenes tables, maps, splits and the pipkit marker, and move the result into place."""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from pipkit.data.classes import CAMERAS, MAP_LOCATIONS
from pipkit.data.synth.agents import CLASS_INFO
from pipkit.data.synth.config import GENERATOR_VERSION, SynthConfig
from pipkit.data.synth.map_json import map_json, map_mask_png
from pipkit.data.synth.scene import VISIBILITY_LEVELS, ScenePlan, generate_scene, sensor_token, world_for
from pipkit.data.synth.util import make_token
from pipkit.errors import ConfigError, DataError

MARKER_NAME = "pipkit_synth.json"
VERSION_DIR = "v1.0-trainval"
TRAIN_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
VAL_LOCATION = "boston-seaport"
# Scenes the devkit's CAN bus API refuses or flags (nuscenes/can_bus/can_bus_api.py): never used.
CAN_BLACKLIST = frozenset({161, 162, 163, 164, 165, 166, 167, 168, 170, 171, 172, 173, 174, 175, 176, 309,
                           310, 311, 312, 313, 314})
ROUTE_BLACKLIST = frozenset({
    71, 73, 74, 75, 76, 85, 100, 101, 106, 107, 108, 109, 110, 112, 113, 114, 115, 116, 117, 118, 119, 261,
    262, 263, 264, 276, 302, 303, 304, 305, 306, 334, 388, 389, 390, 436, 499, 500, 501, 502, 504, 505, 506,
    507, 508, 509, 510, 511, 512, 513, 514, 515, 517, 518, 547, 548, 549, 550, 551, 556, 557, 558, 559, 560,
    561, 562, 563, 564, 565, 730, 731, 733, 734, 735, 736, 737, 738, 778, 780, 781, 782, 783, 784, 904, 905,
    1073, 1074})
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
TABLE_ORDER = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
               "scene", "sample", "sample_data", "sample_annotation", "map")


def scene_plans(cfg: SynthConfig) -> list[ScenePlan]:
    """Train scenes round-robin on the three Singapore maps, val scenes on Boston; names
    from the devkit's own train / val split lists, skipping CAN-bus blacklisted scenes."""
    from nuscenes.utils.splits import create_splits_scenes  # heavy import: only here

    splits = create_splits_scenes()
    plans: list[ScenePlan] = []
    for split, count in (("train", cfg.num_train_scenes), ("val", cfg.num_val_scenes)):
        names = [n for n in splits[split] if int(n[-4:]) not in CAN_BLACKLIST | ROUTE_BLACKLIST]
        if count > len(names):
            raise ConfigError(f"synth.num_{split}_scenes: at most {len(names)} scenes fit the devkit's split")
        for k in range(count):
            loc = TRAIN_LOCATIONS[k % len(TRAIN_LOCATIONS)] if split == "train" else VAL_LOCATION
            plans.append(ScenePlan(len(plans), split, names[k], loc))
    return plans


def read_synth_marker(root: str | Path) -> dict | None:
    """The marker of a pipkit synthetic root, or None when ``root`` is not one."""
    path = Path(root) / MARKER_NAME
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable pipkit synth marker ({exc})") from exc
    return data if isinstance(data, dict) and data.get("generator") == "pipkit.data.synth" else None


def _dump_table(path: Path, rows: list[dict]) -> None:
    """One record per line, keys in insertion order (byte-stable)."""
    body = ",\n".join(json.dumps(r, separators=(", ", ": ")) for r in rows)
    path.write_text("[\n" + body + "\n]\n" if rows else "[]\n")


def _static_tables() -> dict[str, list[dict]]:
    category = [{"token": make_token("category", cat), "name": cat, "description": f"synthetic {det}"}
                for det, (cat, _) in CLASS_INFO.items()]
    attribute = [{"token": make_token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES]
    visibility = [{"token": tok, "level": level, "description": f"visibility of whole object is {level[1:]} %"}
                  for tok, level, _ in VISIBILITY_LEVELS]
    sensor = [{"token": sensor_token(c), "channel": c, "modality": "camera"} for c in CAMERAS]
    sensor.append({"token": sensor_token("LIDAR_TOP"), "channel": "LIDAR_TOP", "modality": "lidar"})
    return {"category": category, "attribute": attribute, "visibility": visibility, "sensor": sensor}


def _check_root(cfg: SynthConfig, root: Path, overwrite: bool) -> dict | None:
    """None when generation should go ahead; the stored summary when ``root`` already holds
    this exact world. Raises for roots pipkit must not touch."""
    if not root.exists():
        return None
    if not root.is_dir():
        raise DataError(f"{root}: exists and is not a directory; refusing to write a synthetic world there")
    if not any(root.iterdir()):
        return None
    marker = read_synth_marker(root)
    if marker is None:
        raise DataError(f"{root}: not empty and not a pipkit synthetic root (no {MARKER_NAME}); refusing to write there")
    if marker.get("config") == cfg.to_dict() and marker.get("generator_version") == GENERATOR_VERSION:
        return dict(marker.get("summary", {}), cached=True)
    if not overwrite:
        raise ConfigError(f"{root}: holds a synthetic world of another config (cache key "
                          f"{marker.get('cache_key')}, wanted {cfg.cache_key()}); pass overwrite=True to replace it")
    return None


def _run_scenes(cfg: SynthConfig, plans: list[ScenePlan], tmp: Path, workers: int | None,
                progress: Callable[[int, int], None] | None) -> list[dict[str, list[dict]]]:
    n = workers if workers is not None else min(os.cpu_count() or 1, len(plans))
    results: list[dict[str, list[dict]]] = []
    if n <= 1 or len(plans) <= 1:
        for plan in plans:
            results.append(generate_scene(cfg, plan, str(tmp)))
            if progress:
                progress(len(results), len(plans))
        return results
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
        for rows in pool.map(generate_scene, [cfg] * len(plans), plans, [str(tmp)] * len(plans)):
            results.append(rows)
            if progress:
                progress(len(results), len(plans))
    return results


def _merge(plans: list[ScenePlan], scene_rows: list[dict[str, list[dict]]]) -> dict[str, list[dict]]:
    tables = _static_tables()
    for name in TABLE_ORDER:
        tables.setdefault(name, [])
    for rows in scene_rows:
        for name, recs in rows.items():
            tables[name].extend(recs)
    return tables


def _write_maps(cfg: SynthConfig, tmp: Path, plans: list[ScenePlan], tables: dict[str, list[dict]]) -> None:
    """Map-expansion JSON and mask PNG of all four locations, and the ``map`` table."""
    logs_by_loc: dict[str, list[str]] = {loc: [] for loc in MAP_LOCATIONS}
    for log in tables["log"]:
        logs_by_loc[log["location"]].append(log["token"])
    for loc in MAP_LOCATIONS:
        net = world_for(cfg, loc)[0]
        tok = make_token("map", cfg.seed, loc)
        (tmp / "maps" / "expansion" / f"{loc}.json").write_text(json.dumps(map_json(net, cfg.seed)))
        (tmp / "maps" / f"{tok}.png").write_bytes(map_mask_png(net))
        tables["map"].append({"token": tok, "log_tokens": logs_by_loc[loc], "category": "semantic_prior",
                              "filename": f"maps/{tok}.png"})


def _summary(cfg: SynthConfig, plans: list[ScenePlan], tables: dict[str, list[dict]], tmp: Path,
             seconds: float) -> dict:
    cat_of_inst = {i["token"]: i["category_token"] for i in tables["instance"]}
    det_of_cat = {make_token("category", cat): det for det, (cat, _) in CLASS_INFO.items()}
    per_class = Counter(det_of_cat[cat_of_inst[a["instance_token"]]] for a in tables["sample_annotation"])
    size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
    return {
        "scenes": len(plans), "train_scenes": sum(p.split == "train" for p in plans),
        "val_scenes": sum(p.split == "val" for p in plans), "samples": len(tables["sample"]),
        "images": sum(sd["fileformat"] == "jpg" for sd in tables["sample_data"]),
        "lidar_sweeps": sum(sd["fileformat"] == "pcd" for sd in tables["sample_data"]),
        "annotations": len(tables["sample_annotation"]),
        "annotations_per_class": {det: per_class.get(det, 0) for det in CLASS_INFO},
        "instances": len(tables["instance"]), "seconds": round(seconds, 2), "bytes": size,
        "cache_key": cfg.cache_key(),
    }


def _swap_into_place(tmp: Path, root: Path) -> None:
    """Rename the finished ``tmp`` to ``root``, replacing an old root only at the very end."""
    if root.exists():
        old = root.parent / f".{root.name}.old-{os.getpid()}"
        os.rename(root, old)
        os.rename(tmp, root)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, root)


def generate(cfg: SynthConfig, root: str | Path, *, overwrite: bool = False, workers: int | None = None,
             progress: Callable[[int, int], None] | None = None) -> dict:
    """Write the synthetic world of ``cfg`` to ``root`` in nuScenes v1.0-trainval format.

    Returns a summary (scenes, samples, images, annotations per class, seconds, bytes).
    An existing root with the same config is left as it is (the stored summary comes back
    with ``cached=True``); another synthetic config raises ConfigError unless
    ``overwrite``; a non-empty directory that is not a pipkit synthetic root raises
    DataError. Nothing is half-written: output goes to a hidden sibling directory that
    is renamed into place at the end. ``workers`` processes (default: one per core, at
    most one per scene) render scenes in parallel; results do not depend on it.
    """
    root = Path(root).expanduser().absolute()
    cached = _check_root(cfg, root, overwrite)
    if cached is not None:
        return cached
    t0 = time.perf_counter()
    plans = scene_plans(cfg)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.partial-{cfg.cache_key()}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        for sub in [f"samples/{c}" for c in (*CAMERAS, "LIDAR_TOP")] + ["maps/expansion", VERSION_DIR]:
            (tmp / sub).mkdir(parents=True)
        scene_rows = _run_scenes(cfg, plans, tmp, workers, progress)
        tables = _merge(plans, scene_rows)
        _write_maps(cfg, tmp, plans, tables)
        for name in TABLE_ORDER:
            _dump_table(tmp / VERSION_DIR / f"{name}.json", tables[name])
        splits = {s: [p.name for p in plans if p.split == s] for s in ("train", "val")}
        (tmp / "splits.json").write_text(json.dumps(splits, indent=1) + "\n")
        summary = _summary(cfg, plans, tables, tmp, time.perf_counter() - t0)
        marker = {"generator": "pipkit.data.synth", "generator_version": GENERATOR_VERSION,
                  "cache_key": cfg.cache_key(), "config": cfg.to_dict(),
                  "summary": {k: v for k, v in summary.items() if k != "seconds"}}  # byte-stable
        (tmp / MARKER_NAME).write_text(json.dumps(marker, indent=1) + "\n")
        _swap_into_place(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dict(summary, cached=False)
