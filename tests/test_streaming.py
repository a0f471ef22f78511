"""Streaming inference (BEVFormer's test mode): one BEV a frame from the previous frame's state, the
fallbacks to the whole window, and the scene-ordered inference sampler (tiny sizes)."""

from __future__ import annotations

import math

import pytest
import torch

from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.sampling import SceneSampler
from pipkit.data.types import Sample, collate_samples
from pipkit.geometry import rig_img_from_ego
from pipkit.models.output import BEVStream, PIPOutput

H, W, N_V, T_F = 64, 112, 6, 12
TINY = [
    "experiment=demo", f"data.image_size=[{H},{W}]",
    "model.embed_dims=32", "model.num_agent_queries=12", "model.num_modes=3",
    "model.bev_encoder.bev_shape=[16,16]", "model.map_head.num_instances=6", "model.map_head.num_points=8",
    "model.det_head.num_layers=2", "model.map_head.num_layers=2",
    "loss.motion.anchors_m=[[0,0],[20,0],[-20,0]]",
]
"""The demo model (bevformer with the temporal fusion conv, a det head that reads the aligned previous BEV
and detects in it), at test sizes."""

TOL = 1e-4
"""Streamed and recomputed outputs agree to 1e-4 (absolute and relative), not bit for bit: the window
composes each step's pose as inv(ego_from_past[t]) @ ego_from_past[t-1] of poses given in the last frame,
the stream reads that step directly from each frame's own ego_from_past[-2]; the float32 rounding of the
two moves the bilinear warp's sampling points by ~1e-6 cells."""


def build(*overrides: str):
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, *overrides]))
    module.eval()
    return module


def pose(k: int) -> torch.Tensor:
    """global_from_ego of key frame k of a scene: the ego drives 2 m a frame and turns 0.05 rad a frame."""
    yaw = 0.05 * k
    out = torch.eye(4)
    out[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    out[0, 3], out[1, 3] = 2.0 * k, 0.3 * k
    return out


def frame_images(scene: str, k: int) -> torch.Tensor:
    """The images of a frame, (N_v, 3, H, W): the same whichever window reads it."""
    g = torch.Generator().manual_seed(1000 * ord(scene) + k)
    return torch.randn(N_V, 3, H, W, generator=g)


def window(k: int, t_h: int, stride: int, scene: str = "A") -> Sample:
    """Key frame k of ``scene`` with its history window, as the dataset gives it: frames k - stride * (T_h - 1 - t),
    an earlier frame than the scene's first repeated as padding (``history_valid`` False)."""
    wanted = [k - stride * (t_h - 1 - t) for t in range(t_h)]
    earliest = next(i for i in wanted if i >= 0)
    frames = [i if i >= 0 else earliest for i in wanted]
    rig = torch.from_numpy(rig_img_from_ego((H, W))).float()
    cur_from_global = torch.linalg.inv(pose(k))
    return Sample(
        imgs=torch.stack([frame_images(scene, i) for i in frames]),
        img_from_ego=rig.expand(t_h, N_V, 4, 4).clone(),
        ego_from_past=torch.stack([cur_from_global @ pose(i) for i in frames]),
        gt_boxes=torch.zeros(0, 9), gt_labels=torch.zeros(0, dtype=torch.long), gt_future=torch.zeros(0, T_F, 2),
        gt_future_valid=torch.zeros(0, T_F, dtype=torch.bool), gt_map_pts=torch.zeros(0, 8, 2),
        gt_map_labels=torch.zeros(0, dtype=torch.long),
        meta={"sample_token": f"{scene}{k}", "scene_name": scene, "timestamp_us": 500_000 * k,
              "frame_tokens": [f"{scene}{i}" for i in frames], "history_valid": [i >= 0 for i in wanted]},
    )


def assert_same(a: PIPOutput, b: PIPOutput) -> None:
    for name in ("det_logits", "det_boxes", "map_logits", "map_pts", "traj", "mode_logits"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=TOL, rtol=TOL, msg=name)
    torch.testing.assert_close(a.stream.bev, b.stream.bev, atol=TOL, rtol=TOL)


@pytest.mark.parametrize("t_h", [2, 3])
@torch.no_grad()
def test_streamed_frames_equal_the_window_over_them(t_h: int) -> None:
    """A stream whose first frame had no earlier one: streaming frames 1 .. T_h-1 gives, at frame T_h-1, the
    outputs (det, map, motion, the next state) of the recompute over the window of frames 0 .. T_h-1."""
    model = build(f"data.num_history_frames={t_h}", "data.history_stride=1").model
    assert model.can_stream
    first = collate_samples([window(0, t_h, 1)])
    feats = model._features(first.imgs[:, -1:])
    state = model.bev_encoder.stream_step(feats, first.img_from_ego[:, -1:], None, torch.eye(4)[None], (H, W)).state
    for k in range(1, t_h):
        out = model(collate_samples([window(k, t_h, 1)]), stream=BEVStream(state))
        state = out.stream.bev
    recomputed = model(collate_samples([window(t_h - 1, t_h, 1)]))
    assert_same(out, recomputed)


@torch.no_grad()
def test_a_stream_reads_only_the_current_frames_images() -> None:
    """Streaming feeds only the current frame to the backbone: the history frames' images do not matter."""
    model = build().model
    stride = model.history_stride
    prev = model(collate_samples([window(2, 2, stride)]))
    batch = collate_samples([window(4, 2, stride)])
    out = model(batch, stream=prev.stream)
    batch.imgs[:, :-1] = 0.0
    assert_same(model(batch, stream=prev.stream), out)


def run(module, samples: list[list[Sample]]) -> list[PIPOutput]:
    with torch.no_grad():
        return [module.infer(collate_samples(batch)) for batch in samples]


@pytest.fixture(scope="module")
def demo():
    """The demo model (T_h = 2, history_stride = 2, which the fallback cases' frame numbers assume), streaming on."""
    module = build()
    assert (module.model.num_history_frames, module.model.history_stride) == (2, 2)
    module.streaming = True
    return module


def test_time_order_streams_after_the_first_frames(demo) -> None:
    """In time order with history_stride 2, the frames whose previous frame (2 key frames back) is padding
    recompute, every later one streams from exactly that frame's state."""
    demo.stream_memory.clear()
    stride = demo.model.history_stride
    samples = [window(k, 2, stride) for k in range(2 * stride)]
    outs = run(demo, [[s] for s in samples])
    assert (demo.stream_memory.recomputed, demo.stream_memory.streamed) == (stride, stride)
    with torch.no_grad():
        for k in range(stride):
            assert_same(outs[k], demo.model(collate_samples([samples[k]])))
        for k in range(stride, 2 * stride):
            assert_same(outs[k], demo.model(collate_samples([samples[k]]), stream=outs[k - stride].stream))


@pytest.mark.parametrize("case", ["gap", "new_scene", "shuffled", "batch_in_time_order", "off"])
def test_fallbacks_recompute_the_window(demo, case: str) -> None:
    """A gap in the key frames, a new scene, a shuffled loader, a batch of B > 1 in time order (sample i + 1
    needs sample i of the same step) and streaming=false each compute the whole window: the outputs are
    the model's without a stream."""
    demo.stream_memory.clear()
    s = demo.model.history_stride
    batches = {
        "gap": [[window(k, 2, s)] for k in (0, 1, 2, 3)] + [[window(6, 2, s)]],  # frame 4 is missing
        "new_scene": [[window(k, 2, s)] for k in (0, 1, 2, 3)] + [[window(s, 2, s, "B")]],  # B entered mid-way
        "shuffled": [[window(k, 2, s)] for k in (5, 1, 4, 0, 3)],
        # frame 4 needs frame 2, computed in the same step
        "batch_in_time_order": [[window(0, 2, s)], [window(1, 2, s)], [window(2, 2, s), window(4, 2, s)]],
        "off": [[window(k, 2, s)] for k in range(3)],
    }[case]
    demo.streaming = case != "off"
    try:
        outs = run(demo, batches)
    finally:
        demo.streaming = True
    with torch.no_grad():
        assert_same(outs[-1], demo.model(collate_samples(batches[-1])))
    if case != "off":
        assert demo.stream_memory.recomputed >= len(batches[-1])


def test_a_batch_streams_when_every_sample_has_its_previous_frame(demo) -> None:
    """B = 2 samples of two scenes, each previous frame stored by the step before: the batch streams, each
    sample from its own scene's state."""
    demo.stream_memory.clear()
    s = demo.model.history_stride
    first = [window(0, 2, s, "A"), window(0, 2, s, "B")]
    second = [window(s, 2, s, "A"), window(s, 2, s, "B")]
    outs = run(demo, [first, second])
    assert (demo.stream_memory.recomputed, demo.stream_memory.streamed) == (2, 2)
    with torch.no_grad():
        want = demo.model(collate_samples(second), stream=outs[0].stream)
    assert_same(outs[1], want)
    single = run(demo, [[window(0, 2, s, "B")]])[0]  # B's state is B's: the batch's second row
    torch.testing.assert_close(outs[0].stream.bev[1:], single.stream.bev, atol=TOL, rtol=TOL)


def test_an_encoder_that_cannot_stream_always_recomputes() -> None:
    """lss averages every aligned history BEV (a window, no recurrent state): the model cannot stream, the
    module recomputes with streaming on, and a stream handed to the model is refused."""
    module = build("model/bev_encoder=lss", "model/det_head=detr")
    module.streaming = True
    assert not module.model.can_stream
    s = module.model.history_stride
    outs = run(module, [[window(k, 2, s)] for k in range(3)])
    assert outs[-1].stream is None and module.stream_memory.streamed == 0
    with torch.no_grad():
        torch.testing.assert_close(outs[-1].det_boxes, module.model(collate_samples([window(2, 2, s)])).det_boxes)
        with pytest.raises(ValueError, match="cannot stream"):
            module.model(collate_samples([window(2, 2, s)]), stream=BEVStream(torch.zeros(1, 32, 16, 16)))


def test_scene_sampler_gives_whole_scenes_in_time_order_balanced() -> None:
    """One process: every scene in order of first appearance, each by timestamp. Two ranks: whole scenes,
    the larger scenes spread over the ranks, the split covered once."""
    scenes = ["a"] * 5 + ["b"] * 2 + ["c"] * 4 + ["d"] * 3
    stamps = [4, 0, 2, 1, 3, 1, 0, 3, 2, 1, 0, 0, 2, 1]
    alone = list(SceneSampler(scenes, stamps, num_replicas=1, rank=0))
    assert alone == [1, 3, 2, 4, 0, 6, 5, 10, 9, 8, 7, 11, 13, 12]
    ranks = [list(SceneSampler(scenes, stamps, num_replicas=2, rank=r)) for r in range(2)]
    assert sorted(ranks[0] + ranks[1]) == list(range(14))
    assert [{scenes[i] for i in r} for r in ranks] == [{"a", "b"}, {"c", "d"}]  # 5 + 2 and 4 + 3 samples
    with pytest.raises(ValueError, match="rank 2"):
        SceneSampler(scenes, stamps, num_replicas=2, rank=2)


def test_scene_sampler_cuts_scenes_when_ranks_outnumber_them() -> None:
    """One scene of 5 frames on 2 ranks: each rank gets a time-contiguous half (no rank is left without
    samples, which would leave the others waiting at the epoch's end)."""
    stamps = [3, 0, 4, 1, 2]
    ranks = [list(SceneSampler(["a"] * 5, stamps, num_replicas=2, rank=r)) for r in range(2)]
    assert [[stamps[i] for i in r] for r in ranks] == [[2, 3, 4], [0, 1]]


def test_hooks_on_the_bev_encoder_see_the_window_and_the_streamed_frame() -> None:
    """The model calls its BEV encoder as a module on both paths (``step=True`` for the window, ``prev_bev`` /
    ``cur_from_prev`` for a streamed frame), so forward hooks on it (the memory tracker's stages, profilers)
    fire on each, with the current frame's features only when streaming."""
    module = build("data.num_history_frames=2")
    seen: list[int] = []
    module.model.bev_encoder.register_forward_hook(lambda mod, args, out: seen.append(int(args[0][0].shape[1])))
    with torch.no_grad():
        first = module.model(collate_samples([window(0, 2, 1)]))
        module.model(collate_samples([window(1, 2, 1)]), stream=first.stream)
    assert seen == [2, 1]
