"""Class lists fixed by DESIGN.md (order matters: indices are labels)."""

from __future__ import annotations

DET_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
"""The 10 nuScenes detection classes; index = label."""

DET_CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(DET_CLASSES)}

STATIC_CLASSES: frozenset[str] = frozenset({"barrier", "traffic_cone"})
"""Classes that get no motion loss."""

DYNAMIC_CLASSES: tuple[str, ...] = tuple(c for c in DET_CLASSES if c not in STATIC_CLASSES)
DYNAMIC_LABELS: tuple[int, ...] = tuple(DET_CLASS_INDEX[c] for c in DYNAMIC_CLASSES)

MAP_CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")
MAP_CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(MAP_CLASSES)}

CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
"""The nuScenes camera channels in the order pipkit stacks them (N_v = 6)."""

MAP_LOCATIONS: tuple[str, ...] = (
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
    "boston-seaport",
)
"""The four map locations the nuScenes devkit accepts."""
