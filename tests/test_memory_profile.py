"""pipkit.profiling.MemoryTracker: live storage bytes counted once per storage and freed with it, peaks by
stage and by kind, the same figures under FakeTensorMode as with real tensors (a model step and a
BEVFormer step whose rebatching reads real geometry), and the CUDA autocast policy on the CPU."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch._subclasses.fake_tensor import FakeTensorMode

from pipkit.geometry import rig_img_from_ego
from pipkit.models.bev import BEVFormerEncoder
from pipkit.profiling import MemoryReport, MemoryTracker, cuda_autocast_policy, fake_copy

pytestmark = pytest.mark.usefixtures("one_thread")


def test_views_count_once_and_storages_free_when_the_last_holder_dies() -> None:
    """A view shares its base's bytes; the bytes leave the live count when the last tensor goes; the peak stays."""
    tracker = MemoryTracker()
    with tracker:
        x = torch.empty(1000)  # 4000 B
        y = x.view(10, 100)
        z = x[::2]
        assert tracker.live_bytes == 4000
        del x, z
        assert tracker.live_bytes == 4000  # y still holds the storage
        w = y + 1
        assert tracker.live_bytes == 8000
        del y, w
    assert tracker.live_bytes == 0 and tracker.peak_bytes == 8000


def test_stages_kinds_and_grads() -> None:
    """Module hooks name stages; a nested stage's peak counts in the outer one; gradients are tagged
    ``grad`` as autograd accumulates them; what is tracked before the run keeps its kind."""
    model = nn.Sequential(nn.Linear(64, 256), nn.ReLU(), nn.Linear(256, 8))
    tracker = MemoryTracker()
    tracker.track(model.parameters(), "param")
    tracker.track_grads(model.parameters())
    param_bytes = sum(p.numel() * 4 for p in model.parameters())
    x = torch.randn(32, 64)
    with tracker, tracker.stage_modules({"first": model[0], "last": model[2]}):
        with tracker.stage("forward"):
            loss = model(x).square().sum()
        with tracker.stage("backward"):
            loss.backward()
    report = tracker.report()
    stages = {s.stage: s for s in report.stages}
    assert [name for name in stages if name != "other"] == ["forward", "first", "last", "backward"]
    assert stages["first"].allocated_bytes == 32 * 256 * 4  # the Linear's output; ReLU's is in "forward"
    assert stages["forward"].peak_bytes >= stages["first"].peak_bytes
    assert tracker.bytes_of("param") == param_bytes
    assert tracker.bytes_of("grad") == param_bytes
    assert report.peak_bytes == max(s.peak_bytes for s in report.stages)
    with pytest.raises(ValueError, match="kind"):
        tracker.track([x], "weights")


def _live_figures(report: MemoryReport) -> dict:
    """Everything but ``allocated_bytes``: a real CPU kernel that calls other operators inside (an
    index_select backward's ``new_zeros``) shows those temporaries, the fake (meta) kernel does not."""
    figures = report.as_dict()
    for stage in figures["stages"]:
        stage.pop("allocated_bytes")
    return figures


def _step(model: nn.Module, x: torch.Tensor, tracker: MemoryTracker) -> MemoryReport:
    """One training step; the report while the model and its optimizer still live."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, foreach=False)
    tracker.track(model.parameters(), "param")
    tracker.track_grads(model.parameters())
    with tracker, tracker.stage_modules({"conv": model[0], "head": model[3]}):
        with tracker.stage("forward"):
            loss = model(x).square().mean()
        with tracker.stage("backward"):
            loss.backward()
        del loss
        with tracker.stage("optimizer"):
            optimizer.step()
            tracker.tag([t for s in optimizer.state.values() for t in s.values()], "optimizer")
            optimizer.zero_grad(set_to_none=True)
    return tracker.report()


def test_fake_tensors_give_the_real_figures_exactly() -> None:
    """A conv + BatchNorm + linear training step with AdamW: every figure of the report is the same with
    fake parameters and inputs under FakeTensorMode as with real ones."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 16, 3), nn.BatchNorm2d(16), nn.Flatten(), nn.Linear(16 * 30 * 30, 10))
    x = torch.randn(4, 3, 32, 32)
    real = _step(copy.deepcopy(model), x, MemoryTracker())
    mode = FakeTensorMode(allow_non_fake_inputs=True)
    fake_model = fake_copy(copy.deepcopy(model), mode)
    with mode:
        fake = _step(fake_model, mode.from_tensor(x), MemoryTracker(True))
    assert real == fake  # here even the allocations agree
    assert real.peak_bytes > 0 and real.live_bytes["optimizer"] > 0


def test_bevformer_step_under_fake_tensors_matches_the_real_one() -> None:
    """The encoder's rebatching reads how many cells each camera sees (``.item()``): computed from the real
    camera geometry under FakeTensorMode (``real_without_fake_inputs``), the report equals the real run's."""
    image_hw = (64, 112)

    def build() -> BEVFormerEncoder:
        torch.manual_seed(0)
        return BEVFormerEncoder(embed_dims=32, bev_shape=(10, 14), bev_range_m=(-24.0, 24.0, -32.0, 32.0),
                                num_layers=2, num_heads=4, num_levels=1, dropout=0.0, history_grad=False)

    feats = torch.randn(1, 2, 6, 32, math.ceil(image_hw[0] / 16), math.ceil(image_hw[1] / 16))
    img_from_ego = torch.from_numpy(rig_img_from_ego(image_hw)).expand(1, 2, 6, 4, 4).clone()
    ego_from_past = torch.eye(4).expand(1, 2, 4, 4).clone()

    def run(enc: BEVFormerEncoder, f: torch.Tensor, tracker: MemoryTracker) -> MemoryReport:
        tracker.track(enc.parameters(), "param")
        tracker.track_grads(enc.parameters())
        tracker.track([f], "activation")
        with tracker:
            enc([f], img_from_ego, ego_from_past, image_hw).sum().backward()
        return tracker.report()

    real = run(build(), feats.clone().requires_grad_(), MemoryTracker())
    mode = FakeTensorMode(allow_non_fake_inputs=True)
    fake_enc = fake_copy(build(), mode)
    with mode:
        fake = run(fake_enc, mode.from_tensor(feats).requires_grad_(), MemoryTracker(True))
    assert _live_figures(real) == _live_figures(fake)
    assert real.live_bytes["grad"] == real.live_bytes["param"] > 0


def test_cuda_autocast_policy_casts_as_cuda_does_and_only_inside() -> None:
    """Under CPU fp16 autocast with the policy, layer norm and softmax give fp32 (CUDA's fp32 list) and
    grid_sample keeps fp16 inputs in fp16 (promote); outside it the CPU policy is back."""
    x = torch.randn(4, 8)
    lin, norm = nn.Linear(8, 8), nn.LayerNorm(8)
    values, grid = torch.randn(1, 2, 5, 5).half(), (torch.rand(1, 3, 3, 2) * 2 - 1).half()
    with torch.autocast("cpu", dtype=torch.float16), cuda_autocast_policy():
        y = lin(x)
        assert y.dtype == torch.float16
        assert norm(y).dtype == torch.float32 and y.softmax(-1).dtype == torch.float32
        assert F.grid_sample(values, grid, align_corners=False).dtype == torch.float16
    with torch.autocast("cpu", dtype=torch.float16):
        assert norm(lin(x)).dtype == torch.float16
        assert F.grid_sample(values, grid, align_corners=False).dtype == torch.float32


@pytest.mark.slow
def test_paper_step_under_fake_tensors_matches_the_real_one_and_checkpointing_lowers_it() -> None:
    """bench/bench_memory.py's measurement of the whole paper_r50 training step (two steps, AdamW, clipping)
    at a tiny size: the fake run's live and peak figures by stage equal the real run's; with the
    checkpointing options the peak is lower, with parameters, gradients and AdamW states unchanged."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "bench_memory.py"
    spec = importlib.util.spec_from_file_location("bench_memory_under_test", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    tiny = [*bench.PAPER, "data.image_size=[96,160]", "data.num_history_frames=2", "model.bev_encoder.bev_shape=[20,20]",
            "model.det_head.num_layers=2", "model.map_head.num_layers=2", "model.bev_encoder.num_layers=2"]

    def figures(report: dict) -> dict:
        for stage in report["stages"]:
            stage.pop("allocated_bytes")
        return report

    fake = bench.measure(tiny, mixed=False)
    assert figures(bench.measure(tiny, mixed=False, fake=False)) == figures(dict(fake))
    ckpt = bench.measure([*tiny, *bench.OPTIONS["checkpointing"]], mixed=False)
    assert ckpt["peak_bytes"] < fake["peak_bytes"]
    assert {k: ckpt[k] for k in ("param_bytes", "grad_bytes", "optimizer_bytes")} == {
        k: fake[k] for k in ("param_bytes", "grad_bytes", "optimizer_bytes")}
