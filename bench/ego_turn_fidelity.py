"""How close the turned-ego warp (``data.bev_rotation.warp_images``) comes to a real turned rig.

    python bench/ego_turn_fidelity.py                 # experiment=demo's world, train item 100, 25 deg
    python bench/ego_turn_fidelity.py --item 300 --yaw-deg 30

Draws one key frame of the default synthetic world twice with its own renderer, ground only (no
boxes): by the recorded rig and by the rig yawed on the car (every camera turned about its own
optical centre). Then it warps the first to the yawed rig (:func:`pipkit.data.ego_turn.warp_to_yawed_rig`)
and prints, per camera, the mean |difference| (grey levels) to the yawed rig's own drawing, for
the warped and for the unwarped images, over the rows below the horizon (the renderer's sky is a
gradient by image row, which no yaw keeps). Nothing is trained or written.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from pipkit.commands.build import build_datamodule
from pipkit.config import compose
from pipkit.data.ego_turn import warp_to_yawed_rig, yawed_rig
from pipkit.data.synth.config import SynthConfig
from pipkit.data.synth.render import Camera, background, camera_rig, render_camera
from pipkit.data.synth.scene import world_for


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--item", type=int, default=100, help="train key frame of the index")
    parser.add_argument("--yaw-deg", type=float, default=25.0)
    args = parser.parse_args()
    cfg = compose("train", ["experiment=demo", "data.num_workers=0"])
    dm = build_datamodule(cfg, lightning=False)
    dm.setup("fit")
    rec = dm.index.split("train")[args.item]
    _, _, _, layers = world_for(SynthConfig(), rec["location"])
    h, w = (int(v) for v in cfg.data.image_size)
    rig = camera_rig(w, h)
    pose = rec["global_from_ego"][-1]

    def draw(cams: list[Camera]) -> np.ndarray:
        return np.stack([render_camera(c, pose, layers, [], background(w, h, c.intrinsic[1, 2]))[..., ::-1] for c in cams])

    cam_from_ego = np.stack([np.linalg.inv(c.ego_from_cam) for c in rig])
    yaw = math.radians(args.yaw_deg)
    yawed = [Camera(c.channel, np.linalg.inv(m), c.intrinsic, w, h) for c, m in zip(rig, yawed_rig(cam_from_ego, yaw), strict=True)]
    plain, truth = draw(rig), draw(yawed)
    warped, _ = warp_to_yawed_rig(plain, np.stack([c.intrinsic for c in rig]), cam_from_ego, yaw)
    print(f"train item {args.item}, {w}x{h}, rig yawed by {args.yaw_deg:g} deg; mean |difference| to the yawed rig's drawing")
    print("| camera | warped | unwarped |\n|---|---|---|")
    for v, cam in enumerate(rig):
        ground = slice(int(cam.intrinsic[1, 2]) + 4, None)
        err = np.abs(warped[v, ground].astype(int) - truth[v, ground].astype(int)).mean()
        before = np.abs(plain[v, ground].astype(int) - truth[v, ground].astype(int)).mean()
        print(f"| {cam.channel} | {err:.1f} | {before:.1f} |")


if __name__ == "__main__":
    main()
