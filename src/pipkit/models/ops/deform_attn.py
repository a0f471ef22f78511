"""Multi-scale deformable attention sampling (Deformable DETR): a reference and a dispatcher.

:func:`multi_scale_deformable_attention_reference` is written with ``grid_sample``: no compiled
extension, the same code on CPU and GPU, autograd for the backward pass. It is the CPU path and the
definition the fused op is tested against.

:func:`multi_scale_deformable_attention`, what the model calls, picks an implementation by one
process-wide setting, :data:`IMPLEMENTATIONS`:

- ``auto`` (the default): the fused Triton op (:mod:`pipkit.models.ops.msda_triton`) for CUDA tensors
  when Triton imports (it ships with the CUDA wheels of torch), the reference otherwise;
- ``reference``: always the reference (e.g. to compare or to rule the fused op out);
- ``fused``: always the fused op (on CPU tensors it runs under Triton's interpreter,
  ``TRITON_INTERPRET=1``, which is how the tests check it without a GPU).

Why process-wide and not an argument: the op is a free function called from several modules (the
BEVFormer encoder's temporal and spatial attention, the heads' deformable cross-attention), so a
per-module option would thread through each constructor and config for a choice that is about the
machine, not the model. Configs set it with ``model.deform_attn_impl`` (applied when
:class:`~pipkit.models.pip.PIP` is built, so the last model built wins); code switches it around
calls with the :func:`deform_attn_impl` context manager, e.g. a benchmark alternating the two.
``torch.compile`` reads the setting while tracing and guards on it, so changing it recompiles.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F

from pipkit.validation import check_choice

IMPLEMENTATIONS = ("auto", "reference", "fused")
_setting = {"impl": "auto"}


@functools.cache
def triton_available() -> bool:
    """Whether Triton imports (the fused op's only requirement besides CUDA tensors or the interpreter)."""
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return True


def set_deform_attn_impl(impl: str, *, option: str = "deform_attn_impl", error: type[Exception] = ValueError) -> str:
    """Make ``impl`` (one of :data:`IMPLEMENTATIONS`) the process-wide choice; returns the previous one.

    ``option`` and ``error`` name the setting in the one-line error for a bad value (the model passes
    ``model.deform_attn_impl`` and ``ConfigError``); ``fused`` without Triton fails here, not at the
    first batch.
    """
    check_choice(option, impl, IMPLEMENTATIONS, error=error)
    if impl == "fused" and not triton_available():
        raise error(f"{option}=fused needs Triton, which does not import here; use auto or reference")
    previous = _setting["impl"]
    _setting["impl"] = impl
    return previous


def get_deform_attn_impl() -> str:
    """The current process-wide choice, one of :data:`IMPLEMENTATIONS`."""
    return _setting["impl"]


@contextmanager
def deform_attn_impl(impl: str) -> Iterator[None]:
    """Use ``impl`` inside the block and restore the previous choice after it."""
    previous = set_deform_attn_impl(impl)
    try:
        yield
    finally:
        _setting["impl"] = previous


def uses_fused(value: torch.Tensor) -> bool:
    """Whether :func:`multi_scale_deformable_attention` takes the fused op for a value on ``value``'s device."""
    impl = _setting["impl"]
    if impl == "auto":
        return value.is_cuda and triton_available()
    return impl == "fused"


def multi_scale_deformable_attention(
    values: list[torch.Tensor],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Attention-weighted bilinear samples of several feature levels, by the implementation the
    process-wide setting picks (see the module docstring); the arguments and the result are
    :func:`multi_scale_deformable_attention_reference`'s."""
    if values and uses_fused(values[0]):
        from pipkit.models.ops.msda_triton import multi_scale_deformable_attention_fused

        return multi_scale_deformable_attention_fused(values, sampling_locations, attention_weights)
    return multi_scale_deformable_attention_reference(values, sampling_locations, attention_weights)


def multi_scale_deformable_attention_reference(
    values: list[torch.Tensor],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Attention-weighted bilinear samples of several feature levels.

    Args:
        values: one tensor per level ``(N, M, D, H_l, W_l)``: N batch (or batch x camera),
            M heads, D channels per head.
        sampling_locations: ``(N, Q, M, L, P, 2)`` normalized (x, y) in [0, 1] of each level
            (x along W, y along H); points outside sample zeros.
        attention_weights: ``(N, Q, M, L, P)``, usually a softmax over L * P.

    Returns:
        ``(N, Q, M * D)``.
    """
    n, q, m, num_levels, num_points, _ = sampling_locations.shape
    if len(values) != num_levels:
        raise ValueError(f"{len(values)} value levels but sampling locations for {num_levels}")
    grids = 2.0 * sampling_locations - 1.0
    weights = attention_weights.permute(0, 2, 1, 3, 4)  # (N, M, Q, L, P)
    out = None
    for level, value in enumerate(values):
        d = value.shape[2]
        v = value.flatten(0, 1)  # (N*M, D, H, W)
        g = grids[:, :, :, level].permute(0, 2, 1, 3, 4).flatten(0, 1)  # (N*M, Q, P, 2)
        sampled = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        # the level's weighted sum over its points, added up level by level: no (N, M, D, Q, L, P) stack
        part = (sampled.view(n, m, d, q, num_points) * weights[:, :, None, :, level]).sum(dim=-1)  # (N, M, D, Q)
        out = part if out is None else out + part
    return out.permute(0, 3, 1, 2).reshape(n, q, m * d)
