"""Multi-scale deformable attention sampling (Deformable DETR): a reference and a dispatcher.

:func:`multi_scale_deformable_attention_reference` is written with ``grid_sample``: no compiled
extension, the same code on CPU and GPU, autograd for the backward pass. It is the CPU path and the
definition the fused op is tested against.

:func:`multi_scale_deformable_attention`, what the model calls, picks an implementation by one
process-wide setting, one of :data:`IMPLEMENTATIONS`:

- ``auto`` (the default): the fused Triton op (:mod:`pipkit.models.ops.msda_triton`) for CUDA tensors
  when Triton is installed (it ships with the CUDA wheels of torch), the reference otherwise;
- ``reference``: always the reference (to compare, or to rule the fused op out);
- ``fused``: always the fused op (on CPU tensors only under Triton's interpreter, which is how the
  tests check it without a GPU).

The setting starts from the environment variable ``PIPKIT_DEFORM_ATTN_IMPL`` (unset: ``auto``), so
that every command and the processes it starts (DDP ranks, loader workers) agree, e.g.
``PIPKIT_DEFORM_ATTN_IMPL=reference pipkit train ...``; code switches it around calls with the
:func:`deform_attn_impl` context manager (a benchmark alternating the two) or
:func:`set_deform_attn_impl`. Why not a ``model.*`` config key or a constructor argument: the choice
is about the machine, not the model. A ``model.*`` key is saved with a checkpoint and
``eval`` / ``predict`` / ``bench`` refuse an override that differs from it, so one run's choice would
stay frozen into its checkpoints; and the op is a free function called from several modules (the
BEVFormer encoder's temporal and spatial attention, the heads' deformable cross-attention), so an
argument would thread through each constructor and config. ``torch.compile`` reads the setting while
tracing and guards on it: changing it recompiles.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F

from pipkit.errors import ConfigError
from pipkit.validation import check_choice

IMPLEMENTATIONS = ("auto", "reference", "fused")
IMPL_ENV = "PIPKIT_DEFORM_ATTN_IMPL"


def impl_from_environment() -> str:
    """``$PIPKIT_DEFORM_ATTN_IMPL`` as it is set (``auto`` when unset or empty), not yet checked."""
    return os.environ.get(IMPL_ENV, "") or "auto"


_setting = {"impl": impl_from_environment(), "checked": False}  # the environment's value is checked at first use


TRITON_INSTALLED = importlib.util.find_spec("triton") is not None
"""Whether Triton is installed (found, not imported: a plain bool that ``torch.compile`` reads as a constant)."""


def _check_impl(option: str, impl: object, error: type[Exception]) -> str:
    """``impl`` if it is one of :data:`IMPLEMENTATIONS` that can run here, else one line naming ``option``."""
    check_choice(option, impl, IMPLEMENTATIONS, error=error)
    if impl == "fused" and not TRITON_INSTALLED:
        raise error(f"{option}=fused needs Triton, which is not installed here; use auto or reference")
    return str(impl)


def get_deform_attn_impl() -> str:
    """The current process-wide choice, one of :data:`IMPLEMENTATIONS`; a bad ``$PIPKIT_DEFORM_ATTN_IMPL``
    is a :class:`~pipkit.errors.ConfigError` naming the variable, here at its first use."""
    if not _setting["checked"]:
        _check_impl(IMPL_ENV, _setting["impl"], ConfigError)
        _setting["checked"] = True
    return _setting["impl"]


def set_deform_attn_impl(impl: str) -> str:
    """Make ``impl`` (one of :data:`IMPLEMENTATIONS`) the process-wide choice; returns the previous one.
    A bad value is one ``ValueError`` line naming ``deform_attn_impl``; ``fused`` without Triton fails here."""
    _check_impl("deform_attn_impl", impl, ValueError)
    previous = get_deform_attn_impl()
    _setting["impl"] = impl
    return previous


@contextmanager
def deform_attn_impl(impl: str) -> Iterator[None]:
    """Use ``impl`` inside the block and restore the previous choice after it, also when it raises."""
    previous = set_deform_attn_impl(impl)
    try:
        yield
    finally:
        _setting["impl"] = previous


def uses_fused(value: torch.Tensor) -> bool:
    """Whether :func:`multi_scale_deformable_attention` takes the fused op for a value on ``value``'s device."""
    impl = get_deform_attn_impl()
    if impl == "auto":
        return value.is_cuda and TRITON_INSTALLED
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
