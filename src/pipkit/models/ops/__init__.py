"""Pure-PyTorch operators shared by several components (the same code on CPU and GPU)."""

from pipkit.models.ops.correlation import correlation_shifts, local_correlation
from pipkit.models.ops.deform_attn import multi_scale_deformable_attention

__all__ = ["correlation_shifts", "local_correlation", "multi_scale_deformable_attention"]
