"""ResNet + FPN backbones: output shapes and strides, local checkpoints, freezing, config keys."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import pytest
import torch
import torchvision
from omegaconf import OmegaConf

from pipkit import registry
from pipkit.config import compose
from pipkit.errors import ConfigError
from pipkit.models.backbones import FROM_SCRATCH_OVERRIDES, ResNet18, ResNet50, ResNetLite

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize(
    ("cls", "num_levels", "max_stride", "size_hw"),
    [
        (ResNet18, 3, 32, (96, 176)),
        (ResNet18, 2, 32, (70, 90)),
        (ResNet18, 1, 16, (64, 64)),
        (ResNet18, 4, 32, (35, 61)),
        (ResNet50, 3, 32, (48, 80)),
        (ResNetLite, 2, 16, (96, 176)),
        (ResNetLite, 3, 32, (35, 61)),
        (ResNetLite, 1, 8, (64, 64)),
    ],
)
def test_output_shapes_and_strides(cls, num_levels: int, max_stride: int, size_hw: tuple[int, int]) -> None:
    """Each level is (N, out_channels, ceil(H/s), ceil(W/s)), finest first, for the advertised strides."""
    torch.manual_seed(0)
    net = cls(out_channels=24, num_levels=num_levels, max_stride=max_stride).eval()
    expected_strides = tuple(max_stride // 2**k for k in range(num_levels - 1, -1, -1))
    assert net.strides == expected_strides and net.out_channels == 24
    with torch.no_grad():
        out = net(torch.randn(2, 3, *size_hw))
    assert len(out) == num_levels
    for feat, s in zip(out, net.strides, strict=True):
        assert feat.shape == (2, 24, math.ceil(size_hw[0] / s), math.ceil(size_hw[1] / s))
        assert torch.isfinite(feat).all()


def test_max_stride_16_drops_layer4() -> None:
    """With max_stride=16 the trunk stops after layer3 (no layer4 parameters at all)."""
    net = ResNet18(out_channels=8, num_levels=2, max_stride=16)
    assert net.strides == (8, 16)
    assert not any(k.startswith("trunk.layer4") for k in net.state_dict())


def test_bad_level_configuration_is_a_config_error() -> None:
    """Strides below 4 or an unknown max_stride cannot be built."""
    with pytest.raises(ConfigError, match="num_levels=4"):
        ResNet18(num_levels=4, max_stride=16)
    with pytest.raises(ConfigError, match="max_stride"):
        ResNet18(max_stride=64)


def _trunk_equal(net: ResNet18, reference: dict[str, torch.Tensor]) -> bool:
    own = net.trunk.state_dict()
    return all(torch.equal(own[k], reference[k]) for k in own)


@pytest.fixture(scope="module")
def r18_state() -> dict[str, torch.Tensor]:
    """A torchvision ResNet-18 state_dict with distinctive values (no random init can equal it)."""
    gen = torch.Generator().manual_seed(123)
    state = torchvision.models.resnet18(weights=None).state_dict()
    return {k: (torch.rand(v.shape, generator=gen) if v.is_floating_point() else v) for k, v in state.items()}


@pytest.mark.parametrize("layout", ["plain", "state_dict_backbone_prefix", "own_module"])
def test_local_checkpoint_round_trip(tmp_path: Path, r18_state: dict[str, torch.Tensor], layout: str) -> None:
    """A torchvision state_dict saved to disk loads into the trunk bit for bit, also when wrapped in
    {'state_dict': ...} with a 'backbone.' prefix, or saved from a pipkit backbone (prefix 'trunk.')."""
    path = tmp_path / "r18.pth"
    if layout == "plain":
        torch.save(r18_state, path)
    elif layout == "state_dict_backbone_prefix":
        torch.save({"state_dict": {f"backbone.{k}": v for k, v in r18_state.items()}, "epoch": 3}, path)
    else:
        src = ResNet18(out_channels=16, num_levels=2)
        src.trunk.load_state_dict({k: r18_state[k] for k in src.trunk.state_dict()})
        torch.save(src.state_dict(), path)
    net = ResNet18(pretrained=str(path), out_channels=16, num_levels=2)
    assert _trunk_equal(net, r18_state)


def test_truncated_trunk_ignores_unused_stages(tmp_path: Path, r18_state: dict[str, torch.Tensor]) -> None:
    """A full checkpoint (with layer4 and fc) loads into a max_stride=16 trunk."""
    path = tmp_path / "full.pth"
    torch.save(r18_state, path)
    net = ResNet18(pretrained=str(path), num_levels=1, max_stride=16, out_channels=8)
    assert _trunk_equal(net, r18_state)


def test_missing_checkpoint_is_a_one_line_config_error(tmp_path: Path) -> None:
    """A pretrained path that does not exist is a ConfigError naming it (nothing is downloaded)."""
    path = tmp_path / "nope.pth"
    with pytest.raises(ConfigError) as info:
        ResNet18(pretrained=str(path))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("damage", "needle"),
    [
        ("extra", r"unexpected keys layer1\.0\.conv3\.weight"),  # what a ResNet-50 checkpoint has
        ("missing", r"missing keys layer2\.0\.conv1\.weight"),
        ("shape", r"shape mismatch bn1\.weight \(3,\) vs \(64,\)"),
        ("junk", r"no ResNet stem"),
    ],
)
def test_mismatched_checkpoints_name_path_and_keys(
    tmp_path: Path, r18_state: dict[str, torch.Tensor], damage: str, needle: str
) -> None:
    """A checkpoint with a foreign key (as a ResNet-50 one has), a key removed, a wrongly shaped tensor,
    or no ResNet at all raises a one-line ConfigError naming the path and the first bad key."""
    state = dict(r18_state)
    if damage == "extra":
        state["layer1.0.conv3.weight"] = torch.ones(256, 64, 1, 1)
    elif damage == "missing":
        del state["layer2.0.conv1.weight"]
    elif damage == "shape":
        state["bn1.weight"] = torch.ones(3)
    else:
        state = {"head.weight": torch.ones(2)}
    path = tmp_path / f"{damage}.pth"
    torch.save(state, path)
    with pytest.raises(ConfigError, match=needle) as info:
        ResNet18(pretrained=str(path))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_frozen_stages_and_norm_eval(tmp_path: Path, r18_state: dict[str, torch.Tensor]) -> None:
    """With a loaded checkpoint, frozen_stages=1 fixes the stem and layer1 (no grad, BN stats unchanged
    by a training forward); layer2 still trains; norm_eval keeps every trunk BN in eval mode after .train()."""
    path = tmp_path / "r18.pth"
    torch.save(r18_state, path)
    net = ResNet18(pretrained=str(path), out_channels=8, num_levels=1, frozen_stages=1)
    net.train()
    assert not any(p.requires_grad for p in net.trunk.conv1.parameters())
    assert not any(p.requires_grad for p in net.trunk.layer1.parameters())
    assert all(p.requires_grad for p in net.trunk.layer2.parameters())
    before = net.trunk.layer1[0].bn1.running_mean.clone()
    before2 = net.trunk.layer2[0].bn1.running_mean.clone()
    net(torch.randn(2, 3, 64, 64) * 3 + 1)
    assert torch.equal(net.trunk.layer1[0].bn1.running_mean, before)
    assert not torch.equal(net.trunk.layer2[0].bn1.running_mean, before2)

    ne = ResNet18(pretrained=str(path), out_channels=8, num_levels=1, norm_eval=True).train()
    bns = [m for m in ne.trunk.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and not any(m.training for m in bns)
    assert ne.lateral.training


@pytest.mark.parametrize(
    ("frozen_stages", "norm_eval", "needles"),
    [
        (0, False, ["model.backbone.frozen_stages=0 freezes the stem,", "(model.backbone.frozen_stages=-1)"]),
        (1, False, ["model.backbone.frozen_stages=1 freezes the stem and layer1,", "(model.backbone.frozen_stages=-1)"]),
        (-1, True, ["model.backbone.norm_eval=true", "(model.backbone.norm_eval=false)"]),
        (3, True, ["frozen_stages=3 freezes the stem and layer1..layer3 and model.backbone.norm_eval=true",
                   "(model.backbone.frozen_stages=-1 model.backbone.norm_eval=false)"]),
    ],
    ids=["stem", "stem-and-layer1", "norm-eval", "both"],
)
def test_freezing_random_weights_is_a_config_error(frozen_stages: int, norm_eval: bool, needles: list[str]) -> None:
    """frozen_stages >= 0 or norm_eval with pretrained=None is a one-line ConfigError at construction
    (directly and through the registry): it names the option, says why (frozen random weights never
    learn) and both fixes, a checkpoint or nothing frozen."""
    for build in (
        lambda: ResNet18(out_channels=8, num_levels=1, frozen_stages=frozen_stages, norm_eval=norm_eval),
        lambda: registry.build("backbone", {"name": "resnet50", "frozen_stages": frozen_stages, "norm_eval": norm_eval}),
    ):
        with pytest.raises(ConfigError) as info:
            build()
        msg = str(info.value)
        assert "\n" not in msg and "frozen random weights never learn" in msg, msg
        assert "model.backbone.pretrained=PATH" in msg, msg
        for needle in needles:
            assert needle in msg, msg


def test_a_missing_torchvision_file_says_how_to_fetch_it(tmp_path: Path) -> None:
    """A pretrained path naming torchvision's ImageNet ResNet-50 file that is not there (as
    experiment=paper_r50 names it) is one line with the path, the command that fetches that file
    into torch.hub's cache, and the overrides that train from scratch, also when the model is built
    outside training (pipkit bench)."""
    path = tmp_path / "hub" / "checkpoints" / "resnet50-0676ba61.pth"
    with pytest.raises(ConfigError) as info:
        ResNet50(pretrained=str(path), frozen_stages=1, norm_eval=True)
    msg = str(info.value)
    assert "\n" not in msg and f"expected at {path}," in msg, msg
    assert "python -c \"import torchvision; torchvision.models.resnet50(weights='IMAGENET1K_V1')\"" in msg, msg
    assert msg.endswith(f"or train from scratch on purpose with {FROM_SCRATCH_OVERRIDES}"), msg
    assert "model.backbone.pretrained=null" in FROM_SCRATCH_OVERRIDES


def test_lite_stages_follow_max_stride_and_widths() -> None:
    """resnet_lite builds one stage per stride up to max_stride, of the given widths and block count,
    and the neck reads the last num_levels of them."""
    net = ResNetLite(out_channels=16, num_levels=2, max_stride=16, stage_channels=[8, 12, 20, 40], blocks_per_stage=2)
    assert len(net.stages) == 3 and [len(s) for s in net.stages] == [2, 2, 2]
    assert [s[-1].bn2.num_features for s in net.stages] == [8, 12, 20]
    assert [c.in_channels for c in net.lateral] == [12, 20]
    with torch.no_grad():
        out = net(torch.randn(1, 3, 32, 48))
    assert [tuple(o.shape) for o in out] == [(1, 16, 4, 6), (1, 16, 2, 3)]


def test_lite_bad_widths_name_the_option() -> None:
    """Too few or non-positive stage widths, or no blocks, fail when built with the option named."""
    with pytest.raises(ValueError, match="stage_channels needs 3"):
        ResNetLite(max_stride=16, stage_channels=[8, 16])
    with pytest.raises(ValueError, match="stage_channels"):
        ResNetLite(max_stride=8, stage_channels=[8, 0])
    with pytest.raises(ValueError, match="blocks_per_stage"):
        ResNetLite(blocks_per_stage=0)
    with pytest.raises(ConfigError, match="max_stride"):
        ResNetLite(max_stride=64)


@pytest.mark.parametrize("name", ["resnet18", "resnet50", "resnet_lite"])
def test_config_keys_are_the_constructor_arguments(name: str) -> None:
    """conf/model/backbone/<name>.yaml has exactly the constructor's arguments, and builds as shipped
    through the registry (nothing frozen without a checkpoint) with out_channels interpolated from
    model.embed_dims."""
    cfg = compose("train", [f"model/backbone={name}", "model.embed_dims=32"])
    node = OmegaConf.to_container(cfg.model.backbone, resolve=True)
    cls = {"resnet18": ResNet18, "resnet50": ResNet50, "resnet_lite": ResNetLite}[name]
    params = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    assert sorted(k for k in node if k != "name") == sorted(params)
    net = registry.build("backbone", node)
    assert isinstance(net, cls) and net.out_channels == 32 and len(net.strides) == node["num_levels"]


def test_a_checkpoint_rebuilds_without_the_pretrained_file_it_names(tmp_path: Path) -> None:
    """A model trained from a pretrained ResNet-18 file with frozen stages, saved as a pipkit checkpoint, loads
    for eval / predict (PIPModule.load_from_checkpoint) and bench / viz (load_checkpoint_model) after that file
    is gone (a checkpoint trained on another machine): the trunk holds the checkpoint's weights. Built from
    its config outside a checkpoint load, the same backbone still needs the file."""
    import lightning as L

    from pipkit.commands.build import build_module
    from pipkit.commands.checkpoint import load_checkpoint_model, load_module
    from pipkit.errors import ConfigError
    from pipkit.training.module import PIPModule

    weights = tmp_path / "resnet18-f37072fd.pth"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), weights)
    backbone = ["model/backbone=resnet18", f"model.backbone.pretrained={weights}", "model.backbone.frozen_stages=1",
                "model.backbone.num_levels=2", "model.backbone.max_stride=16", "model.backbone.out_channels=64"]
    module = build_module(compose("train", ["experiment=demo", *backbone]))
    with torch.no_grad():
        module.model.backbone.trunk.conv1.weight.add_(1.0)  # "trained": no longer the pretrained file's weights
    ckpt = tmp_path / "trained.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": L.__version__}, ckpt)
    weights.unlink()
    trained = module.model.backbone.trunk.conv1.weight
    loaded = load_module(PIPModule, str(ckpt))
    assert torch.equal(loaded.model.backbone.trunk.conv1.weight, trained)
    model, _, _ = load_checkpoint_model(str(ckpt))
    assert torch.equal(model.backbone.trunk.conv1.weight, trained)
    assert not any(p.requires_grad for p in model.backbone.trunk.conv1.parameters())  # its frozen stem stays frozen
    with pytest.raises(ConfigError, match="resnet18-f37072fd.pth"):
        build_module(compose("train", ["experiment=demo", *backbone]))
