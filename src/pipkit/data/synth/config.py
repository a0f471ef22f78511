"""Configuration of the procedural nuScenes-format world (:class:`SynthConfig`).

Every field is a plain scalar so the dataclass maps 1:1 onto a YAML node. A bad value
raises :class:`pipkit.errors.ConfigError` naming the field, in one line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipkit.errors import ConfigError

GENERATOR_VERSION: str = "1.0.0"
"""Bumped whenever the generator's output for a given config changes."""


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. Lengths in metres, times in seconds, speeds in m/s.

    Attributes:
        seed: master seed; every scene and map derives its own seed from it.
        num_train_scenes / num_val_scenes: scenes per split. Train scenes drive on the
            three Singapore maps, val scenes on ``boston-seaport`` (a layout no train
            scene saw).
        scene_duration_s: length of each scene (2 Hz key frames).
        image_width / image_height: camera image size; intrinsics are the real
            1600x900 rig scaled to it.
        grid_size: intersections per side of each map's street grid.
        block_min_m / block_max_m: range of the spacing between adjacent streets.
        lanes_per_direction_min / _max: range of the lane count of each street.
        num_vehicles / num_pedestrians / num_cyclists: moving agents spawned per scene
            near the ego route (some of them stop or stand).
        num_parked: parked cars, trailers and bicycles at the kerb per scene.
        num_road_works: road-work sites (barriers, cones, a construction vehicle).
        annotation_range_m: agents within this distance of the ego get annotations.
        lidar_points_ground: ground points per LIDAR_TOP sweep (before occlusion).
        jpeg_quality: JPEG quality of the camera images.
    """

    seed: int = 0
    num_train_scenes: int = 24
    num_val_scenes: int = 6
    scene_duration_s: float = 20.0
    image_width: int = 352
    image_height: int = 198
    grid_size: int = 5
    block_min_m: float = 55.0
    block_max_m: float = 110.0
    lanes_per_direction_min: int = 1
    lanes_per_direction_max: int = 3
    num_vehicles: int = 34
    num_pedestrians: int = 22
    num_cyclists: int = 6
    num_parked: int = 8
    num_road_works: int = 2
    annotation_range_m: float = 55.0
    lidar_points_ground: int = 1200
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            want = float if f.type in ("float", float) else int if f.type in ("int", int) else None
            if want is int and (isinstance(value, bool) or not isinstance(value, int)):
                raise ConfigError(f"synth.{f.name}: expected an integer, got {value!r}")
            if want is float:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ConfigError(f"synth.{f.name}: expected a number, got {value!r}")
                object.__setattr__(self, f.name, float(value))
        self._check_ranges()

    def _check_ranges(self) -> None:
        checks: list[tuple[str, bool, str]] = [
            ("seed", self.seed >= 0, ">= 0"),
            ("num_train_scenes", 0 <= self.num_train_scenes <= 600, "in [0, 600]"),
            ("num_val_scenes", 0 <= self.num_val_scenes <= 140, "in [0, 140]"),
            ("scene_duration_s", 1.0 <= self.scene_duration_s <= 120.0, "in [1, 120]"),
            ("image_width", 32 <= self.image_width <= 1600, "in [32, 1600]"),
            ("image_height", 18 <= self.image_height <= 900, "in [18, 900]"),
            ("grid_size", 2 <= self.grid_size <= 12, "in [2, 12]"),
            ("block_min_m", 40.0 <= self.block_min_m <= 400.0, "in [40, 400]"),
            ("block_max_m", self.block_min_m <= self.block_max_m <= 400.0, "in [block_min_m, 400]"),
            ("lanes_per_direction_min", 1 <= self.lanes_per_direction_min <= 3, "in [1, 3]"),
            ("lanes_per_direction_max", self.lanes_per_direction_min <= self.lanes_per_direction_max <= 3,
             "in [lanes_per_direction_min, 3]"),
            ("num_vehicles", 0 <= self.num_vehicles <= 300, "in [0, 300]"),
            ("num_pedestrians", 0 <= self.num_pedestrians <= 300, "in [0, 300]"),
            ("num_cyclists", 0 <= self.num_cyclists <= 100, "in [0, 100]"),
            ("num_parked", 0 <= self.num_parked <= 100, "in [0, 100]"),
            ("num_road_works", 0 <= self.num_road_works <= 20, "in [0, 20]"),
            ("annotation_range_m", 5.0 <= self.annotation_range_m <= 100.0, "in [5, 100]"),
            ("lidar_points_ground", 0 <= self.lidar_points_ground <= 100000, "in [0, 100000]"),
            ("jpeg_quality", 10 <= self.jpeg_quality <= 100, "in [10, 100]"),
        ]
        if self.num_train_scenes + self.num_val_scenes < 1:
            raise ConfigError("synth.num_train_scenes: need at least one scene in total")
        for name, ok, rule in checks:
            if not ok:
                raise ConfigError(f"synth.{name}: must be {rule}, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SynthConfig:
        """Build from a mapping (e.g. a Hydra node); an unknown key is a ConfigError naming it."""
        names = [f.name for f in dataclasses.fields(cls)]
        for key in d:
            if key not in names:
                raise ConfigError(f"synth: unknown key {key!r}; known keys: {', '.join(names)}")
        return cls(**dict(d))

    def to_dict(self) -> dict[str, Any]:
        """The fields in declaration order."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def cache_root(self, cache_dir: str | Path) -> Path:
        """Where ``data=synthetic`` keeps this world: ``<cache_dir>/synth-<cache_key()>``."""
        return Path(cache_dir).expanduser() / f"synth-{self.cache_key()}"

    def cache_key(self) -> str:
        """Short stable hash of every field and :data:`GENERATOR_VERSION`."""
        blob = json.dumps({"version": GENERATOR_VERSION, "config": self.to_dict()}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]
