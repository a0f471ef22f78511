"""A pipkit checkpoint written without training: a freshly built PIPModule saved as Lightning saves one."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

TINY_DATA = ["data.image_size=[64,112]", "data.num_workers=0", "data.batch_size=2"]
"""The data settings of :data:`TINY_NETWORK`'s checkpoints (a command reading one must use the same images)."""

TINY_NETWORK = [
    *TINY_DATA,
    "model.embed_dims=32", "model.num_agent_queries=12", "model.num_modes=3",
    "model.bev_encoder.bev_shape=[16,16]", "model.map_head.num_instances=6", "model.map_head.num_points=8",
    "loss.motion.anchors_m=[[0,0],[20,0],[-20,0]]",  # the demo's anchor assignment, one anchor per mode
]
"""test_cli's TINY_MODEL without the trainer settings: a demo model small enough for a test (add experiment=demo)."""


def write_checkpoint(path: Path, overrides: Sequence[str] = ()) -> Path:
    """``path``: the untrained PIPModule of ``train experiment=demo`` + :data:`TINY_NETWORK` + ``overrides``,
    with its hyper-parameters, as a ``last.ckpt`` of ``pipkit train`` holds it (random weights, seed 0)."""
    import lightning as L
    import torch

    from pipkit.commands.build import build_module
    from pipkit.config import compose

    torch.manual_seed(0)
    module = build_module(compose("train", ["experiment=demo", *TINY_NETWORK, *overrides]))
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": L.__version__}, path)
    return path
