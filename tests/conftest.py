"""Shared fixtures of the fast test tier."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Under pytest-xdist (`make test` runs 2 workers) each worker, and each CLI process it starts,
# gets its share of the cores: torch's default of one thread per core in every worker
# oversubscribes them. Set before any test module imports torch; an explicit setting wins.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
if _WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // _WORKERS)))

TINY_SYNTH_OVERRIDES = dict(
    seed=7, num_train_scenes=2, num_val_scenes=1, scene_duration_s=6.0, image_width=160, image_height=90,
    grid_size=3, num_vehicles=24, num_pedestrians=14, num_cyclists=4, num_parked=6, num_road_works=2,
    lidar_points_ground=600,
)
"""The tiny world: 2 train + 1 val scene of 6 s (12 key frames each), 160x90 images."""


@pytest.fixture(scope="session")
def tiny_synth_config():
    """The :class:`SynthConfig` of ``tiny_synth_root``."""
    from pipkit.data.synth import SynthConfig

    return SynthConfig(**TINY_SYNTH_OVERRIDES)


@pytest.fixture(scope="session")
def tiny_synth_root(tmp_path_factory: pytest.TempPathFactory, tiny_synth_config) -> Path:
    """A tiny synthetic nuScenes-format root (v1.0-trainval), generated once per session.

    Read it, never write to it: it is shared by every test of the session.
    """
    from pipkit.data.synth import generate

    root = tmp_path_factory.mktemp("tiny_synth") / "nuscenes"
    generate(tiny_synth_config, root, workers=1)
    return root


@pytest.fixture
def one_thread():
    """One intra-op thread for a test of tiny tensors: as fast, and immune to oversubscription on shared cores.

    Files of such tests use it for every test with ``pytestmark = pytest.mark.usefixtures("one_thread")``.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
