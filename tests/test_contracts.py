"""Every registered component builds from its default config and keeps its kind's contract.

Parametrized over the registry itself: a new built-in (or installed plugin) entry is tested
here without a new test. Built-ins must ship ``conf/model/<kind>/<name>.yaml`` (the det head's
parts: ``conf/model/det_head/<part>/<name>.yaml``); the contract of each kind is the docstring
of its base class in :mod:`pipkit.bases`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch
from omegaconf import OmegaConf

from pipkit import registry
from pipkit.config import compose, config_root
from pipkit.geometry import rig_img_from_ego
from pipkit.models.output import MotionContext

B, T_H, N_V, H, W = 1, 2, 6, 64, 112
C, N_A, K, T_F = 32, 5, 3, 12
BEV_SHAPE, BEV_RANGE = (16, 16), (-32.0, 32.0, -32.0, 32.0)
N_I, N_P = 4, 8
SMALL = [
    "experiment=demo", f"data.image_size=[{H},{W}]", f"data.num_history_frames={T_H}", f"model.embed_dims={C}",
    f"model.num_agent_queries={N_A}", f"model.num_modes={K}", f"model.bev_encoder.bev_shape=[{BEV_SHAPE[0]},{BEV_SHAPE[1]}]",
    f"model.map_head.num_instances={N_I}", f"model.map_head.num_points={N_P}", "model.num_heads=4",
]
MODEL_KINDS = ("backbone", "bev_encoder", "det_head", "det_query_init", "det_velocity", "map_head", "map_encoder",
               "map_filter", "traj_decoder")
PART_GROUPS = {"det_query_init": "det_head/queries", "det_velocity": "det_head/velocity"}
"""The kinds whose config nodes are parts of another component's: their config group."""


def _entries() -> list[tuple[str, str]]:
    return [(e.kind, e.name) for e in registry.entries() if e.kind in MODEL_KINDS]


pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(kind: str, name: str):
    return compose("train", [*SMALL, f"model/{PART_GROUPS.get(kind, kind)}={name}"])


def _node(cfg, kind: str):
    """The kind's config node in the composed tree (``model.det_head.queries`` for a det_query_init)."""
    return OmegaConf.select(cfg.model, PART_GROUPS.get(kind, kind).replace("/", "."))


def _check_backbone(obj, cfg) -> None:
    feats = obj(torch.randn(2, 3, H, W))
    assert isinstance(feats, list) and len(feats) == len(obj.strides) >= 1
    for f, s in zip(feats, obj.strides, strict=True):
        assert f.shape[:2] == (2, obj.out_channels) and abs(f.shape[2] - H / s) < 1 and abs(f.shape[3] - W / s) < 1


def _backbone_feats(cfg) -> list[torch.Tensor]:
    backbone = registry.build("backbone", cfg.model.backbone)
    with torch.no_grad():
        feats = backbone(torch.randn(B * T_H * N_V, 3, H, W))
    return [f.view(B, T_H, N_V, *f.shape[1:]) for f in feats]


def _check_bev_encoder(obj, cfg) -> None:
    img_from_ego = torch.from_numpy(rig_img_from_ego((H, W))).float().expand(B, T_H, N_V, 4, 4)
    ego_from_past = torch.eye(4).expand(B, T_H, 4, 4)
    bev = obj(_backbone_feats(cfg), img_from_ego, ego_from_past, (H, W))
    assert bev.shape == (B, obj.bev_channels, *obj.bev_shape) and obj.bev_channels == C
    assert len(obj.bev_range_m) == 4 and torch.isfinite(bev).all()


def _check_det_head(obj, cfg) -> None:
    out = obj(torch.randn(B, C, *BEV_SHAPE))
    layers = out["det_logits"].shape[0]
    assert out["det_logits"].shape == (layers, B, N_A, 10) and out["det_boxes"].shape == (layers, B, N_A, 10)
    assert out["agent_queries"].shape == (B, N_A, C) and torch.isfinite(out["det_boxes"]).all()


def _check_det_query_init(obj, cfg) -> None:
    obj.check_bev_shape(BEV_SHAPE)
    obj.reset_parameters()
    start = obj(torch.randn(B, C, *BEV_SHAPE), False)
    assert start.pos_embed.shape == start.content.shape == (B, N_A, C)
    assert start.reference_uv.shape == (B, N_A, 2) and ((start.reference_uv >= 0) & (start.reference_uv <= 1)).all()
    if start.heatmap is not None:
        assert start.heatmap.shape[:2] == (B, 10) and start.peak_scores.shape in ((B, N_A), (B, N_A, 10))
    assert obj.num_aux_queries >= 0 and obj.aux_repeat >= 1


def _check_det_velocity(obj, cfg) -> None:
    bev = torch.randn(B, C, *BEV_SHAPE)
    history = torch.randn(B, C, *BEV_SHAPE) if obj.needs_history_bev else None
    velocity = obj(bev, history)
    if velocity.velocity_mps is not None:
        assert velocity.velocity_mps.shape == (B, 2, *BEV_SHAPE) and torch.isfinite(velocity.velocity_mps).all()
    assert not obj.from_map or velocity.velocity_mps is not None
    if velocity.shift_logits is not None:
        assert obj.shift_window is not None and velocity.shift_logits.shape == (
            B, (2 * obj.shift_window.radius + 1) ** 2, *BEV_SHAPE)
    from pipkit.models.heads.det_velocity import PreviousDetections

    boxes = torch.randn(B, N_A, 10)
    refined = obj.refine(boxes, history, lambda _: PreviousDetections(torch.randn(B, 3, 2), torch.rand(B, 3)))
    assert refined.shape == boxes.shape and torch.equal(refined[..., :8], boxes[..., :8])


def _check_map_head(obj, cfg) -> None:
    obj.eval()
    out = obj(torch.randn(B, C, *BEV_SHAPE))
    layers = out["map_logits"].shape[0]
    assert out["map_logits"].shape == (layers, B, N_I, 3)
    assert out["map_pts"].shape == (layers, B, N_I, N_P, 2) and out["map_point_feats"].shape == (B, N_I, N_P, C)
    assert torch.isfinite(out["map_pts"]).all()


def _check_map_encoder(obj, cfg) -> None:
    feats_c = int(cfg.model.map_encoder.get("in_point_feats", 0) or 0)
    feats = torch.randn(B, N_I, N_P, feats_c) if feats_c else None
    out = obj(torch.randn(B, N_I, N_P, 2) * 10, feats)
    assert out.shape == (B, N_I, C) and torch.isfinite(out).all()


def _check_map_filter(obj, cfg) -> None:
    mask = obj(torch.rand(B, N_I), torch.rand(B, N_A, N_I) * 40)
    assert mask.shape == (B, N_A, N_I) and mask.dtype == torch.bool


def _check_traj_decoder(obj, cfg) -> None:
    obj.eval()
    context = MotionContext(agent_xy=torch.randn(B, N_A, 2) * 5, map_pts=torch.randn(B, N_I, N_P, 2) * 10,
                            map_mask=torch.rand(B, N_A, N_I) > 0.5, map_scores=torch.rand(B, N_I))
    for ctx in (context, None):
        out = obj(torch.randn(B, N_A, K, 2 * C), ctx)
        assert out["traj"].shape == (B, N_A, K, T_F, 2) and out["mode_logits"].shape == (B, N_A, K)
        assert torch.isfinite(out["traj"]).all()
    terms = tuple(getattr(obj, "loss_terms", ()))
    assert set(terms) <= set(getattr(obj, "default_loss_weights", {})), "every own loss term needs a default weight"


CHECKS: dict[str, Callable] = {
    "backbone": _check_backbone, "bev_encoder": _check_bev_encoder, "det_head": _check_det_head,
    "det_query_init": _check_det_query_init, "det_velocity": _check_det_velocity, "map_head": _check_map_head, "map_encoder": _check_map_encoder, "map_filter": _check_map_filter,
    "traj_decoder": _check_traj_decoder,
}
EXTRA: dict[str, dict] = {
    "det_head": {"bev_range_m": BEV_RANGE},
    "det_query_init": {"embed_dims": C, "num_queries": N_A, "num_classes": 10},
    "det_velocity": {"embed_dims": C, "bev_range_m": BEV_RANGE},
    "map_head": {"bev_range_m": BEV_RANGE, "map_range_m": (-30.0, 30.0, -15.0, 15.0)},
}


def test_every_kind_has_a_contract_check() -> None:
    """The model kinds of the registry are exactly those this file checks (a new kind needs a check)."""
    assert set(MODEL_KINDS) == set(CHECKS) == set(registry.KINDS) - {"dataset"}


@pytest.mark.parametrize(("kind", "name"), _entries(), ids=[f"{k}-{n}" for k, n in _entries()])
def test_component_builds_from_its_config_and_keeps_the_contract(kind: str, name: str) -> None:
    """The entry's conf/model/<kind>/<name>.yaml builds it through the registry, and its outputs have the
    shapes its kind's contract names."""
    entry = registry.get(kind, name)
    if entry.distribution is None:
        group = PART_GROUPS.get(kind, kind)
        assert (config_root() / "model" / group / f"{name}.yaml").is_file(), f"built-in {kind} '{name}' has no config"
    torch.manual_seed(0)
    cfg = _cfg(kind, name)
    obj = registry.build(kind, _node(cfg, kind), **EXTRA.get(kind, {}))
    assert isinstance(obj, registry.KINDS[kind].base)
    with torch.no_grad():
        CHECKS[kind](obj, cfg)


def test_dataset_entries_keep_the_sample_contract(tiny_synth_root, tmp_path) -> None:
    """Every dataset entry builds on the tiny world's index and returns Samples with the documented shapes."""
    from pipkit.data.index import IndexConfig, build_index, load_index

    index = load_index(build_index(IndexConfig(root=str(tiny_synth_root), num_history_frames=T_H), tmp_path)[0])
    for entry in registry.entries("dataset"):
        ds = registry.build("dataset", {"name": entry.name}, index=index, split="val", image_size=(H, W))
        sample = ds[0]
        assert len(ds) > 0 and sample.imgs.shape == (T_H, N_V, 3, H, W)
        assert sample.img_from_ego.shape == (T_H, N_V, 4, 4) and sample.ego_from_past.shape == (T_H, 4, 4)
        m = sample.gt_boxes.shape[0]
        assert sample.gt_boxes.shape == (m, 9) and sample.gt_future.shape == (m, T_F, 2)
        assert sample.gt_future_valid.shape == (m, T_F) and sample.gt_labels.shape == (m,)
        assert sample.gt_map_pts.dim() == 3 and sample.gt_map_pts.shape[-1] == 2
        assert math.isfinite(float(sample.imgs.float().mean()))
