"""Pure-PyTorch operators shared by several components (the same code on CPU and GPU)."""

from pipkit.models.ops.deform_attn import multi_scale_deformable_attention

__all__ = ["multi_scale_deformable_attention"]
