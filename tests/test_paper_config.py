"""The paper's configuration builds and trains one step on CPU (slow tier)."""

from __future__ import annotations

import pytest
import torch

from pipkit.config import compose
from pipkit.data.types import collate_samples
from pipkit.tasks import build_module


def test_paper_config_is_the_papers_setting() -> None:
    """experiment=paper_r50 holds the paper's numbers (cheap: composes only)."""
    cfg = compose("train", ["experiment=paper_r50"])
    assert cfg.model.backbone.name == "resnet50" and cfg.data.num_history_frames == 4
    assert list(cfg.model.bev_encoder.bev_shape) == [200, 200]
    assert list(cfg.model.bev_encoder.bev_range_m) == [-51.2, 51.2, -51.2, 51.2]
    assert cfg.model.num_agent_queries == 300 and cfg.model.num_modes == 6 and cfg.model.embed_dims == 256
    assert (cfg.model.map_head.num_instances, cfg.model.map_head.num_points) == (100, 10)
    assert cfg.model.bev_encoder.num_layers == cfg.model.det_head.num_layers == cfg.model.map_head.num_layers == 6
    assert cfg.data.num_future_steps == 12 and cfg.trainer.max_epochs == 48 and cfg.trainer.devices == 8
    assert cfg.data.batch_size == 1 and cfg.optim.lr == 2e-4 and cfg.optim.weight_decay == 0.01


@pytest.mark.slow
def test_paper_config_forward_backward_on_cpu() -> None:
    """The paper model runs one forward and backward pass at a reduced image size."""
    from test_pip import sample

    torch.manual_seed(0)
    cfg = compose("train", ["experiment=paper_r50", "data.image_size=[64,112]", "data.num_history_frames=2"])
    module = build_module(cfg)
    batch = collate_samples([sample(0)])
    losses = module.criterion(module.model(batch), batch)
    losses["loss/total"].backward()
    assert torch.isfinite(losses["loss/total"])
    assert sum(p.numel() for p in module.parameters()) > 20e6
