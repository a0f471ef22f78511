"""Activation checkpointing of one layer call, shared by the BEV encoder and the heads' decoders."""

from __future__ import annotations

import torch
import torch.utils.checkpoint
from torch import nn


def run_layer(layer: nn.Module, checkpointed: bool, *args: object, **kwargs: object) -> torch.Tensor:
    """``layer(*args, **kwargs)``; with ``checkpointed`` and gradients on, under activation checkpointing
    (``torch.utils.checkpoint``, non-reentrant: only the layer's inputs are kept, its inside is recomputed
    in the backward with the same dropout masks), as BEVFormer's and mmcv's ``with_cp`` layers do."""
    if checkpointed and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(layer, *args, use_reentrant=False, **kwargs)
    return layer(*args, **kwargs)


__all__ = ["run_layer"]
