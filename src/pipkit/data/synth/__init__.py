"""A procedural driving world written in the nuScenes v1.0 format.

``generate(SynthConfig(...), root)`` writes tables, camera JPEGs, LIDAR_TOP sweeps, the
map expansion of all four locations, ``splits.json`` and a ``pipkit_synth.json`` marker.
The official nuscenes-devkit reads the result unmodified.
"""

from pipkit.data.synth.config import GENERATOR_VERSION, SynthConfig
from pipkit.data.synth.writer import MARKER_NAME, generate, read_synth_marker, scene_plans

__all__ = ["GENERATOR_VERSION", "MARKER_NAME", "SynthConfig", "generate", "read_synth_marker", "scene_plans"]
