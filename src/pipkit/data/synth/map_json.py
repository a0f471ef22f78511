"""The nuScenes map-expansion JSON (version 1.3) and the raster map mask of a network."""

from __future__ import annotations

import cv2
import numpy as np
from shapely.geometry import Polygon

from pipkit.data.synth.network import Network
from pipkit.data.synth.util import make_token, rnd

MAP_VERSION = "1.3"
MASK_RESOLUTION_M = 0.1


class MapJson:
    """Accumulates the geometric (node / line / polygon) and semantic layers."""

    def __init__(self, net: Network, seed: int) -> None:
        self.net, self.seed = net, seed
        self.node: list[dict] = []
        self.line: list[dict] = []
        self.polygon: list[dict] = []

    def _tok(self, *parts: object) -> str:
        return make_token("map", self.seed, self.net.location, *parts)

    def nodes(self, coords: np.ndarray) -> list[str]:
        toks = []
        for x, y in np.asarray(coords, dtype=np.float64):
            tok = self._tok("node", len(self.node))
            self.node.append({"token": tok, "x": rnd(x, 4), "y": rnd(y, 4)})
            toks.append(tok)
        return toks

    def add_line(self, coords: np.ndarray) -> str:
        tok = self._tok("line", len(self.line))
        self.line.append({"token": tok, "node_tokens": self.nodes(coords)})
        return tok

    def add_polygon(self, exterior: np.ndarray, holes: list[np.ndarray] | None = None) -> tuple[str, list[str]]:
        """Adds a polygon; returns its token and its exterior node tokens."""
        tok = self._tok("polygon", len(self.polygon))
        ext = self.nodes(exterior)
        hole_recs = [{"node_tokens": self.nodes(h)} for h in (holes or [])]
        self.polygon.append({"token": tok, "exterior_node_tokens": ext, "holes": hole_recs})
        return tok, ext

    def add_shapely(self, poly: Polygon) -> str:
        ext = np.asarray(poly.exterior.coords)[:-1]
        holes = [np.asarray(r.coords)[:-1] for r in poly.interiors]
        return self.add_polygon(ext, holes)[0]


def _lane_record(mj: MapJson, tok: str, outline: np.ndarray) -> dict:
    poly_tok, nodes = mj.add_polygon(outline)
    half = len(outline) // 2
    left, right = nodes[:half], nodes[half:][::-1]
    return {
        "token": tok, "polygon_token": poly_tok, "lane_type": "CAR",
        "from_edge_line_token": mj.add_line(np.array([outline[0], outline[-1]])),
        "to_edge_line_token": mj.add_line(np.array([outline[half - 1], outline[half]])),
        "left_lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in left],
        "right_lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in right],
    }


def _arcline_json(arcline: list[dict]) -> list[dict]:
    out = []
    for p in arcline:
        out.append({"start_pose": [rnd(v, 6) for v in p["start_pose"]], "end_pose": [rnd(v, 6) for v in p["end_pose"]],
                    "shape": p["shape"], "radius": rnd(p["radius"], 6),
                    "segment_length": [rnd(v, 6) for v in p["segment_length"]]})
    return out


def map_json(net: Network, seed: int) -> dict:
    """The full map-expansion record of ``net`` (what ``NuScenesMap`` loads)."""
    mj = MapJson(net, seed)
    drivable_tok = mj._tok("drivable_area", 0)
    parts = [net.drivable] if net.drivable.geom_type == "Polygon" else list(net.drivable.geoms)
    drivable = [{"token": drivable_tok, "polygon_tokens": [mj.add_shapely(p) for p in parts]}]
    road_segment = [{"token": s["token"], "polygon_token": mj.add_polygon(s["polygon"])[0],
                     "is_intersection": bool(s["is_intersection"]), "drivable_area_token": drivable_tok}
                    for s in net.road_segments]
    road_block = []
    for rb in net.road_blocks:
        p = rb["polygon"]
        road_block.append({"token": rb["token"], "polygon_token": mj.add_polygon(p)[0],
                           "from_edge_line_token": mj.add_line(np.array([p[0], p[3]])),
                           "to_edge_line_token": mj.add_line(np.array([p[1], p[2]])),
                           "road_segment_token": rb["road_segment_token"]})
    lane, lane_connector = [], []
    for tok, ln in net.lanes.items():
        if ln.is_connector:
            lane_connector.append({"token": tok, "polygon_token": mj.add_polygon(net.lane_polygons[tok])[0]})
        else:
            lane.append(_lane_record(mj, tok, net.lane_polygons[tok]))
    ped_crossing = [{"token": c.token, "polygon_token": mj.add_polygon(c.polygon)[0],
                     "road_segment_token": c.road_segment_token} for c in net.crossings]
    walkway = [{"token": mj._tok("walkway", k), "polygon_token": mj.add_shapely(w)}
               for k, w in enumerate(net.walkways) if w.geom_type == "Polygon"]
    road_divider = [{"token": mj._tok("road_divider", k), "line_token": mj.add_line(d["points"]),
                     "road_segment_token": d["road_segment_token"]} for k, d in enumerate(net.road_dividers)]
    lane_divider = []
    for k, pts in enumerate(net.lane_dividers):
        line_tok = mj.add_line(pts)
        nodes = mj.line[-1]["node_tokens"]
        lane_divider.append({"token": mj._tok("lane_divider", k), "line_token": line_tok,
                             "lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                       for n in nodes]})
    return {
        "version": MAP_VERSION,
        "polygon": mj.polygon, "line": mj.line, "node": mj.node,
        "drivable_area": drivable, "road_segment": road_segment, "road_block": road_block,
        "lane": lane, "ped_crossing": ped_crossing, "walkway": walkway, "stop_line": [], "carpark_area": [],
        "road_divider": road_divider, "lane_divider": lane_divider, "traffic_light": [],
        "canvas_edge": [rnd(net.canvas_m[0], 3), rnd(net.canvas_m[1], 3)],
        "connectivity": {tok: {"incoming": list(ln.incoming), "outgoing": list(ln.outgoing)}
                         for tok, ln in net.lanes.items()},
        "arcline_path_3": {tok: _arcline_json(ln.arcline) for tok, ln in net.lanes.items()},
        "lane_connector": lane_connector,
    }


def map_mask_png(net: Network) -> bytes:
    """Drivable-area mask at 0.1 m / px, row 0 = north edge (as ``MapMask`` reads it)."""
    w = int(np.ceil(net.canvas_m[0] / MASK_RESOLUTION_M))
    h = int(np.ceil(net.canvas_m[1] / MASK_RESOLUTION_M))
    mask = np.zeros((h, w), dtype=np.uint8)
    parts = [net.drivable] if net.drivable.geom_type == "Polygon" else list(net.drivable.geoms)
    for poly in parts:
        rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
        px = [np.stack([r[:, 0] / MASK_RESOLUTION_M, h - r[:, 1] / MASK_RESOLUTION_M], 1).round().astype(np.int32)
              for r in rings]
        cv2.fillPoly(mask, px[:1], 255)
        if len(px) > 1:
            cv2.fillPoly(mask, px[1:], 0)
    ok, buf = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise RuntimeError("could not encode the map mask")
    return buf.tobytes()
