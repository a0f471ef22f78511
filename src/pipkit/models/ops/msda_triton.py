"""Fused multi-scale deformable attention: Triton forward and backward kernels behind one custom op.

The same sampling as :func:`pipkit.models.ops.deform_attn.multi_scale_deformable_attention_reference`
(bilinear, zeros outside, ``align_corners=False``: pixel = location * size - 0.5), computed the way
the peers' CUDA ``MultiScaleDeformableAttnFunction`` (Deformable DETR, BEVFormer, MapTR via mmcv)
does: the levels flattened into one value ``(N, S, M, D)``, S = sum of H_l * W_l, each
(batch, query, head, level, point) read once, the backward adding each sample's share of the output
gradient into the value gradient with atomic adds. One program handles ``BLOCK_Q`` queries of one
(batch, head) for all D channels, so the gradients of the locations and the weights (sums over D)
are plain stores; only the value gradient needs atomics.

Precision: values, locations and weights are read in their dtype and every product and sum is in
float32; the output has the values' dtype and each gradient its input's dtype (the value gradient
is summed in a float32 buffer and cast at the end), so fp16 / bf16 inputs do not accumulate in
half precision.

``torch.compile`` sees ``pipkit::msda_forward`` and its backward ``pipkit::msda_backward`` as one
op each (``torch.library.custom_op`` with fake implementations for tracing). The backward is not
itself differentiable (no double backward, as in the peers' CUDA op).

Which kernel runs: Triton compiles the kernels for CUDA tensors. For CPU tensors it has an
interpreter, switched on by ``TRITON_INTERPRET=1``; Triton reads the variable when ``triton.jit``
decorates a function, its own library's helpers (``tl.sum``, ``tl.zeros``) included at Triton's import,
so it must be set before Triton is first imported in the process (the tests start a subprocess with
it). A CPU launch without it is refused with a one-line error instead of Triton's.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
import triton
import triton.language as tl

MAX_CHANNELS_PER_HEAD = 1024  # D: one program holds all of a head's channels (BLOCK_D = next power of 2)


@triton.jit
def _msda_forward_kernel(
    value_ptr, shapes_ptr, loc_ptr, weight_ptr, out_ptr,
    Q, S, M, D, L, P,
    BLOCK_Q: tl.constexpr, BLOCK_D: tl.constexpr,
):
    """``out (N, Q, M, D)`` = sum over levels and points of weight x bilinear sample of ``value (N, S, M, D)``.

    Grid ``(cdiv(Q, BLOCK_Q), N * M)``; ``shapes (L, 2)`` int32 (H_l, W_l); ``loc (N, Q, M, L, P, 2)``
    (x, y) in [0, 1]; ``weight (N, Q, M, L, P)``; all contiguous.
    """
    pid_q = tl.program_id(0)
    pid_nm = tl.program_id(1).to(tl.int64)
    n = pid_nm // M
    m = pid_nm % M
    qs = pid_q * BLOCK_Q + tl.arange(0, BLOCK_Q)
    ds = tl.arange(0, BLOCK_D)
    q_in = qs < Q
    d_in = ds < D
    v_head = value_ptr + n * S * M * D + m * D  # value[n, 0, m, 0]
    row = ((n * Q + qs) * M + m) * (L * P)  # (BLOCK_Q,) index of weight[n, q, m, 0, 0]
    acc = tl.zeros((BLOCK_Q, BLOCK_D), dtype=tl.float32)
    start = n * 0  # int64 offset of the level in S
    for lvl in range(L):
        h = tl.load(shapes_ptr + 2 * lvl)
        w = tl.load(shapes_ptr + 2 * lvl + 1)
        hf = h.to(tl.float32)
        wf = w.to(tl.float32)
        for pt in range(P):
            idx = row + lvl * P + pt
            a = tl.load(weight_ptr + idx, mask=q_in, other=0.0).to(tl.float32)
            px = tl.load(loc_ptr + 2 * idx, mask=q_in, other=0.0).to(tl.float32) * wf - 0.5
            py = tl.load(loc_ptr + 2 * idx + 1, mask=q_in, other=0.0).to(tl.float32) * hf - 0.5
            x0 = tl.floor(px)
            y0 = tl.floor(py)
            fx = px - x0
            fy = py - y0
            for corner in tl.static_range(4):
                dx = corner % 2
                dy = corner // 2
                xc = x0 + dx
                yc = y0 + dy
                bil = (fx * dx + (1.0 - fx) * (1 - dx)) * (fy * dy + (1.0 - fy) * (1 - dy))
                ok = q_in & (xc >= 0.0) & (xc <= wf - 1.0) & (yc >= 0.0) & (yc <= hf - 1.0)
                xi = tl.minimum(tl.maximum(xc, 0.0), wf - 1.0).to(tl.int64)
                yi = tl.minimum(tl.maximum(yc, 0.0), hf - 1.0).to(tl.int64)
                cell = start + yi * w + xi
                v = tl.load(v_head + cell[:, None] * (M * D) + ds[None, :],
                            mask=ok[:, None] & d_in[None, :], other=0.0).to(tl.float32)
                acc += (a * bil)[:, None] * v
        start += h * w
    out_off = ((n * Q + qs) * M + m) * D
    tl.store(out_ptr + out_off[:, None] + ds[None, :], acc.to(out_ptr.dtype.element_ty),
             mask=q_in[:, None] & d_in[None, :])


@triton.jit
def _msda_backward_kernel(
    grad_out_ptr, value_ptr, shapes_ptr, loc_ptr, weight_ptr,
    grad_value_ptr, grad_loc_ptr, grad_weight_ptr,
    Q, S, M, D, L, P,
    BLOCK_Q: tl.constexpr, BLOCK_D: tl.constexpr,
):
    """Gradients of :func:`_msda_forward_kernel`'s output (same grid and layouts).

    ``grad_value (N, S, M, D)`` float32, zero-initialized, receives atomic adds; ``grad_loc`` and
    ``grad_weight`` (the locations' and weights' shapes) are written once per element.
    For one point with bilinear fractions (fx, fy) and corner values v_c, sample = sum_c b_c v_c; with
    g the output gradient of its (n, q, m): d/dweight = g . sample, d/dv_c = weight b_c g, and
    d/dx = weight * W * sum_c (db_c/dfx) g . v_c (pixel x = x * W - 0.5), likewise y with H.
    """
    pid_q = tl.program_id(0)
    pid_nm = tl.program_id(1).to(tl.int64)
    n = pid_nm // M
    m = pid_nm % M
    qs = pid_q * BLOCK_Q + tl.arange(0, BLOCK_Q)
    ds = tl.arange(0, BLOCK_D)
    q_in = qs < Q
    d_in = ds < D
    v_head = value_ptr + n * S * M * D + m * D
    gv_head = grad_value_ptr + n * S * M * D + m * D
    out_off = ((n * Q + qs) * M + m) * D
    g = tl.load(grad_out_ptr + out_off[:, None] + ds[None, :], mask=q_in[:, None] & d_in[None, :],
                other=0.0).to(tl.float32)  # (BLOCK_Q, BLOCK_D)
    row = ((n * Q + qs) * M + m) * (L * P)
    start = n * 0
    for lvl in range(L):
        h = tl.load(shapes_ptr + 2 * lvl)
        w = tl.load(shapes_ptr + 2 * lvl + 1)
        hf = h.to(tl.float32)
        wf = w.to(tl.float32)
        for pt in range(P):
            idx = row + lvl * P + pt
            a = tl.load(weight_ptr + idx, mask=q_in, other=0.0).to(tl.float32)
            px = tl.load(loc_ptr + 2 * idx, mask=q_in, other=0.0).to(tl.float32) * wf - 0.5
            py = tl.load(loc_ptr + 2 * idx + 1, mask=q_in, other=0.0).to(tl.float32) * hf - 0.5
            x0 = tl.floor(px)
            y0 = tl.floor(py)
            fx = px - x0
            fy = py - y0
            grad_a = tl.zeros((BLOCK_Q,), dtype=tl.float32)
            grad_fx = tl.zeros((BLOCK_Q,), dtype=tl.float32)
            grad_fy = tl.zeros((BLOCK_Q,), dtype=tl.float32)
            for corner in tl.static_range(4):
                dx = corner % 2
                dy = corner // 2
                xc = x0 + dx
                yc = y0 + dy
                bx = fx * dx + (1.0 - fx) * (1 - dx)  # the corner's weight along x; d bx / d fx = 2 dx - 1
                by = fy * dy + (1.0 - fy) * (1 - dy)
                ok = q_in & (xc >= 0.0) & (xc <= wf - 1.0) & (yc >= 0.0) & (yc <= hf - 1.0)
                xi = tl.minimum(tl.maximum(xc, 0.0), wf - 1.0).to(tl.int64)
                yi = tl.minimum(tl.maximum(yc, 0.0), hf - 1.0).to(tl.int64)
                cell_off = (start + yi * w + xi)[:, None] * (M * D) + ds[None, :]
                tile_ok = ok[:, None] & d_in[None, :]
                v = tl.load(v_head + cell_off, mask=tile_ok, other=0.0).to(tl.float32)
                gdotv = tl.sum(g * v, axis=1)  # (BLOCK_Q,)
                grad_a += bx * by * gdotv
                grad_fx += (2 * dx - 1) * by * gdotv
                grad_fy += (2 * dy - 1) * bx * gdotv
                tl.atomic_add(gv_head + cell_off, (a * bx * by)[:, None] * g, mask=tile_ok)
            tl.store(grad_weight_ptr + idx, grad_a.to(grad_weight_ptr.dtype.element_ty), mask=q_in)
            tl.store(grad_loc_ptr + 2 * idx, (a * wf * grad_fx).to(grad_loc_ptr.dtype.element_ty), mask=q_in)
            tl.store(grad_loc_ptr + 2 * idx + 1, (a * hf * grad_fy).to(grad_loc_ptr.dtype.element_ty), mask=q_in)
        start += h * w


def interpreted() -> bool:
    """Whether this process runs Triton kernels in the interpreter (``TRITON_INTERPRET=1`` at Triton's import)."""
    from triton.runtime.interpreter import InterpretedFunction

    return isinstance(_msda_forward_kernel, InterpretedFunction)


def _launchable(kernel, device: torch.device):
    """``kernel`` if it can run on tensors of ``device``: CUDA, or CPU under the interpreter."""
    if device.type == "cuda" or (device.type == "cpu" and interpreted()):
        return kernel
    raise RuntimeError(
        f"the fused deformable attention runs on CUDA tensors (or on CPU ones with TRITON_INTERPRET=1 set "
        f"before Triton is imported), got {device.type} tensors; PIPKIT_DEFORM_ATTN_IMPL=auto or reference "
        f"(or deform_attn_impl('reference') in code) takes the grid_sample reference"
    )


@functools.lru_cache(maxsize=64)
def _shapes_tensor(spatial_shapes: tuple[int, ...], device: torch.device) -> torch.Tensor:
    """``(L, 2)`` int32 (H_l, W_l) on ``device``, made once per shapes and device (no copy per call)."""
    return torch.tensor(spatial_shapes, dtype=torch.int32, device=device).view(-1, 2)


def _blocks(q: int, d: int) -> tuple[int, int]:
    """(BLOCK_Q, BLOCK_D): all D channels of a head, and as many queries as keep a tile near 4096 elements."""
    block_d = triton.next_power_of_2(d)
    block_q = max(1, min(64, 4096 // block_d, triton.next_power_of_2(q)))
    return block_q, block_d


def _check(value: torch.Tensor, spatial_shapes: Sequence[int], loc: torch.Tensor, weights: torch.Tensor) -> None:
    """One-line ValueErrors for inputs the kernels cannot read (they index memory without bounds on S)."""
    n, s, m, d = value.shape
    if len(spatial_shapes) % 2 or sum(h * w for h, w in zip(spatial_shapes[::2], spatial_shapes[1::2], strict=True)) != s:
        raise ValueError(f"spatial_shapes {list(spatial_shapes)} (H, W per level) do not cover the value's {s} cells")
    num_levels = len(spatial_shapes) // 2
    if loc.dim() != 6 or tuple(loc.shape[:1]) + tuple(loc.shape[2:4]) + (loc.shape[5],) != (n, m, num_levels, 2):
        raise ValueError(f"sampling locations {tuple(loc.shape)} are not (N={n}, Q, M={m}, L={num_levels}, P, 2)")
    if tuple(weights.shape) != tuple(loc.shape[:5]):
        raise ValueError(f"attention weights {tuple(weights.shape)} are not the locations' {tuple(loc.shape[:5])}")
    if loc.device != value.device or weights.device != value.device:
        raise ValueError(f"the value is on {value.device}, the locations on {loc.device}, the weights on "
                         f"{weights.device}: the fused kernel needs them on one device")
    if d > MAX_CHANNELS_PER_HEAD:
        raise ValueError(f"{d} channels per head, the fused kernel holds at most {MAX_CHANNELS_PER_HEAD}")


@torch.library.custom_op("pipkit::msda_forward", mutates_args=())
def msda_forward(
    value: torch.Tensor, spatial_shapes: list[int], sampling_locations: torch.Tensor, attention_weights: torch.Tensor
) -> torch.Tensor:
    """``value (N, S, M, D)``, ``spatial_shapes`` [H_0, W_0, H_1, W_1, ...] -> ``(N, Q, M * D)`` in the value's dtype."""
    _check(value, spatial_shapes, sampling_locations, attention_weights)
    n, s, m, d = value.shape
    q, num_levels, num_points = sampling_locations.shape[1], sampling_locations.shape[3], sampling_locations.shape[4]
    out = value.new_empty((n, q, m * d))  # contiguous: (N, Q, M, D) in memory
    if out.numel() == 0:
        return out
    block_q, block_d = _blocks(q, d)
    grid = (triton.cdiv(q, block_q), n * m)
    _launchable(_msda_forward_kernel, value.device)[grid](
        value.contiguous(), _shapes_tensor(tuple(spatial_shapes), value.device), sampling_locations.contiguous(),
        attention_weights.contiguous(), out, q, s, m, d, num_levels, num_points, BLOCK_Q=block_q, BLOCK_D=block_d,
    )
    return out


@msda_forward.register_fake
def _msda_forward_fake(value, spatial_shapes, sampling_locations, attention_weights):
    n, _, m, d = value.shape
    return value.new_empty((n, sampling_locations.shape[1], m * d))


@torch.library.custom_op("pipkit::msda_backward", mutates_args=())
def msda_backward(
    grad_out: torch.Tensor,
    value: torch.Tensor,
    spatial_shapes: list[int],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``grad_out (N, Q, M * D)`` -> gradients of the value, the locations and the weights, each in its dtype."""
    n, s, m, d = value.shape
    q, num_levels, num_points = sampling_locations.shape[1], sampling_locations.shape[3], sampling_locations.shape[4]
    grad_value = torch.zeros(value.shape, dtype=torch.float32, device=value.device)
    grad_loc = torch.empty_like(sampling_locations, memory_format=torch.contiguous_format)
    grad_weight = torch.empty_like(attention_weights, memory_format=torch.contiguous_format)
    if grad_out.numel() == 0:
        return grad_value.to(value.dtype), grad_loc.zero_(), grad_weight.zero_()
    block_q, block_d = _blocks(q, d)
    grid = (triton.cdiv(q, block_q), n * m)
    _launchable(_msda_backward_kernel, value.device)[grid](
        grad_out.contiguous(), value.contiguous(), _shapes_tensor(tuple(spatial_shapes), value.device),
        sampling_locations.contiguous(), attention_weights.contiguous(), grad_value, grad_loc, grad_weight,
        q, s, m, d, num_levels, num_points, BLOCK_Q=block_q, BLOCK_D=block_d,
    )
    return grad_value.to(value.dtype), grad_loc, grad_weight


@msda_backward.register_fake
def _msda_backward_fake(grad_out, value, spatial_shapes, sampling_locations, attention_weights):
    # contiguous, as the real gradients are whatever the inputs' strides (the compiler trusts these)
    return (value.new_empty(value.shape), sampling_locations.new_empty(sampling_locations.shape),
            attention_weights.new_empty(attention_weights.shape))


def _setup_context(ctx, inputs, output) -> None:
    value, spatial_shapes, sampling_locations, attention_weights = inputs
    ctx.save_for_backward(value, sampling_locations, attention_weights)
    ctx.spatial_shapes = spatial_shapes


def _backward(ctx, grad_out):
    value, sampling_locations, attention_weights = ctx.saved_tensors
    grad_value, grad_loc, grad_weight = msda_backward(
        grad_out, value, ctx.spatial_shapes, sampling_locations, attention_weights
    )
    return grad_value, None, grad_loc, grad_weight


msda_forward.register_autograd(_backward, setup_context=_setup_context)


def multi_scale_deformable_attention_fused(
    values: list[torch.Tensor], sampling_locations: torch.Tensor, attention_weights: torch.Tensor
) -> torch.Tensor:
    """The reference's interface (``values`` per level ``(N, M, D, H_l, W_l)``, locations
    ``(N, Q, M, L, P, 2)``, weights ``(N, Q, M, L, P)`` -> ``(N, Q, M * D)``) on the fused op.

    The levels are flattened into the kernel's ``(N, S, M, D)`` layout (a head's D channels of a cell
    side by side, one contiguous read per corner) with ordinary torch ops, so autograd carries the
    value gradient back to each level.
    """
    num_levels = sampling_locations.shape[3]
    if len(values) != num_levels:
        raise ValueError(f"{len(values)} value levels but sampling locations for {num_levels}")
    shapes = [size for v in values for size in (int(v.shape[-2]), int(v.shape[-1]))]
    flat = torch.cat([v.flatten(3) for v in values], dim=3).permute(0, 3, 1, 2).contiguous()  # (N, S, M, D)
    return msda_forward(flat, shapes, sampling_locations, attention_weights)
