"""Image backbones: torchvision ResNets (never downloaded) with a small FPN-style neck.

``resnet18`` and ``resnet50`` are registered :class:`pipkit.bases.Backbone` entries. The
trunk is a torchvision ResNet built with ``weights=None``; ``pretrained`` names a *local*
checkpoint (a torchvision-style state_dict, or a dict holding one under ``'state_dict'``)
loaded into the trunk. The neck turns the last ``num_levels`` ResNet stages up to
``max_stride`` into ``out_channels``-channel maps, finest first, with a top-down pathway:

    strides = (max_stride / 2**(num_levels - 1), ..., max_stride)   e.g. (8, 16, 32)

Stages coarser than ``max_stride`` are not built (``max_stride=16`` drops ``layer4``,
about a quarter of ResNet-18's compute).

The paper: "We adopt ResNet50 pretrained on ImageNet." ``experiment=paper_r50`` names torchvision's
ImageNet ResNet-50 file where torch.hub keeps it (``${torch_hub_checkpoint:resnet50-0676ba61.pth}``,
``$TORCH_HOME/hub/checkpoints``); a missing torchvision file is one line that says where it is
expected, the command that fetches it and the overrides that train from scratch
(:func:`missing_checkpoint_message`), checked before training starts by
:func:`check_backbone_weights`. ``frozen_stages`` and ``norm_eval`` keep loaded weights fixed, so
either of them without a checkpoint is refused (:func:`check_weight_options`): frozen random weights
never learn.
"""

from __future__ import annotations

import contextvars
import inspect
import re
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from pipkit.bases import Backbone
from pipkit.errors import ConfigError
from pipkit.registry import register
from pipkit.validation import check_choice

STAGE_STRIDES: dict[str, int] = {"layer1": 4, "layer2": 8, "layer3": 16, "layer4": 32}
"""Output stride of each ResNet stage."""

FROM_SCRATCH_OVERRIDES = "model.backbone.pretrained=null model.backbone.frozen_stages=-1 model.backbone.norm_eval=false"
"""The overrides that train a ResNet trunk from random weights on purpose (nothing frozen)."""


class ResNetFPN(Backbone):
    """A torchvision ResNet trunk and an FPN-style neck.

    ``forward(imgs (N, 3, H, W)) -> [(N, out_channels, H / s, W / s) for s in strides]``,
    finest first (sizes rounded up as the strided convolutions do), N = B * T_h * N_v.

    Args:
        depth: 18, 34, 50 or 101 (a torchvision ``resnet<depth>``).
        pretrained: local checkpoint path for the trunk, or None (random init).
        out_channels: C of every output level (the BEV encoder's ``embed_dims``).
        num_levels: number of output maps (1 to 4).
        max_stride: stride of the coarsest output, 16 or 32 (4 or 8 also allowed).
        frozen_stages: -1 freezes nothing; 0 the stem; k >= 1 the stem and layer1..layer k
            (no gradients, BatchNorm statistics fixed). Only with ``pretrained``: frozen random
            weights never learn, so ``frozen_stages >= 0`` without a checkpoint is a ConfigError.
        norm_eval: keep every trunk BatchNorm in eval mode while training (the usual setting
            with a pretrained trunk and small per-GPU batches). Only with ``pretrained``, as
            ``frozen_stages``: without a checkpoint it would fix the statistics at their
            initial values (mean 0, variance 1), never measured on an image.
    """

    def __init__(
        self,
        depth: int = 18,
        pretrained: str | None = None,
        out_channels: int = 256,
        num_levels: int = 3,
        max_stride: int = 32,
        frozen_stages: int = -1,
        norm_eval: bool = False,
    ) -> None:
        super().__init__()
        self.depth = int(depth)
        self.strides = _level_strides(int(num_levels), int(max_stride))
        self.out_channels = int(out_channels)
        self.num_levels = len(self.strides)
        self.frozen_stages = int(frozen_stages)
        self.norm_eval = bool(norm_eval)
        check_weight_options(pretrained, self.frozen_stages, self.norm_eval)
        factory = getattr(torchvision.models, f"resnet{self.depth}", None)
        if factory is None or self.depth not in (18, 34, 50, 101, 152):
            raise ConfigError(f"backbone depth {depth} is not a torchvision ResNet (18, 34, 50, 101, 152)")
        full = factory(weights=None)
        self._full_keys = {k: tuple(v.shape) for k, v in full.state_dict().items()}
        last = max(i for i, s in enumerate(STAGE_STRIDES.values(), start=1) if s <= max_stride)
        self.stage_names = [f"layer{i}" for i in range(1, last + 1)]
        self.trunk = nn.Module()  # the ResNet up to the coarsest stage used; keys as torchvision's
        for name in ("conv1", "bn1", "relu", "maxpool", *self.stage_names):
            setattr(self.trunk, name, getattr(full, name))
        del full
        used = self.stage_names[-self.num_levels :]
        in_channels = [_stage_channels(getattr(self.trunk, n)) for n in used]
        self.used_stages = used
        self.lateral, self.smooth = _fpn_neck(in_channels, self.out_channels)
        self.pretrained = pretrained
        if pretrained is not None and not _CHECKPOINT_WEIGHTS.get():
            load_trunk_checkpoint(self.trunk, pretrained, self._full_keys)
        self._freeze()  # frozen_stages >= 0 only with loaded weights (check_weight_options)

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages < 0:
            return []
        mods: list[nn.Module] = [self.trunk.conv1, self.trunk.bn1]
        for i in range(1, min(self.frozen_stages, len(self.stage_names)) + 1):
            mods.append(getattr(self.trunk, f"layer{i}"))
        return mods

    def _freeze(self) -> None:
        for mod in self._frozen_modules():
            mod.eval()
            for p in mod.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> ResNetFPN:
        """Set train/eval mode, keeping frozen stages (and, with ``norm_eval``, all BN) in eval."""
        super().train(mode)
        if mode:
            for mod in self._frozen_modules():
                mod.eval()
            if self.norm_eval:
                for mod in self.trunk.modules():
                    if isinstance(mod, nn.modules.batchnorm._BatchNorm):
                        mod.eval()
        return self

    def forward(self, imgs: torch.Tensor) -> list[torch.Tensor]:
        """``imgs (N, 3, H, W)`` -> list of ``(N, out_channels, h_l, w_l)``, finest first."""
        if imgs.dim() != 4 or imgs.shape[1] != 3:
            raise ValueError(f"backbone expects images (N, 3, H, W), got {tuple(imgs.shape)}")
        t = self.trunk
        x = t.maxpool(t.relu(t.bn1(t.conv1(imgs))))
        stage_out: dict[str, torch.Tensor] = {}
        for name in self.stage_names:
            x = getattr(t, name)(x)
            stage_out[name] = x
        return _fpn_top_down(self.lateral, self.smooth, [stage_out[n] for n in self.used_stages])


def _fpn_neck(in_channels: list[int], out_channels: int) -> tuple[nn.ModuleList, nn.ModuleList]:
    """The neck's 1x1 lateral and 3x3 smoothing convolutions, one pair per used stage."""
    lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
    smooth = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
    for conv in [*lateral, *smooth]:
        nn.init.xavier_uniform_(conv.weight)
        nn.init.zeros_(conv.bias)
    return lateral, smooth


def _fpn_top_down(lateral: nn.ModuleList, smooth: nn.ModuleList, stage_feats: list[torch.Tensor]) -> list[torch.Tensor]:
    """Stage maps (finest first) -> ``out_channels`` maps with the coarse levels added top-down."""
    laterals = [conv(x) for conv, x in zip(lateral, stage_feats, strict=True)]
    for i in range(len(laterals) - 2, -1, -1):  # top-down: coarse -> fine
        up = F.interpolate(laterals[i + 1], size=laterals[i].shape[-2:], mode="nearest")
        laterals[i] = laterals[i] + up
    return [conv(x) for conv, x in zip(smooth, laterals, strict=True)]


def _level_strides(num_levels: int, max_stride: int) -> tuple[int, ...]:
    check_choice("backbone max_stride", max_stride, sorted(STAGE_STRIDES.values()), error=ConfigError)
    strides = tuple(max_stride // 2**k for k in range(num_levels - 1, -1, -1))
    if num_levels < 1 or strides[0] < 4:
        raise ConfigError(
            f"backbone num_levels={num_levels} with max_stride={max_stride} needs strides below 4 "
            "(ResNet stages have strides 4, 8, 16, 32)"
        )
    return strides


def _stage_channels(stage: nn.Sequential) -> int:
    block = stage[-1]
    last_bn = block.bn3 if hasattr(block, "bn3") else block.bn2
    return int(last_bn.num_features)


# --------------------------------------------------------------------------- checkpoints
_CHECKPOINT_WEIGHTS: contextvars.ContextVar[bool] = contextvars.ContextVar("pipkit_checkpoint_weights", default=False)


@contextmanager
def weights_from_checkpoint() -> Iterator[None]:
    """Inside it, a ResNet trunk built from its config reads no ``pretrained`` file: the model is being
    rebuilt from a pipkit checkpoint whose weights replace the trunk's right after (``eval``, ``predict``,
    ``viz``, ``bench ckpt_path=``). The checkpoint's config names the file on the machine it was trained
    on, which need not exist here; its frozen stages hold trained weights, so freezing them is no error."""
    token = _CHECKPOINT_WEIGHTS.set(True)
    try:
        yield
    finally:
        _CHECKPOINT_WEIGHTS.reset(token)


def _frozen_part(frozen_stages: int) -> str:
    """What ``frozen_stages`` freezes, in words."""
    if frozen_stages == 0:
        return "the stem"
    return "the stem and layer1" if frozen_stages == 1 else f"the stem and layer1..layer{frozen_stages}"


def check_weight_options(pretrained: str | Path | None, frozen_stages: int, norm_eval: bool) -> None:
    """ConfigError when ``frozen_stages >= 0`` or ``norm_eval`` would keep random weights fixed.

    Both options keep what a checkpoint brought (its weights, its BatchNorm statistics) as it is;
    with ``pretrained=None`` there is nothing to keep, and frozen random weights never learn. The
    message names the options and both ways out: a checkpoint, or nothing frozen.
    """
    if pretrained is not None or _CHECKPOINT_WEIGHTS.get():
        return
    frozen, fixes = [], []
    if frozen_stages >= 0:
        frozen.append(f"model.backbone.frozen_stages={frozen_stages} freezes {_frozen_part(frozen_stages)}")
        fixes.append("model.backbone.frozen_stages=-1")
    if norm_eval:
        frozen.append("model.backbone.norm_eval=true fixes every trunk BatchNorm's statistics")
        fixes.append("model.backbone.norm_eval=false")
    if frozen:
        raise ConfigError(
            f"{' and '.join(frozen)}, but model.backbone.pretrained=null loads no weights: frozen random weights "
            f"never learn; give a checkpoint (model.backbone.pretrained=PATH) or freeze nothing ({' '.join(fixes)})"
        )


def torchvision_weights(filename: str) -> tuple[str, str] | None:
    """``(builder, weights)`` of the torchvision ResNet weights stored as ``filename`` in torch.hub's
    cache, e.g. ``('resnet50', 'IMAGENET1K_V1')`` for ``resnet50-0676ba61.pth``; None for any other name."""
    for depth in (18, 34, 50, 101, 152):
        builder = f"resnet{depth}"
        for weights in torchvision.models.get_model_weights(builder):
            if weights.url.rsplit("/", 1)[-1] == filename:
                return builder, weights.name
    return None


def missing_checkpoint_message(path: Path) -> str:
    """The one line for a ``pretrained`` file that is not there.

    For a file of torchvision's ImageNet weights (as ``experiment=paper_r50`` names) it says where the
    file is expected, the command that fetches it into torch.hub's cache on a machine with a network,
    and the overrides that train from scratch on purpose; pipkit itself never downloads.
    """
    known = torchvision_weights(path.name)
    if known is None:
        return f"backbone pretrained checkpoint {path}: no such file (nothing is ever downloaded)"
    builder, weights = known
    fetch = f"python -c \"import torchvision; torchvision.models.{builder}(weights='{weights}')\""
    return (
        f"model.backbone.pretrained: torchvision's ImageNet {builder} weights ({weights}) are expected at {path}, "
        f"which does not exist, and pipkit never downloads; fetch them on a machine with a network with {fetch} "
        f"(it writes $TORCH_HOME/hub/checkpoints/{path.name}, TORCH_HOME defaulting to ~/.cache/torch), "
        f"or train from scratch on purpose with {FROM_SCRATCH_OVERRIDES}"
    )


def check_backbone_weights(node: Mapping[str, Any] | None) -> None:
    """Before training starts: a ResNet trunk's ``pretrained`` file exists and nothing random is frozen.

    ``node`` is the ``model.backbone`` config. For a registered :class:`ResNetFPN` backbone this
    raises, without building it (no data read, Lightning not imported), the ConfigErrors its
    constructor would raise later: :func:`check_weight_options`, and
    :func:`missing_checkpoint_message` for a ``pretrained`` path that is not a file. Other backbones
    pass; their constructors check their own arguments.
    """
    if node is None or "name" not in node:
        return
    from pipkit import registry

    factory = registry.get("backbone", str(node["name"])).factory
    if not (isinstance(factory, type) and issubclass(factory, ResNetFPN)):
        return
    defaults = {k: p.default for k, p in inspect.signature(factory).parameters.items()}
    values = {k: node[k] if k in node else defaults.get(k) for k in ("pretrained", "frozen_stages", "norm_eval")}
    try:
        frozen_stages = int(values["frozen_stages"])
    except (TypeError, ValueError):
        return  # not an integer: the constructor names it when the model is built
    check_weight_options(values["pretrained"], frozen_stages, bool(values["norm_eval"]))
    if values["pretrained"] is not None:
        path = Path(str(values["pretrained"])).expanduser()
        if not path.is_file():
            raise ConfigError(missing_checkpoint_message(path))


def _checkpoint_state_dict(path: Path) -> Mapping[str, Any]:
    if not path.is_file():
        raise ConfigError(missing_checkpoint_message(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt or not a torch file
        raise ConfigError(
            f"backbone pretrained checkpoint {path}: cannot be read ({type(exc).__name__})"
        ) from None
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ConfigError(f"backbone pretrained checkpoint {path}: not a state_dict of tensors")
    return obj


def _trunk_prefix(keys: list[str]) -> str | None:
    """The shortest prefix p with ``p + 'conv1.weight'`` a key (the ResNet stem), or None."""
    found = [k[: -len("conv1.weight")] for k in keys if re.search(r"(^|\.)conv1\.weight$", k)]
    found = [p for p in found if p + "bn1.weight" in keys]
    return min(found, key=len) if found else None


def load_trunk_checkpoint(trunk: nn.Module, path: str | Path, full_keys: dict[str, tuple[int, ...]]) -> None:
    """Load a local ResNet checkpoint into ``trunk`` (strict on what the trunk holds).

    Keys may carry a prefix (``module.``, ``backbone.``, ``model.backbone.trunk.``, ...),
    found from the stem's ``conv1.weight``. Keys of a full torchvision ResNet that the trunk
    does not use (``fc.*``, stages beyond ``max_stride``) are ignored; a missing key, an
    unknown key or a shape mismatch is a one-line :class:`ConfigError` naming the path and
    the first bad keys. Missing ``num_batches_tracked`` buffers are tolerated.
    """
    path = Path(path).expanduser()
    state = _checkpoint_state_dict(path)
    keys = list(state)
    prefix = _trunk_prefix(keys)
    if prefix is None:
        raise ConfigError(
            f"backbone pretrained checkpoint {path}: no ResNet stem ('conv1.weight', 'bn1.weight') among "
            f"its keys; first keys: {', '.join(keys[:3]) or '(none)'}"
        )
    sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    own = trunk.state_dict()
    unexpected = [k for k in sub if k not in full_keys]
    missing = [k for k in own if k not in sub and not k.endswith("num_batches_tracked")]
    shapes = [
        f"{k} {tuple(sub[k].shape)} vs {tuple(own[k].shape)}"
        for k in own
        if k in sub and tuple(sub[k].shape) != tuple(own[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing keys {', '.join(missing[:3])}")
    if unexpected:
        problems.append(f"unexpected keys {', '.join(prefix + k for k in unexpected[:3])}")
    if shapes:
        problems.append(f"shape mismatch {'; '.join(shapes[:3])}")
    if problems:
        raise ConfigError(f"backbone pretrained checkpoint {path}: {'; '.join(problems)}")
    trunk.load_state_dict({k: sub[k] for k in own if k in sub}, strict=False)


# --------------------------------------------------------------------------- registered
@register("backbone", "resnet18")
class ResNet18(ResNetFPN):
    """ResNet-18 trunk + FPN neck; see :class:`ResNetFPN` for the arguments."""

    def __init__(
        self,
        pretrained: str | None = None,
        out_channels: int = 256,
        num_levels: int = 3,
        max_stride: int = 32,
        frozen_stages: int = -1,
        norm_eval: bool = False,
    ) -> None:
        super().__init__(18, pretrained, out_channels, num_levels, max_stride, frozen_stages, norm_eval)


@register("backbone", "resnet50")
class ResNet50(ResNetFPN):
    """ResNet-50 trunk + FPN neck; see :class:`ResNetFPN` for the arguments.

    The paper's backbone: "We adopt ResNet50 pretrained on ImageNet." ``experiment=paper_r50`` loads
    torchvision's ``IMAGENET1K_V1`` weights (``resnet50-0676ba61.pth``, 76.1 % ImageNet top-1): the
    file that mmcv's ``torchvision://resnet50`` names (torchvision's ``model_urls['resnet50']``), which
    the BEVFormer and VAD R50 configs of the mmdet3d code base PIP builds on load, with
    ``frozen_stages=1`` and ``norm_eval=True``. ``IMAGENET1K_V2`` (80.9 %) comes from a later training recipe none of them used.
    """

    def __init__(
        self,
        pretrained: str | None = None,
        out_channels: int = 256,
        num_levels: int = 3,
        max_stride: int = 32,
        frozen_stages: int = -1,
        norm_eval: bool = False,
    ) -> None:
        super().__init__(50, pretrained, out_channels, num_levels, max_stride, frozen_stages, norm_eval)


@register("backbone", "resnet_lite")
class ResNetLite(Backbone):
    """A narrow residual trunk (torchvision ``BasicBlock`` stages of chosen widths) + the FPN neck.

    For CPU budgets: a 3x3 stem to stride 2, a strided 3x3 convolution to stride 4, then one
    stage per stride 4, 8, 16, 32 (up to ``max_stride``) of ``blocks_per_stage`` BasicBlocks
    with ``stage_channels`` widths. With widths (32, 64, 128) and one block each, the demo's
    backbone work per step takes about a quarter of ResNet-18's up to ``layer3``
    (``python bench/bench_backbones.py``). No pretrained weights exist for it: it always starts
    at random.

    ``forward(imgs (N, 3, H, W)) -> [(N, out_channels, H / s, W / s) for s in strides]``, as
    :class:`ResNetFPN`.

    Args:
        out_channels: C of every output level.
        num_levels: number of output maps (1 to 4).
        max_stride: stride of the coarsest output (4, 8, 16 or 32).
        stage_channels: widths of the stages at strides 4, 8, 16, 32 (at least as many as the
            stages up to ``max_stride``).
        blocks_per_stage: BasicBlocks in each stage (>= 1).
        stem_channels: width of the stride-2 stem.
    """

    def __init__(
        self,
        out_channels: int = 64,
        num_levels: int = 2,
        max_stride: int = 16,
        stage_channels: tuple[int, ...] | list[int] = (32, 64, 128, 256),
        blocks_per_stage: int = 1,
        stem_channels: int = 24,
    ) -> None:
        super().__init__()
        self.strides = _level_strides(int(num_levels), int(max_stride))
        self.out_channels, self.num_levels = int(out_channels), len(self.strides)
        num_stages = list(STAGE_STRIDES.values()).index(int(max_stride)) + 1
        widths = [int(c) for c in stage_channels]
        if len(widths) < num_stages or min(widths[:num_stages]) < 1:
            raise ValueError(
                f"stage_channels needs {num_stages} positive widths for max_stride {max_stride}, got {list(stage_channels)}"
            )
        if int(blocks_per_stage) < 1 or int(stem_channels) < 1:
            raise ValueError(
                f"blocks_per_stage and stem_channels must be >= 1, got {blocks_per_stage}, {stem_channels}"
            )
        stem = int(stem_channels)
        self.stem = nn.Sequential(
            _conv_bn_relu(3, stem, stride=2), _conv_bn_relu(stem, widths[0], stride=2)
        )
        self.stages = nn.ModuleList()
        in_c = widths[0]
        for i, width in enumerate(widths[:num_stages]):
            self.stages.append(_basic_stage(in_c, width, 1 if i == 0 else 2, int(blocks_per_stage)))
            in_c = width
        self.lateral, self.smooth = _fpn_neck(widths[num_stages - self.num_levels : num_stages], self.out_channels)

    def forward(self, imgs: torch.Tensor) -> list[torch.Tensor]:
        """``imgs (N, 3, H, W)`` -> list of ``(N, out_channels, h_l, w_l)``, finest first."""
        if imgs.dim() != 4 or imgs.shape[1] != 3:
            raise ValueError(f"backbone expects images (N, 3, H, W), got {tuple(imgs.shape)}")
        x = self.stem(imgs)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return _fpn_top_down(self.lateral, self.smooth, outs[-self.num_levels :])


def _conv_bn_relu(in_c: int, out_c: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_c, out_c, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(out_c), nn.ReLU(inplace=True)
    )


def _basic_stage(in_c: int, out_c: int, stride: int, num_blocks: int) -> nn.Sequential:
    """``num_blocks`` torchvision BasicBlocks, the first with ``stride`` and a 1x1 projection if needed."""
    down = None
    if stride != 1 or in_c != out_c:
        down = nn.Sequential(nn.Conv2d(in_c, out_c, 1, stride=stride, bias=False), nn.BatchNorm2d(out_c))
    blocks = [torchvision.models.resnet.BasicBlock(in_c, out_c, stride=stride, downsample=down)]
    blocks += [torchvision.models.resnet.BasicBlock(out_c, out_c) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


__all__ = [
    "FROM_SCRATCH_OVERRIDES",
    "STAGE_STRIDES",
    "ResNet18",
    "ResNet50",
    "ResNetFPN",
    "ResNetLite",
    "check_backbone_weights",
    "check_weight_options",
    "load_trunk_checkpoint",
    "weights_from_checkpoint",
    "missing_checkpoint_message",
    "torchvision_weights",
]
