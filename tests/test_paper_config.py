"""The paper's configuration: its numbers, its ImageNet ResNet-50 (from torch.hub's cache, never
downloaded), and one training step on CPU (slow tier)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torchvision
from omegaconf import OmegaConf

from pipkit import registry
from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import collate_samples

IMAGENET_R50 = "resnet50-0676ba61.pth"
"""torchvision's IMAGENET1K_V1 ResNet-50 file, as torch.hub stores it."""

FETCH = "python -c \"import torchvision; torchvision.models.resnet50(weights='IMAGENET1K_V1')\""


@pytest.fixture(scope="module")
def imagenet_r50_home(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, torch.Tensor]]:
    """A TORCH_HOME whose hub cache holds a stand-in for torchvision's ImageNet ResNet-50 file: the
    state_dict of a torchvision resnet50 initialised from its own seed, written here (nothing is
    downloaded), with BatchNorm statistics no initialisation has (variance 1 +- 0.1)."""
    home = tmp_path_factory.mktemp("torch_home")
    with torch.random.fork_rng():
        torch.manual_seed(50)
        state = torchvision.models.resnet50(weights=None).state_dict()
        for key in [k for k in state if k.endswith("running_var")]:
            state[key] = 0.9 + 0.2 * torch.rand(state[key].shape)
    path = home / "hub" / "checkpoints" / IMAGENET_R50
    path.parent.mkdir(parents=True)
    torch.save(state, path)
    return home, state


def test_paper_config_is_the_papers_setting() -> None:
    """experiment=paper_r50 holds the paper's numbers (cheap: composes only), its ResNet-50 starting from
    torchvision's ImageNet file with the stem and layer1 frozen and BatchNorm statistics kept, its det and map
    losses summed over the decoder layers."""
    cfg = compose("train", ["experiment=paper_r50"])
    assert cfg.model.backbone.name == "resnet50" and cfg.data.num_history_frames == 4
    assert Path(cfg.model.backbone.pretrained).name == IMAGENET_R50
    assert cfg.model.backbone.frozen_stages == 1 and cfg.model.backbone.norm_eval is True
    assert cfg.loss.layer_reduction == "sum"  # each decoder layer's det / map loss added, as VAD and MapTR
    assert list(cfg.model.bev_encoder.bev_shape) == [200, 200]
    assert list(cfg.model.bev_encoder.bev_range_m) == [-51.2, 51.2, -51.2, 51.2]
    assert cfg.model.num_agent_queries == 300 and cfg.model.num_modes == 6 and cfg.model.embed_dims == 256
    assert (cfg.model.map_head.num_instances, cfg.model.map_head.num_points) == (100, 10)
    assert cfg.model.bev_encoder.num_layers == cfg.model.det_head.num_layers == cfg.model.map_head.num_layers == 6
    assert cfg.data.num_future_steps == 12 and cfg.trainer.max_epochs == 48 and cfg.trainer.devices == 8
    assert cfg.data.batch_size == 1 and cfg.optim.lr == 2e-4 and cfg.optim.weight_decay == 0.01


def test_paper_backbone_loads_the_imagenet_file_of_torch_home(
    imagenet_r50_home: tuple[Path, dict[str, torch.Tensor]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """"We adopt ResNet50 pretrained on ImageNet.": with TORCH_HOME set, experiment=paper_r50's
    pretrained is <TORCH_HOME>/hub/checkpoints/resnet50-0676ba61.pth; the backbone built from it holds
    exactly that file's weights, and its stem and layer1 are frozen (no grad, BatchNorms in eval)."""
    home, state = imagenet_r50_home
    monkeypatch.setenv("TORCH_HOME", str(home))
    cfg = compose("train", ["experiment=paper_r50", "model.embed_dims=32"])
    assert cfg.model.backbone.pretrained == str(home / "hub" / "checkpoints" / IMAGENET_R50)
    net = registry.build("backbone", OmegaConf.to_container(cfg.model.backbone, resolve=True)).train()
    trunk = net.trunk.state_dict()
    assert trunk.keys() <= state.keys() and all(torch.equal(trunk[k], state[k]) for k in trunk)
    assert torch.equal(net.trunk.conv1.weight, state["conv1.weight"])
    assert torch.equal(net.trunk.layer4[2].conv3.weight, state["layer4.2.conv3.weight"])
    for frozen in (net.trunk.conv1, net.trunk.bn1, net.trunk.layer1):
        assert not any(p.requires_grad for p in frozen.parameters())
    assert all(p.requires_grad for p in net.trunk.layer2.parameters())
    assert not any(m.training for m in net.trunk.modules() if isinstance(m, torch.nn.BatchNorm2d))


def test_train_without_the_imagenet_file_is_one_line_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`pipkit train experiment=paper_r50` with no ImageNet file in torch.hub's cache ends in one line naming
    the path where it is expected, the command that fetches it and the override that trains from scratch
    (model.backbone.pretrained=null), before any data is read (the datamodule is never built, so neither
    is Lightning imported) and nothing is written."""
    import pipkit.commands.train
    from test_cli import assert_one_line_error, pipkit_in_process

    def no_data(*args: object, **kwargs: object) -> None:
        raise AssertionError("the datamodule was built before the backbone weights were checked")

    monkeypatch.setattr(pipkit.commands.train, "build_datamodule", no_data)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    expected = tmp_path / "torch" / "hub" / "checkpoints" / IMAGENET_R50
    out = pipkit_in_process("train", "experiment=paper_r50", cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, f"expected at {expected},", FETCH, "model.backbone.pretrained=null")
    assert not (tmp_path / "cache").exists() and not list((tmp_path / "outputs").rglob("*.ckpt"))


@pytest.mark.slow
def test_paper_config_forward_backward_on_cpu(
    imagenet_r50_home: tuple[Path, dict[str, torch.Tensor]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The paper model, its backbone loaded from a stand-in ImageNet file, runs one forward and backward
    pass at a reduced image size."""
    from test_pip import sample

    monkeypatch.setenv("TORCH_HOME", str(imagenet_r50_home[0]))
    torch.manual_seed(0)
    cfg = compose("train", ["experiment=paper_r50", "data.image_size=[64,112]", "data.num_history_frames=2"])
    module = build_module(cfg)
    batch = collate_samples([sample(0)])
    losses = module.criterion(module.model(batch), batch)
    losses["loss/total"].backward()
    assert torch.isfinite(losses["loss/total"])
    assert sum(p.numel() for p in module.parameters()) > 20e6
