"""Dataset and DataModule: batch shapes and dtypes, frames of the calibrations, image errors.

Runs on the tiny synthetic world of the session fixture ``tiny_synth_root``.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from helpers.worlds import linked_copy, own_file
from pipkit import registry
from pipkit.data.datamodule import PIPDataModule
from pipkit.data.dataset import NuScenesDataset
from pipkit.data.index import IndexConfig, build_index, load_index
from pipkit.data.types import Batch, collate_samples
from pipkit.errors import DataError, DataFileError

H, W = 64, 112


def _module(root, cache_dir, **kw) -> PIPDataModule:
    args = dict(root=str(root), cache_dir=str(cache_dir), image_size=(H, W), batch_size=2, num_workers=0)
    return PIPDataModule(**(args | kw))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("dm-cache")


@pytest.mark.parametrize("num_workers", [0, 2])
def test_batches_have_documented_shapes_and_dtypes(tiny_synth_root, cache_dir, num_workers: int) -> None:
    """A train batch from the DataModule (in-process and with 2 worker processes) stacks
    (B, T_h, N_v, 3, H, W) float32 normalized images, (B, T_h, N_v, 4, 4) projections and
    (B, T_h, 4, 4) past poses whose last entry is the identity; GT are per-sample lists of
    the documented shapes and dtypes."""
    dm = _module(tiny_synth_root, cache_dir, num_workers=num_workers, photometric_aug=True)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, Batch) and len(batch) == 2
    assert batch.imgs.shape == (2, 3, 6, 3, H, W) and batch.imgs.dtype == torch.float32
    assert -3.0 < float(batch.imgs.min()) and float(batch.imgs.max()) < 3.0  # ImageNet-normalized
    assert batch.img_from_ego.shape == (2, 3, 6, 4, 4) and batch.img_from_ego.dtype == torch.float32
    assert batch.ego_from_past.shape == (2, 3, 4, 4)
    torch.testing.assert_close(batch.ego_from_past[:, -1], torch.eye(4).expand(2, 4, 4))
    for i in range(2):
        m = batch.gt_boxes[i].shape[0]
        assert batch.gt_boxes[i].shape == (m, 9) and batch.gt_boxes[i].dtype == torch.float32
        assert batch.gt_labels[i].shape == (m,) and batch.gt_labels[i].dtype == torch.int64
        assert batch.gt_future[i].shape == (m, 12, 2) and batch.gt_future_valid[i].dtype == torch.bool
        k = batch.gt_map_pts[i].shape[0]
        assert batch.gt_map_pts[i].shape == (k, 20, 2) and batch.gt_map_labels[i].shape == (k,)
        assert {"sample_token", "scene_name", "timestamp_us", "instance_tokens"} <= set(batch.meta[i])
        assert len(batch.meta[i]["instance_tokens"]) == m
    val = next(iter(dm.val_dataloader()))
    assert val.imgs.shape[1:] == (3, 6, 3, H, W)


def test_dataset_is_registered_and_matches_the_index(tiny_synth_root, cache_dir) -> None:
    """The registry builds 'nuscenes' into a NuScenesDataset with one item per indexed sample."""
    path, stats = build_index(IndexConfig(root=str(tiny_synth_root)), cache_dir)
    ds = registry.build("dataset", {"name": "nuscenes", "image_size": (H, W)}, index=path, split="val")
    assert isinstance(ds, NuScenesDataset) and len(ds) == stats["samples"]["val"]


def test_box_centre_projects_into_the_camera_facing_it(tiny_synth_root, cache_dir) -> None:
    """Every GT box centre 4..40 m away projects, through img_from_ego of the current frame,
    in front of and inside the image of the camera whose optical axis is closest to the
    box's bearing; fails if intrinsics, resize scaling or cam_from_ego are wrong or mixed up."""
    path, _ = build_index(IndexConfig(root=str(tiny_synth_root)), cache_dir)
    ds = NuScenesDataset(path, "val", image_size=(H, W))
    checked = 0
    for item in range(0, len(ds), max(1, len(ds) // 4)):
        s = ds[item]
        proj = s.img_from_ego[-1].double()  # (N_v, 4, 4)
        axes = torch.stack([_optical_axis(p) for p in proj])  # (N_v, 2)
        for box in s.gt_boxes.double():
            xy = box[:2]
            dist = float(xy.norm())
            if not 4.0 < dist < 40.0:
                continue
            cam = int(torch.argmax(axes @ (xy / dist)))
            uvd = proj[cam] @ torch.tensor([*box[:3].tolist(), 1.0], dtype=torch.float64)
            assert uvd[2] > 0
            u, v = float(uvd[0] / uvd[2]), float(uvd[1] / uvd[2])
            assert 0 <= u < W and 0 <= v < H, (item, cam, u, v)
            checked += 1
    assert checked > 0


def _optical_axis(img_from_ego: torch.Tensor) -> torch.Tensor:
    """Unit ego-frame (x, y) direction of a camera's optical axis: row 2 of the projection is
    the camera z (depth) axis expressed in the ego frame."""
    axis = img_from_ego[2, :2]
    return axis / axis.norm()


def _damaged_dataset(tiny_synth_root, tmp_path, how: str) -> tuple[NuScenesDataset, str]:
    root = linked_copy(tiny_synth_root, tmp_path / "world")
    path, _ = build_index(IndexConfig(root=str(root)), tmp_path / "cache")
    ds = NuScenesDataset(load_index(path), "train", image_size=(H, W))
    rel = ds.records[0]["filenames"][-1][2]
    if how == "missing":
        (root / rel).unlink()
    else:
        own_file(root, rel).write_bytes(b"\xff\xd8 this is not a jpeg \xff\xd9")
    return ds, str(root / rel)


@pytest.mark.parametrize("how", ["missing", "corrupt"])
def test_unreadable_image_at_load_time_raises_data_file_error(tiny_synth_root, tmp_path, how: str) -> None:
    """An image that vanished or got corrupted after prepare raises DataFileError naming the
    file, in-process and from a DataLoader worker process, and the error pickles intact."""
    ds, bad = _damaged_dataset(tiny_synth_root, tmp_path, how)
    with pytest.raises(DataFileError) as exc:
        ds[0]
    assert exc.value.path == bad and bad in str(exc.value) and "cannot read image" in str(exc.value)
    again = pickle.loads(pickle.dumps(exc.value))
    assert isinstance(again, DataFileError) and again.path == bad
    loader = DataLoader(ds, batch_size=1, num_workers=1, collate_fn=collate_samples)
    with pytest.raises(DataFileError) as exc:
        next(iter(loader))
    assert exc.value.path == bad and str(exc.value) == f"{bad}: cannot read image"


def test_photometric_aug_is_reproducible_and_changes_images(tiny_synth_root, cache_dir) -> None:
    """With the same seed two fresh datasets give identical jittered images; the jitter
    changes the images relative to no augmentation; geometry and GT are unaffected."""
    path, _ = build_index(IndexConfig(root=str(tiny_synth_root)), cache_dir)
    plain = NuScenesDataset(path, "train", image_size=(H, W))[0]
    a = NuScenesDataset(path, "train", image_size=(H, W), photometric_aug=True, seed=3)[0]
    b = NuScenesDataset(path, "train", image_size=(H, W), photometric_aug=True, seed=3)[0]
    torch.testing.assert_close(a.imgs, b.imgs)
    assert not torch.allclose(a.imgs, plain.imgs)
    torch.testing.assert_close(a.img_from_ego, plain.img_from_ego)
    torch.testing.assert_close(a.gt_boxes, plain.gt_boxes)


def test_datamodule_bad_root_gives_data_error(tmp_path) -> None:
    """A DataModule on a root that does not exist fails in prepare_data with a DataError."""
    dm = _module(tmp_path / "nope", tmp_path / "cache")
    with pytest.raises(DataError, match="does not exist"):
        dm.prepare_data()


def test_history_images_are_the_previous_frames(tiny_synth_root, cache_dir) -> None:
    """For a sample with full history, the T_h image stacks differ between frames (they come
    from different key frames) while padded frames at a scene start are exact repeats."""
    path, _ = build_index(IndexConfig(root=str(tiny_synth_root)), cache_dir)
    ds = NuScenesDataset(path, "train", image_size=(H, W))
    first = ds[0]
    assert first.meta["history_valid"] == [False, False, True]
    torch.testing.assert_close(first.imgs[0], first.imgs[2])
    full = next(i for i, r in enumerate(ds.records) if all(r["history_valid"]))
    s = ds[full]
    assert not torch.equal(s.imgs[0], s.imgs[2])
    assert np.allclose(s.ego_from_past[-1].numpy(), np.eye(4))


MINI_SYNTH = dict(
    seed=1, num_train_scenes=1, num_val_scenes=1, scene_duration_s=2.0, image_width=64, image_height=36,
    grid_size=2, num_vehicles=4, num_pedestrians=2, num_cyclists=0, num_parked=0, num_road_works=0,
    lidar_points_ground=50,
)  # fmt: skip


def test_synthetic_world_is_generated_once_into_the_cache(tmp_path) -> None:
    """With ``synthetic`` given, setup (without an explicit prepare_data) generates the world
    into cache_dir/synth-<key>, indexes it and yields batches; a second DataModule with the
    same config reuses world and index instead of writing them again."""
    dm = PIPDataModule(synthetic=MINI_SYNTH, cache_dir=str(tmp_path), image_size=(H, W), batch_size=1)
    root = dm.synthetic_root()
    assert root.parent == tmp_path and root.name.startswith("synth-")
    dm.setup("fit")
    assert (root / "pipkit_synth.json").is_file() and dm.index is not None
    assert next(iter(dm.train_dataloader())).imgs.shape[:3] == (1, 3, 6)
    marker_mtime = (root / "pipkit_synth.json").stat().st_mtime_ns
    index_mtime = dm.index.path.stat().st_mtime_ns
    again = PIPDataModule(synthetic=MINI_SYNTH, cache_dir=str(tmp_path), image_size=(H, W))
    again.prepare_data()
    again.setup("fit")
    assert (root / "pipkit_synth.json").stat().st_mtime_ns == marker_mtime
    assert again.index.path == dm.index.path and again.index.path.stat().st_mtime_ns == index_mtime
    assert again.prepare_stats["samples"] == dm.index.stats["samples"]


def test_validation_reads_every_nth_val_sample(tiny_synth_root, cache_dir) -> None:
    """val_every_n=3: the fit loop's val loader yields val samples 0, 3, 6, ...; the split's own loader
    (eval, predict) still yields them all."""
    dm = _module(tiny_synth_root, cache_dir, val_every_n=3)
    dm.prepare_data()
    dm.setup("fit")
    records = dm.datasets["val"].records
    assert len(records) > 3
    tokens = [meta["sample_token"] for batch in dm.val_dataloader() for meta in batch.meta]
    assert tokens == [rec["sample_token"] for rec in records[::3]]
    assert len(dm.dataloader("val", shuffle=False).dataset) == len(records)


@pytest.mark.parametrize("bad", [0, 1.5, True], ids=["zero", "float", "bool"])
def test_a_bad_val_every_n_is_named(tiny_synth_root, cache_dir, bad) -> None:
    from pipkit.errors import ConfigError

    with pytest.raises(ConfigError, match=f"data.val_every_n must be an integer >= 1, got {bad}"):
        _module(tiny_synth_root, cache_dir, val_every_n=bad)
