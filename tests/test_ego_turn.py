"""A turned ego (`data.bev_rotation.warp_images`): the yawed rig, the warped images against the
synthetic world rendered by the yawed cameras themselves, where a marked ground point goes, and
the dataset's turned-ego item.

Renders use the synthetic world's own renderer at 176x96 without boxes (the ground alone), so
they run in a fraction of a second.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipkit.data.bev_rotation import BevRotation, yaw_se3
from pipkit.data.dataset import NuScenesDataset
from pipkit.data.ego_turn import warp_to_yawed_rig, yawed_rig
from pipkit.data.index import IndexConfig, build_index, load_index
from pipkit.data.synth.render import Camera, background, camera_rig, render_camera
from pipkit.data.synth.scene import world_for
from pipkit.errors import ConfigError
from pipkit.geometry import invert_se3

W, H = 176, 96


def _rig() -> tuple[list[Camera], np.ndarray, np.ndarray]:
    rig = camera_rig(W, H)
    cam_from_ego = np.stack([np.linalg.inv(c.ego_from_cam) for c in rig])
    return rig, np.stack([c.intrinsic for c in rig]), cam_from_ego


def _pixel(intrinsic: np.ndarray, cam_from_ego: np.ndarray, xyz) -> tuple[np.ndarray, float]:
    p = cam_from_ego[:3, :3] @ np.asarray(xyz, np.float64) + cam_from_ego[:3, 3]
    uv = intrinsic @ (p / p[2])
    return uv[:2], float(p[2])


@pytest.mark.parametrize("yaw_deg", [90.0, -30.0], ids=["quarter-turn-left", "30-deg-right"])
def test_yawed_rig_keeps_each_centre_and_turns_each_axis(yaw_deg) -> None:
    """The optical centre of every camera stays; its axis turns about +z by the yaw (the front
    camera's +x axis by a quarter turn left becomes +y), and its image rows stay level."""
    _, _, cam_from_ego = _rig()
    out = yawed_rig(cam_from_ego, math.radians(yaw_deg))
    for old, new in zip(cam_from_ego, out, strict=True):
        old_inv, new_inv = np.linalg.inv(old), np.linalg.inv(new)
        np.testing.assert_allclose(new_inv[:3, 3], old_inv[:3, 3], atol=1e-9)
        np.testing.assert_allclose(new_inv[:3, 2], yaw_se3(math.radians(yaw_deg))[:3, :3] @ old_inv[:3, 2], atol=1e-9)
        assert abs(new_inv[2, 2]) < 1e-9  # the axis stays horizontal
    front = np.linalg.inv(out[0])[:3, 2]
    if yaw_deg == 90.0:
        np.testing.assert_allclose(front, [0.0, 1.0, 0.0], atol=1e-9)


def test_invert_se3_inverts_a_batch_as_each_one() -> None:
    """geometry.invert_se3 on the rig's (6, 4, 4) stack equals the general inverse of each."""
    _, _, cam_from_ego = _rig()
    np.testing.assert_allclose(invert_se3(cam_from_ego), np.linalg.inv(cam_from_ego), atol=1e-12)
    np.testing.assert_allclose(invert_se3(cam_from_ego[0]), np.linalg.inv(cam_from_ego[0]), atol=1e-12)


def test_zero_yaw_is_the_identity() -> None:
    """No turn: the images and the rig come back as they are."""
    _, intrinsics, cam_from_ego = _rig()
    imgs = np.random.default_rng(0).integers(0, 256, (6, H, W, 3), dtype=np.uint8)
    out, rig = warp_to_yawed_rig(imgs, intrinsics, cam_from_ego, 0.0)
    np.testing.assert_array_equal(out, imgs)
    np.testing.assert_allclose(rig, cam_from_ego, atol=1e-12)


@pytest.mark.parametrize(
    ("xyz", "source", "yaw_deg"),
    [
        ([12.0, 1.5, 0.0], 0, 10.0),  # ahead, still in the front camera's own view
        ([20.0, 6.0, 1.2], 0, -12.0),  # above the ground: the own camera is exact at any depth
        ([9.0, 8.5, 0.0], 2, 25.0),  # ahead-left, which the front-left camera saw: the strip from a neighbour
    ],
    ids=["own-ground", "own-above-ground", "neighbour-ground"],
)
def test_a_marked_point_lands_where_the_yawed_front_camera_sees_it(xyz, source, yaw_deg) -> None:
    """A bright 3x3 spot painted where camera ``source`` sees the point appears, after the warp,
    in the front camera's new image at the point's projection through the yawed rig (1 px)."""
    _, intrinsics, cam_from_ego = _rig()
    imgs = np.zeros((6, H, W, 3), np.uint8)
    (u, v), depth = _pixel(intrinsics[source], cam_from_ego[source], xyz)
    assert depth > 0 and 2 <= u < W - 2 and 2 <= v < H - 2
    col, row = int(u), int(v)  # pixel-edge convention: pixel i spans [i, i + 1), as the BEV encoders project
    imgs[source, row - 1:row + 2, col - 1:col + 2] = 255
    out, rig = warp_to_yawed_rig(imgs, intrinsics, cam_from_ego, math.radians(yaw_deg))
    (u2, v2), depth2 = _pixel(intrinsics[0], rig[0], xyz)
    assert depth2 > 0 and 0 <= u2 < W and 0 <= v2 < H
    spot = np.argwhere(out[0, ..., 0] > 128)
    assert len(spot) > 0, "the spot is gone"
    centre_vu = spot.mean(axis=0) + 0.5  # the spot's centre in the same convention
    assert abs(centre_vu[1] - u2) <= 1.0 and abs(centre_vu[0] - v2) <= 1.0, (centre_vu, (v2, u2))


@pytest.fixture(scope="module")
def frame(tiny_synth_config, tiny_synth_root):
    """The ground layers of the tiny world's first train map and one of its ego poses."""
    index_path, _ = build_index(IndexConfig(root=str(tiny_synth_root)), tiny_synth_root.parent / "ego-turn-cache")
    index = load_index(index_path)
    rec = index.split("train")[len(index.split("train")) // 2]
    _, _, _, layers = world_for(tiny_synth_config, rec["location"])
    return index, layers, rec["global_from_ego"][-1]


def _render(cams: list[Camera], layers, global_from_ego: np.ndarray) -> np.ndarray:
    return np.stack([render_camera(c, global_from_ego, layers, [], background(W, H, c.intrinsic[1, 2]))[..., ::-1]
                     for c in cams])


def test_warped_images_match_the_world_rendered_by_the_yawed_cameras(frame) -> None:
    """The synthetic world drawn by the yawed rig itself is the truth: below the horizon (the
    renderer's sky is a gradient by image row, which no yaw keeps) every warped camera lies
    within half the unwarped image's distance of it (mean |difference| per channel; 25 deg:
    about 6 against 15-30 grey levels)."""
    _, layers, global_from_ego = frame
    rig, intrinsics, cam_from_ego = _rig()
    yaw = math.radians(25.0)
    new_cam_from_ego = yawed_rig(cam_from_ego, yaw)
    yawed = [Camera(c.channel, np.linalg.inv(m), c.intrinsic, W, H) for c, m in zip(rig, new_cam_from_ego, strict=True)]
    plain, truth = _render(rig, layers, global_from_ego), _render(yawed, layers, global_from_ego)
    warped, _ = warp_to_yawed_rig(plain, intrinsics, cam_from_ego, yaw)
    far_off = []
    for v, cam in enumerate(rig):
        ground = slice(int(cam.intrinsic[1, 2]) + 4, None)
        err = np.abs(warped[v, ground].astype(int) - truth[v, ground].astype(int)).mean()
        unwarped = np.abs(plain[v, ground].astype(int) - truth[v, ground].astype(int)).mean()
        assert err <= 0.5 * unwarped + 0.5, (cam.channel, err, unwarped)  # +0.5: a camera on bare tarmac
        far_off.append(unwarped)
    assert sum(u > 5.0 for u in far_off) >= 3  # the pose shows markings that the yaw moves


def test_dataset_turned_ego_item(frame) -> None:
    """With warp_images the item's GT is turned as with the plain rotation, and its cameras keep
    the rig's own orientations in the turned frame (their centres turned by the yaw); the images
    change, the GT does not differ from the plain rotation's."""
    index, _, _ = frame
    turn = {"max_deg": 40.0, "share": 1.0}
    plain = NuScenesDataset(index, "train", image_size=(H, W))
    frame_only = NuScenesDataset(index, "train", image_size=(H, W), bev_rotation=turn, seed=3)
    ego = NuScenesDataset(index, "train", image_size=(H, W), bev_rotation={**turn, "warp_images": True}, seed=3)
    item = len(ego) // 3
    p, f, e = plain[item], frame_only[item], ego[item]
    yaw = e.meta["bev_rotation_rad"]
    assert yaw == f.meta["bev_rotation_rad"] and abs(yaw) > 0
    for name in ("gt_boxes", "gt_future", "gt_map_pts", "ego_from_past"):
        np.testing.assert_allclose(getattr(e, name).numpy(), getattr(f, name).numpy(), atol=1e-5)
    rot = yaw_se3(yaw)[:3, :3]
    for t in range(e.img_from_ego.shape[0]):
        for v in range(e.img_from_ego.shape[1]):
            got, want = e.img_from_ego[t, v].double().numpy(), p.img_from_ego[t, v].double().numpy()
            np.testing.assert_allclose(got[:3, :3], want[:3, :3], rtol=1e-4, atol=1e-3)  # K @ the rig's rotation
            centre_got = -np.linalg.solve(got[:3, :3], got[:3, 3])
            centre_want = -np.linalg.solve(want[:3, :3], want[:3, 3])
            np.testing.assert_allclose(centre_got, rot @ centre_want, atol=1e-3)
    assert not np.allclose(e.imgs.numpy(), p.imgs.numpy())
    np.testing.assert_allclose(e.imgs.numpy().mean(), p.imgs.numpy().mean(), atol=0.2)


def test_warp_images_must_be_a_bool() -> None:
    """A bad warp_images is a ConfigError naming the option; unknown keys list it as known."""
    with pytest.raises(ConfigError, match=r"data\.bev_rotation\.warp_images must be true or false"):
        BevRotation(max_deg=10.0, warp_images="yes")
    with pytest.raises(ConfigError, match="known: max_deg, share, warp_images"):
        BevRotation.from_config({"max_deg": 10.0, "warp": True})
