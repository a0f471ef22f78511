"""The fused Triton deformable attention (pipkit.models.ops.msda_triton) against the grid_sample reference.

No GPU here: the ``test_interpreted_*`` cases run the kernels under Triton's interpreter on CPU tensors.
Triton reads ``TRITON_INTERPRET=1`` when it decorates functions, its own library at its import, so the
variable must be there when the process starts: ``test_the_interpreted_cases_pass_in_a_subprocess`` runs
them in a pytest subprocess that has it (and needs every one of them to pass, none skipped), and in any
process without it they skip saying so. The rest of the suite never sees the variable. A separate check
compiles the kernels for sm_80 / sm_90 with Triton's bundled ptxas, which needs no GPU either. What only a
GPU can tell (speed, the compiled kernels' numbers, atomics under contention) is not checked here.

Tolerances: the kernels compute in float32 whatever the input dtype, the reference here runs in float64,
so float32 inputs agree to ~1e-6 relative (atol / rtol 1e-5 below); fp16 / bf16 outputs are rounded
once to their dtype (rtol 2e-3 for fp16, 1.6e-2 for bf16, a few units of the last place).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import torch

pytest.importorskip("triton", reason="Triton is not installed: the fused deformable attention cannot be tested")
pytest.importorskip("triton.runtime.interpreter", reason="this Triton has no interpreter to run kernels on the CPU")

from pipkit.errors import ConfigError  # noqa: E402
from pipkit.models.ops import deform_attn, msda_triton  # noqa: E402
from pipkit.models.ops.deform_attn import (  # noqa: E402
    deform_attn_impl,
    get_deform_attn_impl,
    multi_scale_deformable_attention,
    multi_scale_deformable_attention_reference,
    set_deform_attn_impl,
)
from pipkit.models.ops.msda_triton import multi_scale_deformable_attention_fused  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")

FUSED_OP = "pipkit_msda_forward"  # in the grad_fn's name of an output the fused op made
INTERPRETED = "test_interpreted_"  # the prefix of the cases that need the interpreter


@pytest.fixture
def interpreter() -> None:
    """Skip unless this process runs Triton kernels in the interpreter (TRITON_INTERPRET=1 at its start)."""
    if not msda_triton.interpreted():
        pytest.skip("needs TRITON_INTERPRET=1 from the process start; test_the_interpreted_cases_pass_in_a_subprocess "
                    "runs it so")


def make_inputs(
    shapes: list[tuple[int, int]], n: int = 2, q: int = 5, m: int = 2, d: int = 3, p: int = 3, seed: int = 0,
    low: float = -0.2, high: float = 1.2, dtype: torch.dtype = torch.float32,
) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """Random values per level ``(N, M, D, H, W)``, locations ``(N, Q, M, L, P, 2)`` uniform in [low, high]
    (partly outside [0, 1]), softmax weights ``(N, Q, M, L, P)``; leaves that require grad."""
    gen = torch.Generator().manual_seed(seed)
    values = [torch.randn(n, m, d, h, w, generator=gen).to(dtype).requires_grad_() for h, w in shapes]
    loc = (low + (high - low) * torch.rand(n, q, m, len(shapes), p, 2, generator=gen)).to(dtype).requires_grad_()
    logits = torch.randn(n, q, m, len(shapes) * p, generator=gen)
    weights = logits.softmax(-1).view(n, q, m, len(shapes), p).to(dtype).requires_grad_()
    return values, loc, weights


def outputs_and_grads(fn, values, loc, weights, grad_out):
    """``fn``'s output and the gradients of ``(output * grad_out).sum()`` wrt each level, the locations, the weights."""
    out = fn(values, loc, weights)
    grads = torch.autograd.grad(out, [*values, loc, weights], grad_out)
    return out, grads


def reference64(values, loc, weights, grad_out):
    """The reference's output and gradients in float64 on the same (possibly rounded) inputs."""
    v64 = [v.detach().double().requires_grad_() for v in values]
    loc64 = loc.detach().double().requires_grad_()
    w64 = weights.detach().double().requires_grad_()
    return outputs_and_grads(multi_scale_deformable_attention_reference, v64, loc64, w64, grad_out.double())


def assert_matches_reference(values, loc, weights, rtol: float, atol: float) -> None:
    """Fused output and the three gradients equal the float64 reference's within (rtol, atol) of their scale."""
    gen = torch.Generator().manual_seed(7)
    n, q, m = loc.shape[:3]
    grad_out = torch.randn(n, q, m * values[0].shape[2], generator=gen).to(values[0].dtype)
    out, grads = outputs_and_grads(multi_scale_deformable_attention_fused, values, loc, weights, grad_out)
    assert FUSED_OP in out.grad_fn.name()
    ref_out, ref_grads = reference64(values, loc, weights, grad_out)
    assert out.dtype == values[0].dtype
    names = ["output"] + [f"grad of level {i}" for i in range(len(values))] + ["grad of locations", "grad of weights"]
    leaves = [None, *values, loc, weights]
    for name, got, want, leaf in zip(names, [out, *grads], [ref_out, *ref_grads], leaves, strict=True):
        if leaf is not None:
            assert got.dtype == leaf.dtype and got.shape == leaf.shape, name
        assert want.abs().max() > 0, f"{name}: the reference is all zeros, the case checks nothing"
        scale = want.abs().max().item()
        torch.testing.assert_close(got.double(), want.detach(), rtol=rtol, atol=atol * scale, msg=name)


def test_interpreted_three_levels_heads_and_points_match_the_reference_values_and_gradients(interpreter: None) -> None:
    """Batch 2, 5 queries, 2 heads of 3 channels, 3 points on levels 5 x 7, 2 x 3 and 3 x 1 (none square),
    locations in [-0.2, 1.2]: the output and the gradients of every level, the locations and the weights."""
    values, loc, weights = make_inputs([(5, 7), (2, 3), (3, 1)])
    assert_matches_reference(values, loc, weights, rtol=1e-5, atol=1e-5)


def test_interpreted_points_outside_and_across_the_border(interpreter: None) -> None:
    """On a 3 x 4 level: points far outside give zero output and zero location / weight gradients; points
    within half a cell of the border (one or two of their four corners inside) match the reference, and
    their location gradient is not zero (the zero padding pulls them)."""
    xy = torch.tensor([
        [-0.6, 0.5], [1.7, 0.5], [0.5, -0.4], [0.5, 1.9],  # far outside: every corner out
        [-0.1, 0.5], [1.05, 0.37], [0.31, -0.12], [0.62, 1.1],  # outside [0, 1] by less than half a cell: two in
        [-0.08, -0.1], [1.1, 1.12],  # beyond a corner of the image: one corner in
        [0.03, 0.47], [0.41, 0.58],  # inside, next to the left edge and in the middle
    ])
    q = xy.shape[0]
    gen = torch.Generator().manual_seed(3)
    values = [torch.randn(1, 1, 2, 3, 4, generator=gen).requires_grad_()]
    loc = xy.view(1, q, 1, 1, 1, 2).clone().requires_grad_()
    weights = torch.rand(1, q, 1, 1, 1, generator=gen).add(0.5).requires_grad_()
    assert_matches_reference(values, loc, weights, rtol=1e-5, atol=1e-5)
    out = multi_scale_deformable_attention_fused(values, loc, weights)
    grad_loc, grad_w = torch.autograd.grad(out.sum(), [loc, weights])
    assert (out[0, :4] == 0).all() and (grad_loc[0, :4] == 0).all() and (grad_w[0, :4] == 0).all()
    assert (out[0, 4:].abs().sum(-1) > 0).all() and (grad_loc[0, 4:10].abs().sum(-1) > 0).all()


@pytest.mark.parametrize(
    ("dtype", "rest_dtype", "rtol"),
    [(torch.float16, None, 2e-3), (torch.bfloat16, None, 1.6e-2), (torch.float16, torch.float32, 2e-3)],
    ids=["fp16", "bf16", "fp16-values-fp32-rest"],
)
def test_interpreted_half_precision_inputs_match_the_float64_reference(
    interpreter: None, dtype: torch.dtype, rest_dtype: torch.dtype | None, rtol: float
) -> None:
    """fp16 / bf16 values, locations and weights on two levels (or fp16 values with float32 locations and
    weights, as autocast hands them over): output in the values' dtype, each gradient in its input's, equal
    to the float64 reference on the same rounded inputs within one rounding of the result."""
    values, loc, weights = make_inputs([(4, 6), (3, 2)], n=1, q=4, p=2, seed=1, dtype=dtype)
    if rest_dtype is not None:
        loc = loc.detach().to(rest_dtype).requires_grad_()
        weights = weights.detach().to(rest_dtype).requires_grad_()
    assert_matches_reference(values, loc, weights, rtol=rtol, atol=rtol)


@pytest.mark.parametrize(("dtype", "big"), [(torch.float16, 2048.0), (torch.bfloat16, 256.0)], ids=["fp16", "bf16"])
def test_interpreted_half_precision_inputs_accumulate_in_float32(
    interpreter: None, dtype: torch.dtype, big: float
) -> None:
    """One cell of value 1, nine points on its centre with weights [big, 1 x 8]: the exact sum big + 8 is
    representable in the dtype, but adding 1 to ``big`` in the dtype rounds back to ``big`` (its spacing
    there is 2), so a half-precision accumulator would give ``big``. The output and the value's gradient
    (the same sum, through the backward's atomic adds) must be big + 8."""
    values = [torch.ones(1, 1, 1, 1, 1, dtype=dtype, requires_grad=True)]
    loc = torch.full((1, 1, 1, 1, 9, 2), 0.5, dtype=dtype, requires_grad=True)
    weights = torch.tensor([big] + [1.0] * 8, dtype=dtype).view(1, 1, 1, 1, 9).requires_grad_()
    assert torch.tensor(big, dtype=dtype) + torch.tensor(1.0, dtype=dtype) == big  # the trap is real
    out = multi_scale_deformable_attention_fused(values, loc, weights)
    (grad_value,) = torch.autograd.grad(out.sum(), values)
    assert out.dtype == dtype and out.item() == big + 8
    assert grad_value.dtype == dtype and grad_value.item() == big + 8


def test_interpreted_the_dispatcher_takes_the_reference_on_cpu_unless_fused_is_forced(interpreter: None) -> None:
    """``auto`` (the default) on CPU tensors runs the reference; ``fused`` runs the Triton op (here under the
    interpreter) and gives the reference's output; ``reference`` runs the reference; each block restores
    the previous setting."""
    values, loc, weights = make_inputs([(3, 4)], n=1, q=3, p=2)
    with deform_attn_impl("auto"):
        auto = multi_scale_deformable_attention(values, loc, weights)
        with deform_attn_impl("fused"):
            fused = multi_scale_deformable_attention(values, loc, weights)
            with deform_attn_impl("reference"):
                forced_ref = multi_scale_deformable_attention(values, loc, weights)
            assert get_deform_attn_impl() == "fused"
        assert get_deform_attn_impl() == "auto"
    assert FUSED_OP not in auto.grad_fn.name() and FUSED_OP not in forced_ref.grad_fn.name()
    assert FUSED_OP in fused.grad_fn.name()
    torch.testing.assert_close(fused, auto, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(forced_ref, auto, rtol=0, atol=0)


def test_auto_takes_the_fused_op_for_cuda_tensors_where_triton_is_installed(monkeypatch: pytest.MonkeyPatch) -> None:
    """The ``auto`` rule on stand-ins for a CUDA and a CPU tensor (no GPU here): fused for CUDA when Triton is
    installed, the reference otherwise; ``fused`` without Triton is refused in one line."""
    from types import SimpleNamespace

    cuda, cpu = SimpleNamespace(is_cuda=True), SimpleNamespace(is_cuda=False)
    with deform_attn_impl("auto"):
        assert deform_attn.uses_fused(cuda) and not deform_attn.uses_fused(cpu)
        monkeypatch.setattr(deform_attn, "TRITON_INSTALLED", False)
        assert not deform_attn.uses_fused(cuda)
        with pytest.raises(ValueError, match=r"^deform_attn_impl=fused needs Triton, which is not installed here"):
            set_deform_attn_impl("fused")
    with deform_attn_impl("reference"):
        assert not deform_attn.uses_fused(cuda)


def test_a_bad_setting_is_one_line_naming_the_option() -> None:
    """A value outside auto / reference / fused is one line naming the option; the setting stays as it was."""
    before = get_deform_attn_impl()
    with pytest.raises(ValueError, match=r"^deform_attn_impl must be one of auto, reference, fused, got 'cuda'$"):
        set_deform_attn_impl("cuda")
    assert get_deform_attn_impl() == before


def test_the_setting_starts_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """``$PIPKIT_DEFORM_ATTN_IMPL`` is the setting's start (unset or empty: auto); a bad value is a ConfigError
    naming the variable at the first use, not at import."""
    monkeypatch.setenv(deform_attn.IMPL_ENV, "reference")
    assert deform_attn.impl_from_environment() == "reference"
    monkeypatch.setenv(deform_attn.IMPL_ENV, "")
    assert deform_attn.impl_from_environment() == "auto"
    monkeypatch.delenv(deform_attn.IMPL_ENV)
    assert deform_attn.impl_from_environment() == "auto"
    monkeypatch.setitem(deform_attn._setting, "impl", "triton")  # as read from PIPKIT_DEFORM_ATTN_IMPL=triton
    monkeypatch.setitem(deform_attn._setting, "checked", False)
    message = r"^PIPKIT_DEFORM_ATTN_IMPL must be one of auto, reference, fused, got 'triton'$"
    with pytest.raises(ConfigError, match=message):
        multi_scale_deformable_attention(*make_inputs([(2, 2)], n=1, q=1, p=1))


def test_fused_on_cpu_without_the_interpreter_says_what_it_needs() -> None:
    """Forcing the fused op on CPU tensors in a process without the interpreter fails with one line naming
    the way out."""
    if msda_triton.interpreted():
        pytest.skip("this process runs the interpreter, which does run CPU tensors")
    values, loc, weights = make_inputs([(2, 2)], n=1, q=1, p=1)
    with deform_attn_impl("fused"), pytest.raises(RuntimeError, match="CUDA tensors .*PIPKIT_DEFORM_ATTN_IMPL=auto or reference"):
        multi_scale_deformable_attention(values, loc, weights)


def test_interpreted_torch_compile_sees_one_op_forward_and_backward(interpreter: None) -> None:
    """``torch.compile(fullgraph=True)`` of a loss over the dispatcher with ``fused``: the forward graph holds
    one ``pipkit::msda_forward`` and no grid_sample, the backward graph one ``pipkit::msda_backward``, the
    compiled loss and gradients equal eager ones; switching to ``reference`` recompiles to grid_sample."""
    from functorch.compile import make_boxed_func
    from torch._dynamo.backends.common import aot_autograd

    graphs: list[torch.fx.GraphModule] = []

    def record(gm: torch.fx.GraphModule, _inputs: list) -> object:
        graphs.append(gm)
        return make_boxed_func(gm.forward)

    def loss(values: list[torch.Tensor], loc: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        return multi_scale_deformable_attention(values, loc, weights).square().sum()

    def ops(gm: torch.fx.GraphModule) -> list[str]:
        return [str(node.target) for node in gm.graph.nodes if node.op == "call_function"]

    torch._dynamo.reset()
    compiled = torch.compile(loss, backend=aot_autograd(fw_compiler=record, bw_compiler=record), fullgraph=True)
    values, loc, weights = make_inputs([(3, 4), (2, 2)], n=1, q=4, p=2)
    with deform_attn_impl("fused"):
        got = compiled(values, loc, weights)
        got_grads = torch.autograd.grad(got, [*values, loc, weights])
        want = loss(values, loc, weights)
        want_grads = torch.autograd.grad(want, [*values, loc, weights])
    assert len(graphs) == 2, "one forward and one backward graph"
    forward, backward = (ops(g) for g in graphs)
    assert forward.count("pipkit.msda_forward.default") == 1 and not any("grid_sampler" in op for op in forward)
    assert backward.count("pipkit.msda_backward.default") == 1 and not any("grid_sampler" in op for op in backward)
    torch.testing.assert_close(got, want)
    for g, w in zip(got_grads, want_grads, strict=True):
        torch.testing.assert_close(g, w)
    with deform_attn_impl("reference"):
        compiled(values, loc, weights)
    assert any("grid_sampler" in op for op in ops(graphs[2])) and "pipkit.msda_forward.default" not in ops(graphs[2])
    torch._dynamo.reset()


def compile_for_gpu(capability: int, dtype: str, monkeypatch: pytest.MonkeyPatch, cache: Path) -> list[int]:
    """Both kernels compiled to cubin for sm_<capability> with ``dtype`` tensors; their cubin sizes (bytes).
    Triton's cache goes to ``cache`` (a fresh one: nothing is taken from an earlier compile).

    Skips (with the reason) where Triton's NVIDIA backend or its bundled ptxas is missing; a kernel that
    does not compile fails."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    if "nvidia" not in getattr(triton.backends, "backends", {}):
        pytest.skip("Triton's NVIDIA backend is not installed: the kernels cannot be compiled for a GPU here")
    if msda_triton.interpreted():
        pytest.skip("this process runs the interpreter: its kernels are not compilable")
    monkeypatch.setenv("TRITON_CACHE_DIR", str(cache))
    sizes = []
    kernels = {"forward": msda_triton._msda_forward_kernel, "backward": msda_triton._msda_backward_kernel}
    for name, kernel in kernels.items():
        signature = {}
        for arg in kernel.arg_names:
            if arg.startswith("BLOCK_"):
                signature[arg] = "constexpr"
            elif arg.endswith("_ptr"):
                signature[arg] = {"shapes_ptr": "*i32", "grad_value_ptr": "*fp32"}.get(arg, f"*{dtype}")
            else:
                signature[arg] = "i32"
        source = ASTSource(kernel, signature, constexprs={"BLOCK_Q": 64, "BLOCK_D": 32})
        compiled = triton.compile(source, target=GPUTarget("cuda", capability, 32))
        assert len(compiled.asm["cubin"]) > 0, name
        sizes.append(len(compiled.asm["cubin"]))
    return sizes


def test_the_kernels_compile_for_an_h100(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Forward and backward compile for sm_90 with fp16 tensors (Triton's ptxas, no GPU needed)."""
    assert len(compile_for_gpu(90, "fp16", monkeypatch, tmp_path)) == 2


@pytest.mark.slow
@pytest.mark.parametrize("capability", [80, 90], ids=["sm80", "sm90"])
@pytest.mark.parametrize("dtype", ["fp32", "fp16", "bf16"])
def test_the_kernels_compile_for_ampere_and_hopper(
    capability: int, dtype: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Forward and backward compile for sm_80 and sm_90 in each input dtype."""
    assert len(compile_for_gpu(capability, dtype, monkeypatch, tmp_path)) == 2


@pytest.mark.slow
def test_interpreted_bev_sized_heads_match_the_reference(interpreter: None) -> None:
    """Closer to the model: 8 heads of 32 channels, 4 points, levels 12 x 20 and 6 x 10, 40 queries, and a
    query count that does not fill the last block; values and gradients in float32."""
    values, loc, weights = make_inputs([(12, 20), (6, 10)], n=2, q=40, m=8, d=32, p=4, seed=5)
    assert_matches_reference(values, loc, weights, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_interpreted_the_custom_ops_pass_torch_library_opcheck(interpreter: None) -> None:
    """``torch.library.opcheck`` of both ops (schema, autograd registration, the fake implementations' shapes
    and strides against the real ones, AOT dispatch), with contiguous and with transposed-copy locations."""
    gen = torch.Generator().manual_seed(2)
    value = torch.randn(1, 3 * 4 + 2 * 2, 2, 3, generator=gen, requires_grad=True)  # levels 3 x 4 and 2 x 2
    loc = torch.rand(1, 3, 2, 2, 2, 2, generator=gen, requires_grad=True)
    strided = loc.detach().transpose(1, 2).contiguous().transpose(1, 2).requires_grad_()
    weights = torch.rand(1, 3, 2, 2, 2, generator=gen, requires_grad=True)
    grad_out = torch.randn(1, 3, 6, generator=gen)
    cases = [
        (torch.ops.pipkit.msda_forward.default, (value, [3, 4, 2, 2], loc, weights)),
        (torch.ops.pipkit.msda_forward.default, (value, [3, 4, 2, 2], strided, weights)),
        (torch.ops.pipkit.msda_backward.default, (grad_out, value.detach(), [3, 4, 2, 2], loc.detach(),
                                                  weights.detach())),
    ]
    for op, args in cases:
        results = torch.library.opcheck(op, args)
        assert results and all(r == "SUCCESS" for r in results.values()), results


@pytest.mark.slow
def test_interpreted_the_bevformer_encoder_gives_the_same_bev_and_gradients(interpreter: None) -> None:
    """A small BEVFormer encoder (1 layer, 4 heads of 8 channels, 2 levels, 6 cameras; its temporal
    self-attention and spatial cross-attention both call the op) with random sampling offsets, in float32:
    the BEV's and every parameter's gradient error against the float64 reference is within 4 times the
    float32 reference's own (plus 1e-6 of the tensor's scale): the fused op is as exact as grid_sample."""
    import math

    from pipkit.geometry import NUSCENES_LIKE_RIG, rig_img_from_ego
    from pipkit.models.bev import BEVFormerEncoder

    torch.manual_seed(0)
    enc = BEVFormerEncoder(embed_dims=32, bev_shape=(4, 6), bev_range_m=(-30.0, 30.0, -30.0, 30.0), num_layers=1,
                           num_points=2, num_heads=4, num_levels=2, dropout=0.0).train()
    with torch.no_grad():  # offsets and weights start at zero (BEVFormer's init): give them something to do
        for name, param in enc.named_parameters():
            if "sampling_offsets.weight" in name or "attention_weights.weight" in name:
                param.normal_(0.0, 0.2)
    image_hw = (64, 112)
    gen = torch.Generator().manual_seed(1)
    feats = [torch.randn(1, 1, 6, 32, math.ceil(64 / s), math.ceil(112 / s), generator=gen) for s in (16, 32)]
    img_from_ego = torch.from_numpy(rig_img_from_ego(image_hw, NUSCENES_LIKE_RIG)).view(1, 1, 6, 4, 4)
    ego_from_past = torch.eye(4).view(1, 1, 4, 4)
    results = {}
    for run, impl, dtype in (("fused", "fused", torch.float32), ("ref32", "reference", torch.float32),
                             ("ref64", "reference", torch.float64)):
        model = enc.to(dtype)
        model.zero_grad()
        with deform_attn_impl(impl):
            out = model([f.to(dtype) for f in feats], img_from_ego.to(dtype), ego_from_past.to(dtype), image_hw)
        out.square().sum().backward()
        grads = {name: p.grad.double().clone() for name, p in model.named_parameters() if p.grad is not None}
        results[run] = {"bev": out.detach().double(), **grads}
    assert results["fused"].keys() == results["ref64"].keys() and len(results["ref64"]) > 10
    for name, want in results["ref64"].items():
        err_fused = (results["fused"][name] - want).abs().max().item()
        err_ref32 = (results["ref32"][name] - want).abs().max().item()
        assert want.abs().max() > 0, name
        assert err_fused <= 4 * err_ref32 + 1e-6 * want.abs().max().item(), (name, err_fused, err_ref32)


def test_the_setting_is_process_wide_and_restored() -> None:
    """The context manager restores the previous choice even when its block raises."""
    before = get_deform_attn_impl()
    with pytest.raises(KeyError), deform_attn_impl("reference"):
        assert deform_attn.get_deform_attn_impl() == "reference"
        raise KeyError("inside")
    assert get_deform_attn_impl() == before


def run_interpreted_cases(tmp_path: Path, marker: str) -> list[str]:
    """Run this file's interpreted cases of the ``marker`` tier in a pytest subprocess with
    TRITON_INTERPRET=1; the names that passed (failing if any failed, errored or skipped)."""
    report = tmp_path / "interpreted.xml"
    env = {**os.environ, "TRITON_INTERPRET": "1", "OMP_NUM_THREADS": "1"}  # tiny tensors: one thread is as fast
    env.pop(deform_attn.IMPL_ENV, None)
    env.pop("PYTEST_ADDOPTS", None)  # e.g. an -n for xdist, which the subprocess runs without
    cmd = [sys.executable, "-m", "pytest", __file__, "-q", "-p", "no:randomly", "-p", "no:xdist", "-p",
           "no:cacheprovider", "-m", marker, "-k", INTERPRETED, f"--junitxml={report}"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    tail = proc.stdout[-3000:] + proc.stderr[-2000:]
    assert proc.returncode == 0, f"the interpreted cases failed:\n{tail}"
    cases = ET.parse(report).getroot().iter("testcase")
    passed, other = [], []
    for case in cases:
        (other if len(case) else passed).append(case.get("name"))  # a child element: failure, error or skipped
    assert not other, f"not passed under the interpreter: {other}\n{tail}"
    return passed


def interpreted_functions(slow: bool) -> set[str]:
    """This module's ``test_interpreted_*`` functions of the slow or the fast tier."""
    names = set()
    for name, fn in globals().items():
        if name.startswith(INTERPRETED) and callable(fn):
            is_slow = any(mark.name == "slow" for mark in getattr(fn, "pytestmark", []))
            if is_slow == slow:
                names.add(name)
    return names


@pytest.mark.parametrize("slow", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["fast", "slow"])
def test_the_interpreted_cases_pass_in_a_subprocess(tmp_path: Path, slow: bool) -> None:
    """Every ``test_interpreted_*`` case of the tier runs and passes under TRITON_INTERPRET=1 in a subprocess."""
    if msda_triton.interpreted():
        pytest.skip("this process is the subprocess (or runs the interpreter itself): the cases run directly")
    passed = run_interpreted_cases(tmp_path, "slow" if slow else "not slow")
    ran = {re.sub(r"\[.*\]$", "", name) for name in passed}
    assert ran == interpreted_functions(slow), passed
