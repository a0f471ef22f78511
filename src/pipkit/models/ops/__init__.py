"""Operators shared by several components: pure PyTorch (the same code on CPU and GPU), and for the
deformable attention a fused Triton op that :func:`multi_scale_deformable_attention` picks for CUDA
tensors (see :mod:`pipkit.models.ops.deform_attn`)."""

from pipkit.models.ops.correlation import correlation_shifts, local_correlation
from pipkit.models.ops.deform_attn import (
    deform_attn_impl,
    multi_scale_deformable_attention,
    multi_scale_deformable_attention_reference,
    set_deform_attn_impl,
)

__all__ = [
    "correlation_shifts",
    "deform_attn_impl",
    "local_correlation",
    "multi_scale_deformable_attention",
    "multi_scale_deformable_attention_reference",
    "set_deform_attn_impl",
]
