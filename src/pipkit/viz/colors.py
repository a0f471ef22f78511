"""One palette for every picture (BGR, as OpenCV draws)."""

from __future__ import annotations

from pipkit.data.classes import DET_CLASSES, MAP_CLASSES

DET_COLORS_BGR: dict[str, tuple[int, int, int]] = {
    "car": (255, 158, 0),
    "truck": (80, 127, 255),
    "construction_vehicle": (0, 215, 255),
    "bus": (255, 0, 255),
    "trailer": (47, 79, 139),
    "barrier": (180, 180, 180),
    "motorcycle": (0, 69, 255),
    "bicycle": (60, 20, 220),
    "pedestrian": (230, 216, 173),
    "traffic_cone": (0, 140, 255),
}
MAP_COLORS_BGR: dict[str, tuple[int, int, int]] = {
    "divider": (0, 200, 255),
    "ped_crossing": (255, 80, 80),
    "boundary": (60, 220, 60),
}
BACKGROUND_BGR = (32, 32, 32)
TEXT_BGR = (235, 235, 235)
EGO_BGR = (0, 255, 0)


def det_color(label: int) -> tuple[int, int, int]:
    return DET_COLORS_BGR[DET_CLASSES[int(label)]]


def map_color(label: int) -> tuple[int, int, int]:
    return MAP_COLORS_BGR[MAP_CLASSES[int(label)]]
