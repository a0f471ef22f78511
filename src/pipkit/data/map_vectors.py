"""Ground-truth vectorized map, MapTR-style, in the ego frame of the current key frame.

Given a devkit ``NuScenesMap`` and the current ``global_from_ego`` pose, :func:`vectorize_map`
returns the map elements inside the ``map_range_m`` patch (x forward, y left, metres):

- **divider** (label 0): ``road_divider`` and ``lane_divider`` lines clipped to the patch;
  every connected piece is one open instance.
- **ped_crossing** (label 1): ``ped_crossing`` polygons clipped to the patch and merged
  (union); every ring of the union (exterior clockwise, holes counter-clockwise) is one
  closed instance.
- **boundary** (label 2): the outline of the union of ``road_segment`` and ``lane``
  polygons clipped to the patch; each ring (exterior clockwise, holes counter-clockwise) is
  cut by the patch shrunk by :data:`BOUNDARY_MARGIN_M`, so the artificial edges that the
  clipping adds along the patch border are dropped; the pieces are line-merged. A ring
  entirely inside the patch stays closed.

Every instance is resampled to ``N_P`` points evenly spaced along its length (both ends
included), so a closed ring has ``pts[0] == pts[-1]`` and an open line does not: the loss
uses that to tell the two apart (all cyclic shifts for closed, two directions for open).

Protocol follows hustvl/MapTR's ``VectorizedLocalMap`` (nuScenes, v1). Differences:

- The patch is centred on the **ego** pose and axis-aligned with the ego frame
  (x forward), not the LiDAR frame (x right, y forward) MapTR uses; the range may be
  asymmetric. The pose is reduced to position + yaw (as MapTR's ``quaternion_yaw``).
- Crossings are not cut by an enlarged patch as in MapTR: after clipping to the patch,
  every ring lies inside it already, so the cut is a no-op and the ring is used directly
  (guaranteeing closure).
- Candidate records are found with an STR tree built once per map instead of testing
  every record of the layer per sample (same result, faster).
- Invalid source polygons are repaired with ``make_valid`` instead of being dropped.
- Instances shorter than :data:`MIN_LENGTH_M` (clipping slivers) are dropped.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Iterable, Sequence

import numpy as np
import shapely
from shapely import affinity, ops
from shapely.geometry import LinearRing, LineString, MultiLineString, MultiPolygon, Polygon, box
from shapely.geometry.base import BaseGeometry
from shapely.strtree import STRtree

from pipkit.data.classes import MAP_CLASS_INDEX
from pipkit.geometry import yaw_from_rotation

DIVIDER_LAYERS: tuple[str, ...] = ("road_divider", "lane_divider")
CROSSING_LAYERS: tuple[str, ...] = ("ped_crossing",)
BOUNDARY_LAYERS: tuple[str, ...] = ("road_segment", "lane")
BOUNDARY_MARGIN_M = 0.2
"""Boundary rings are cut by the patch shrunk by this much (MapTR's 0.2 m)."""
MIN_LENGTH_M = 1e-3


class MapGeometry:
    """Shapely geometries (global frame) of the layers used here, with an STR tree per layer.

    Built once per ``NuScenesMap``; :func:`map_geometry` caches it.
    """

    def __init__(self, nusc_map) -> None:
        self.map_name: str = getattr(nusc_map, "map_name", "")
        self._geoms: dict[str, list[BaseGeometry]] = {}
        self._trees: dict[str, STRtree] = {}
        for layer in DIVIDER_LAYERS:
            lines = [nusc_map.extract_line(r["line_token"]) for r in getattr(nusc_map, layer)]
            self._add(layer, [g for g in lines if not g.is_empty and g.length > 0])
        for layer in CROSSING_LAYERS + BOUNDARY_LAYERS:
            polys = [
                _valid_polygon(nusc_map.extract_polygon(r["polygon_token"])) for r in getattr(nusc_map, layer)
            ]
            self._add(layer, [g for g in polys if g is not None])

    def _add(self, layer: str, geoms: list[BaseGeometry]) -> None:
        self._geoms[layer] = geoms
        self._trees[layer] = STRtree(geoms)

    def query(self, layer: str, patch_global: Polygon) -> list[BaseGeometry]:
        """Geometries of ``layer`` whose bounding box meets ``patch_global`` (global frame)."""
        idx = self._trees[layer].query(patch_global)
        geoms = self._geoms[layer]
        return [geoms[i] for i in sorted(int(j) for j in idx)]


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def map_geometry(nusc_map) -> MapGeometry:
    """The cached :class:`MapGeometry` of ``nusc_map`` (built on first use)."""
    geom = _CACHE.get(nusc_map)
    if geom is None:
        geom = MapGeometry(nusc_map)
        _CACHE[nusc_map] = geom
    return geom


def _valid_polygon(poly: Polygon) -> BaseGeometry | None:
    if poly.is_empty:
        return None
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
        polys = [g for g in _parts(poly) if isinstance(g, Polygon) and g.area > 0]
        if not polys:
            return None
        poly = MultiPolygon(polys) if len(polys) > 1 else polys[0]
    return poly if poly.area > 0 else None


def _parts(geom: BaseGeometry) -> Iterable[BaseGeometry]:
    """Flatten multi-part geometries and collections."""
    if geom.is_empty:
        return
    if hasattr(geom, "geoms"):
        for g in geom.geoms:
            yield from _parts(g)
    else:
        yield geom


def ego_from_global_2d(global_from_ego: np.ndarray) -> list[float]:
    """Shapely affine parameters ``[a, b, d, e, xoff, yoff]`` of the planar (x, y, yaw) part
    of ``ego_from_global`` (the inverse of the 4x4 ``global_from_ego``)."""
    yaw = yaw_from_rotation(global_from_ego)
    c, s = math.cos(yaw), math.sin(yaw)
    tx, ty = float(global_from_ego[0, 3]), float(global_from_ego[1, 3])
    # p_ego = R(-yaw) (p_global - t)
    return [c, s, -s, c, -(c * tx + s * ty), -(-s * tx + c * ty)]


def global_from_ego_2d(global_from_ego: np.ndarray) -> list[float]:
    """Shapely affine parameters of the planar part of ``global_from_ego``."""
    yaw = yaw_from_rotation(global_from_ego)
    c, s = math.cos(yaw), math.sin(yaw)
    return [c, -s, s, c, float(global_from_ego[0, 3]), float(global_from_ego[1, 3])]


def _clipped_in_ego(
    geometry: MapGeometry, layers: Sequence[str], global_from_ego: np.ndarray, patch_ego: Polygon
) -> list[BaseGeometry]:
    """Geometries of ``layers`` in the ego frame, clipped to ``patch_ego``."""
    patch_global = affinity.affine_transform(patch_ego, global_from_ego_2d(global_from_ego))
    to_ego = ego_from_global_2d(global_from_ego)
    out: list[BaseGeometry] = []
    for layer in layers:
        for geom in geometry.query(layer, patch_global):
            if not geom.intersects(patch_global):
                continue
            clipped = affinity.affine_transform(geom, to_ego).intersection(patch_ego)
            if not clipped.is_empty:
                out.append(clipped)
    return out


def _lines(geoms: Iterable[BaseGeometry]) -> list[LineString]:
    return [
        g for geom in geoms for g in _parts(geom) if isinstance(g, LineString) and g.length > MIN_LENGTH_M
    ]


def _oriented_rings(polygons: Iterable[BaseGeometry]) -> list[LinearRing]:
    """Rings of the union of ``polygons``: exteriors clockwise, holes counter-clockwise."""
    union = ops.unary_union([p for geom in polygons for p in _parts(geom) if isinstance(p, Polygon)])
    rings: list[LinearRing] = []
    for poly in _parts(union):
        if not isinstance(poly, Polygon):
            continue
        ext = poly.exterior
        rings.append(LinearRing(list(ext.coords)[::-1]) if ext.is_ccw else ext)
        for hole in poly.interiors:
            rings.append(hole if hole.is_ccw else LinearRing(list(hole.coords)[::-1]))
    return rings


def _cut_rings(rings: Iterable[LinearRing], cut: Polygon) -> list[LineString]:
    """Each ring intersected with ``cut``, its pieces line-merged (closed if untouched)."""
    out: list[LineString] = []
    for ring in rings:
        pieces = LineString(ring.coords).intersection(cut)
        if isinstance(pieces, MultiLineString):
            pieces = ops.linemerge(pieces)
        out.extend(_lines([pieces]))
    return out


def resample_line(line: LineString, num_points: int) -> np.ndarray:
    """``(num_points, 2)`` points evenly spaced along ``line``, both ends included.

    A closed line (first == last vertex) yields ``pts[0] == pts[-1]`` exactly.
    """
    distances = np.linspace(0.0, line.length, num_points)
    pts = shapely.get_coordinates(shapely.line_interpolate_point(line, distances))[:, :2]
    if line.is_closed:
        pts[-1] = pts[0]
    return pts


def vectorize_map(
    nusc_map,
    global_from_ego: np.ndarray,
    map_range_m: Sequence[float],
    num_points: int,
) -> tuple[np.ndarray, np.ndarray]:
    """GT map elements of the patch around the ego, in the ego frame.

    Args:
        nusc_map: a devkit ``NuScenesMap`` (or a prebuilt :class:`MapGeometry`).
        global_from_ego: ``(4, 4)`` pose of the current ego in the global (map) frame.
        map_range_m: ``(x_min, x_max, y_min, y_max)`` of the patch in the ego frame, metres.
        num_points: N_P points per element.

    Returns:
        pts ``(K_m, N_P, 2)`` float32 ego-frame x, y (metres) and labels ``(K_m,)`` int64
        (0 divider, 1 ped_crossing, 2 boundary), dividers first, then crossings, boundaries.
    """
    geometry = nusc_map if isinstance(nusc_map, MapGeometry) else map_geometry(nusc_map)
    x_min, x_max, y_min, y_max = (float(v) for v in map_range_m)
    patch = box(x_min, y_min, x_max, y_max)
    m = BOUNDARY_MARGIN_M
    inner = box(x_min + m, y_min + m, x_max - m, y_max - m)

    instances: list[tuple[LineString, int]] = []
    dividers = _lines(_clipped_in_ego(geometry, DIVIDER_LAYERS, global_from_ego, patch))
    instances += [(g, MAP_CLASS_INDEX["divider"]) for g in dividers]
    crossings = _oriented_rings(_clipped_in_ego(geometry, CROSSING_LAYERS, global_from_ego, patch))
    instances += [
        (LineString(r.coords), MAP_CLASS_INDEX["ped_crossing"]) for r in crossings if r.length > MIN_LENGTH_M
    ]
    rings = _oriented_rings(_clipped_in_ego(geometry, BOUNDARY_LAYERS, global_from_ego, patch))
    instances += [(g, MAP_CLASS_INDEX["boundary"]) for g in _cut_rings(rings, inner)]

    if not instances:
        return np.zeros((0, num_points, 2), np.float32), np.zeros((0,), np.int64)
    pts = np.stack([resample_line(g, num_points) for g, _ in instances])
    pts[..., 0] = np.clip(pts[..., 0], x_min, x_max)
    pts[..., 1] = np.clip(pts[..., 1], y_min, y_max)
    labels = np.array([label for _, label in instances], dtype=np.int64)
    return pts.astype(np.float32), labels
