"""The memory options (issue 42): activation checkpointing of the BEVFormer encoder layers and of the
det / map decoder layers, and chunked deformable sampling in BEVFormer's spatial cross-attention.
Each gives the same outputs and gradients as without it, and a lower activation peak (counted by the
deterministic :class:`pipkit.profiling.MemoryTracker`); bad values are one-line errors."""

from __future__ import annotations

import math

import pytest
import torch

from pipkit.errors import ConfigError
from pipkit.geometry import rig_img_from_ego
from pipkit.models.bev import BEVFormerEncoder
from pipkit.models.heads import DETRDetHead, MapTRHead
from pipkit.models.heads.map_decoupled import MapTRDecoupledHead
from pipkit.models.heads.map_instance import InstanceMapHead
from pipkit.models.ops.deform_attn import multi_scale_deformable_attention
from pipkit.models.ops.deform_attn_chunked import chunked_deformable_attention
from pipkit.profiling import MemoryTracker

pytestmark = pytest.mark.usefixtures("one_thread")

BEV_RANGE = (-32.0, 32.0, -16.0, 16.0)
MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)
C = 32
IMAGE_HW = (64, 112)


def encoder(**kw) -> BEVFormerEncoder:
    return BEVFormerEncoder(embed_dims=C, bev_shape=(10, 14), bev_range_m=(-24.0, 24.0, -32.0, 32.0), num_layers=2,
                            num_heads=4, num_levels=1, dropout=0.1, history_grad=False, **kw)


def encoder_inputs(t_h: int = 2) -> tuple:
    gen = torch.Generator().manual_seed(0)
    feats = [torch.randn(1, t_h, 6, C, math.ceil(IMAGE_HW[0] / 16), math.ceil(IMAGE_HW[1] / 16), generator=gen,
                         requires_grad=True)]
    img_from_ego = torch.from_numpy(rig_img_from_ego(IMAGE_HW)).expand(1, t_h, 6, 4, 4).clone()
    return feats, img_from_ego, torch.eye(4).expand(1, t_h, 4, 4).clone(), IMAGE_HW


HEADS = {
    "detr": lambda **kw: DETRDetHead(embed_dims=C, num_queries=100, num_layers=4, num_heads=4, num_points=2,
                                     bev_range_m=BEV_RANGE, dropout=0.1, **kw),
    "maptr": lambda **kw: MapTRHead(embed_dims=C, num_instances=10, num_points=10, num_layers=4, num_heads=4,
                                    num_cross_points=2, bev_range_m=BEV_RANGE, map_range_m=MAP_RANGE, dropout=0.1, **kw),
    "maptr_decoupled": lambda **kw: MapTRDecoupledHead(
        embed_dims=C, num_instances=10, num_points=10, num_layers=4, num_heads=4, num_cross_points=2,
        bev_range_m=BEV_RANGE, map_range_m=MAP_RANGE, dropout=0.1, **kw),
    "instance": lambda **kw: InstanceMapHead(embed_dims=C, num_instances=10, num_points=10, num_layers=4, num_heads=4,
                                             num_cross_points=2, bev_range_m=BEV_RANGE, map_range_m=MAP_RANGE,
                                             dropout=0.1, **kw),
}


def _scalar(out) -> torch.Tensor:
    if isinstance(out, dict):
        return sum((v.float() * (i + 1)).sin().sum() for i, v in enumerate(out.values()) if v.requires_grad)
    return (out * torch.linspace(0.5, 1.5, out.numel()).view(out.shape)).sin().sum()


def run(build, kwargs: dict, inputs: tuple) -> tuple[object, dict, torch.Tensor | None, int]:
    """Train-mode forward + backward of a module built with ``kwargs`` (same seed, same dropout draws):
    its output, its parameters' gradients, the first input's gradient and the activation peak (bytes)."""
    torch.manual_seed(0)
    module = build(**kwargs).train()
    tracker = MemoryTracker()
    tracker.track(module.parameters(), "param")
    tracker.track([t for t in inputs if isinstance(t, torch.Tensor)], "activation")
    first = inputs[0][0] if isinstance(inputs[0], list) else inputs[0]
    first.grad = None
    with tracker:
        torch.manual_seed(1)
        out = module(*inputs)
        _scalar(out).backward()
    grads = {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
    return out, grads, first.grad.clone(), tracker.activation_peak_bytes


def assert_same(a: tuple, b: tuple) -> None:
    out_a, out_b = a[0], b[0]
    if isinstance(out_a, dict):
        assert out_a.keys() == out_b.keys()
        for k in out_a:
            torch.testing.assert_close(out_a[k], out_b[k], rtol=1e-6, atol=1e-6, msg=k)
    else:
        torch.testing.assert_close(out_a, out_b, rtol=1e-6, atol=1e-6)
    assert a[1].keys() == b[1].keys() and a[1]
    for name in a[1]:
        torch.testing.assert_close(a[1][name], b[1][name], rtol=1e-5, atol=1e-6, msg=name)
    torch.testing.assert_close(a[2], b[2], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("options", [{"activation_checkpointing": True}, {"sampling_chunk_queries": 16},
                                     {"activation_checkpointing": True, "sampling_chunk_queries": 16}])
def test_bevformer_options_keep_outputs_and_gradients_and_lower_the_activation_peak(options: dict) -> None:
    """Encoder layers checkpointed and/or SCA sampled 16 queries at a time: same BEV, same gradients of
    every parameter and of the current frame's features (dropout on), a lower activation peak."""
    inputs = encoder_inputs()
    base = run(encoder, {}, inputs)
    opt = run(encoder, options, inputs)
    assert_same(base, opt)
    assert opt[3] < base[3]


@pytest.mark.parametrize("name", list(HEADS))
def test_head_checkpointing_keeps_outputs_and_gradients_and_lowers_the_activation_peak(name: str) -> None:
    """Each head's decoder layers checkpointed: same predictions, same gradients of every parameter and
    of the BEV (dropout on), a lower activation peak."""
    bev = torch.randn(1, C, 16, 8, generator=torch.Generator().manual_seed(0), requires_grad=True)
    base = run(HEADS[name], {}, (bev,))
    opt = run(HEADS[name], {"activation_checkpointing": True}, (bev,))
    assert_same(base, opt)
    assert opt[3] < base[3]


def test_checkpointing_is_off_without_gradients() -> None:
    """Under no_grad the checkpointed encoder runs its layers plainly: same BEV, no checkpoint frames."""
    inputs = encoder_inputs()
    torch.manual_seed(0)
    plain = encoder().eval()
    torch.manual_seed(0)
    ckpt = encoder(activation_checkpointing=True, sampling_chunk_queries=8).eval()
    with torch.no_grad():
        torch.testing.assert_close(plain(*inputs), ckpt(*inputs), rtol=0, atol=0)


def test_chunked_sampling_equals_the_reference_and_keeps_less() -> None:
    """Chunks of 7 of 50 queries (the last one short): the reference op's result and gradients, and a
    lower activation peak; None or a chunk >= Q is the reference op itself."""
    gen = torch.Generator().manual_seed(0)
    values = [torch.randn(2, 4, 8, 9, 11, generator=gen, requires_grad=True),
              torch.randn(2, 4, 8, 5, 6, generator=gen, requires_grad=True)]
    loc = torch.rand(2, 50, 4, 2, 3, 2, generator=gen).requires_grad_()
    weights = torch.rand(2, 50, 4, 2, 3, generator=gen).requires_grad_()

    def run_op(chunk):
        for t in (*values, loc, weights):
            t.grad = None
        tracker = MemoryTracker()
        tracker.track([*values, loc, weights], "param")
        with tracker:
            out = chunked_deformable_attention(values, loc, weights, chunk)
            (out * torch.linspace(-1, 1, out.numel()).view(out.shape)).sum().backward()
        return out.detach(), [t.grad.clone() for t in (*values, loc, weights)], tracker.activation_peak_bytes

    ref_out, ref_grads, ref_peak = run_op(None)
    out, grads, peak = run_op(7)
    torch.testing.assert_close(out, ref_out, rtol=1e-6, atol=1e-6)
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-6)
    assert peak < ref_peak
    torch.testing.assert_close(chunked_deformable_attention(values, loc, weights, 50),
                               multi_scale_deformable_attention(values, loc, weights), rtol=0, atol=0)


@pytest.mark.parametrize(("build", "kwargs", "error", "match"), [
    (encoder, {"activation_checkpointing": "yes"}, ConfigError, "activation_checkpointing"),
    (encoder, {"sampling_chunk_queries": 0}, ConfigError, "sampling_chunk_queries"),
    (encoder, {"sampling_chunk_queries": 2.5}, ConfigError, "sampling_chunk_queries"),
    (HEADS["detr"], {"activation_checkpointing": 1}, ValueError, "activation_checkpointing"),
    (HEADS["maptr"], {"activation_checkpointing": None}, ValueError, "activation_checkpointing"),
    (HEADS["instance"], {"activation_checkpointing": "true"}, ValueError, "activation_checkpointing"),
])
def test_bad_option_values_are_refused_naming_the_option(build, kwargs, error, match) -> None:
    """A non-bool checkpointing flag or a non-positive-integer chunk size fails in the constructor."""
    with pytest.raises(error, match=match):
        build(**kwargs)


def test_the_paper_config_composes_with_the_options() -> None:
    """The conf keys exist with their defaults off, and the overrides the docs give build the parts."""
    from omegaconf import OmegaConf

    from pipkit import registry
    from pipkit.config import compose

    cfg = compose("train", ["experiment=paper_r50", "model.bev_encoder.activation_checkpointing=true",
                            "model.bev_encoder.sampling_chunk_queries=4096", "model.det_head.activation_checkpointing=true",
                            "model.map_head.activation_checkpointing=true"])
    base = compose("train", ["experiment=paper_r50"])
    assert base.model.bev_encoder.activation_checkpointing is False and base.model.bev_encoder.sampling_chunk_queries is None
    assert base.model.det_head.activation_checkpointing is False and base.model.map_head.activation_checkpointing is False
    enc_cfg = OmegaConf.to_container(cfg.model.bev_encoder, resolve=True)
    enc_cfg.update(bev_shape=[8, 8], num_layers=1)
    enc = registry.build("bev_encoder", enc_cfg)
    assert enc.activation_checkpointing and enc.layers[0].sca.sampling_chunk_queries == 4096
