"""The map heads beside maptr (issue 7): maptr_decoupled (MapTRv2-style decoupled self-attention with
one-to-many auxiliary queries) and instance (one query per element): contract, aux exactness, the
one-to-many MapLoss term, attention cost, overfit, and training inside the full PIP model."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from pipkit.bases import MapHead
from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import collate_samples
from pipkit.losses.det_map import MapLoss
from pipkit.models.heads.map import MapTRHead
from pipkit.models.heads.map_decoupled import MapTRDecoupledHead
from pipkit.models.heads.map_instance import InstanceMapHead
from pipkit.registry import build
from test_pip import TINY, sample

BEV_RANGE = (-32.0, 32.0, -16.0, 16.0)  # not square: x and y must not be swapped
MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)
C = 32
NEW_HEADS = ("maptr_decoupled", "instance")


pytestmark = pytest.mark.usefixtures("one_thread")


def small(cls: type[nn.Module], **kw) -> nn.Module:
    args = dict(embed_dims=C, num_instances=6, num_points=5, num_layers=2, num_heads=4, num_cross_points=2,
                bev_range_m=BEV_RANGE, map_range_m=MAP_RANGE, dropout=0.0)
    args.update(kw)
    return cls(**args)


def map_gt() -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """One sample: a divider along x and a closed crossing."""
    line = torch.stack([torch.linspace(-20, 20, 7), torch.full((7,), 4.0)], -1)
    ring = torch.tensor([[0.0, -8.0], [6.0, -8.0], [6.0, -3.0], [0.0, -3.0], [0.0, -8.0], [0.0, -8.0], [0.0, -8.0]])
    return [torch.stack([line, ring])], [torch.tensor([0, 1])]


@pytest.mark.parametrize("name", NEW_HEADS)
def test_head_from_config_follows_the_map_head_contract(name: str) -> None:
    """model/map_head=<name> composes (with the demo's overrides) and builds through the registry; eval
    outputs are per-layer (L, B, N_I, 3) logits, (L, B, N_I, N_P, 2) finite points inside map_range_m and
    (B, N_I, N_P, C) point features, and (the demo's bev_segmentation) (B, 3, H_bev, W_bev) segmentation
    logits, nothing else."""
    cfg = compose("train", ["experiment=demo", f"model/map_head={name}", "model.embed_dims=32",
                            "model.map_head.num_instances=5", "model.map_head.num_points=4"])
    head = build("map_head", cfg.model.map_head, bev_range_m=BEV_RANGE, map_range_m=list(cfg.data.map_range_m))
    assert isinstance(head, MapHead) and head.num_instances == 5 and head.num_points == 4
    head.eval()
    out = head(torch.randn(2, 32, 16, 8))
    assert set(out) == {"map_logits", "map_pts", "map_point_feats", "map_bev_seg"}
    assert out["map_bev_seg"].shape == (2, 3, 16, 8)
    assert out["map_logits"].shape == (2, 2, 5, 3)  # demo: 2 layers
    assert out["map_pts"].shape == (2, 2, 5, 4, 2)
    assert out["map_point_feats"].shape == (2, 5, 4, 32)
    pts, rng = out["map_pts"], cfg.data.map_range_m
    assert torch.isfinite(pts).all()
    assert (pts[..., 0] >= rng[0]).all() and (pts[..., 0] <= rng[1]).all()
    assert (pts[..., 1] >= rng[2]).all() and (pts[..., 1] <= rng[3]).all()


def test_aux_queries_exist_in_training_only_and_do_not_touch_the_primary_ones() -> None:
    """maptr_decoupled returns (L, B, N_aux, ...) aux predictions in train mode only; the primary outputs
    equal the eval-mode ones and those of the same weights without aux queries (dropout 0), and no
    gradient flows from the primary outputs to the aux embeddings (the group separation is exact)."""
    torch.manual_seed(0)
    head = small(MapTRDecoupledHead, num_aux_instances=9, aux_repeat=3)
    bare = small(MapTRDecoupledHead, num_aux_instances=0)
    missing, unexpected = bare.load_state_dict(head.state_dict(), strict=False)
    assert not missing and unexpected == ["aux_instance_embedding.weight"]
    bev = torch.randn(2, C, 16, 8)
    train = head.train()(bev)
    assert train["map_logits_aux"].shape == (2, 2, 9, 3) and train["map_pts_aux"].shape == (2, 2, 9, 5, 2)
    with torch.no_grad():
        evals = head.eval()(bev)
        alone = bare.train()(bev)
    assert "map_logits_aux" not in evals and "map_pts_aux" not in evals and "map_logits_aux" not in alone
    for key in ("map_logits", "map_pts", "map_point_feats"):
        assert train[key].shape == evals[key].shape
        torch.testing.assert_close(train[key], evals[key], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(train[key], alone[key], atol=1e-5, rtol=1e-5)
    (train["map_logits"].sum() + train["map_pts"].sum() + train["map_point_feats"].sum()).backward()
    assert head.aux_instance_embedding.weight.grad is None or not head.aux_instance_embedding.weight.grad.any()
    assert head.instance_embedding.weight.grad.abs().sum() > 0


def test_maploss_one_to_many_term_matches_the_repeated_gt() -> None:
    """One GT divider, aux_repeat 2, three aux queries: the exact one and the one 6 m off are matched
    (both copies of the GT), the far one is background, so map_reg grows by exactly aux_weight * (0 + 0.1) / 2
    (6 m of the 60 m x-range = 0.1, normalized by the 2 repeated GT); map_cls grows; no new keys."""
    gt = [torch.stack([torch.linspace(-10, 10, 5), torch.full((5,), 2.0)], -1)[None]]  # (1, 5, 2)
    labels = [torch.tensor([0])]
    on = gt[0][0]
    logits = torch.tensor([[[5.0, -5.0, -5.0]]])  # (B=1, N_I=1, 3): the primary query is right
    pts = on[None, None]  # (1, 1, 5, 2)
    aux_logits = torch.tensor([[[5.0, -5.0, -5.0], [-5.0, -5.0, -5.0], [4.0, -5.0, -5.0]]])  # (1, 3, 3)
    shift = torch.tensor([6.0, 0.0])
    aux_pts = torch.stack([on, on + torch.tensor([0.0, 10.0]), on + shift])[None]  # far one is 10 m off in y
    loss = MapLoss(MAP_RANGE, aux_repeat=2, aux_weight=0.5)
    base, _ = loss(logits, pts, gt, labels)
    with_aux, matches = loss(logits, pts, gt, labels, aux_logits, aux_pts)
    assert set(with_aux) == set(base) == {"map_cls", "map_reg"}
    assert base["map_reg"].item() == pytest.approx(0.0, abs=1e-6)
    assert with_aux["map_reg"].item() == pytest.approx(0.5 * 0.1 / 2, abs=1e-5)
    assert with_aux["map_cls"] > base["map_cls"]
    assert matches[0].pred_idx.tolist() == [0]  # the returned matches are the primary ones
    once, _ = MapLoss(MAP_RANGE, aux_repeat=1, aux_weight=0.5)(logits, pts, gt, labels, aux_logits, aux_pts)
    assert once["map_reg"].item() == pytest.approx(0.0, abs=1e-6)  # one copy: only the exact query matches


def _attention_elements(head: nn.Module, bev: torch.Tensor) -> int:
    """Sum over the head's nn.MultiheadAttention calls of batch * L_q * L_k * heads."""
    counts: list[int] = []

    def hook(module: nn.MultiheadAttention, args: tuple, kwargs: dict) -> None:
        q, k = (args + (kwargs.get("query"), kwargs.get("key")))[:2]
        counts.append(q.shape[0] * q.shape[1] * k.shape[1] * module.num_heads)

    handles = [m.register_forward_pre_hook(hook, with_kwargs=True)
               for m in head.modules() if isinstance(m, nn.MultiheadAttention)]
    with torch.no_grad():
        head(bev)
    for h in handles:
        h.remove()
    return sum(counts)


def test_decoupled_attention_costs_ni_np_times_ni_plus_np() -> None:
    """Counting attention-matrix elements: maptr_decoupled uses B*N_I*N_P*(N_I+N_P)*heads per layer,
    maptr B*(N_I*N_P)^2*heads, instance B*N_I^2*heads (N_I=8, N_P=6, 2 layers, eval)."""
    b, n_i, n_p, heads, layers = 2, 8, 6, 4, 2
    bev = torch.randn(b, C, 16, 8)
    kw = dict(num_instances=n_i, num_points=n_p, num_layers=layers, num_heads=heads)
    dec = _attention_elements(small(MapTRDecoupledHead, **kw).eval(), bev)
    full = _attention_elements(small(MapTRHead, **kw).eval(), bev)
    inst = _attention_elements(small(InstanceMapHead, **kw).eval(), bev)
    assert dec == layers * b * n_i * n_p * (n_i + n_p) * heads
    assert full == layers * b * (n_i * n_p) ** 2 * heads
    assert inst == layers * b * n_i**2 * heads
    # in training the aux group adds its own block only: no primary x aux entries
    train = _attention_elements(small(MapTRDecoupledHead, **kw, num_aux_instances=4).train(), bev)
    assert train == layers * b * n_p * (n_i * (n_i + n_p) + 4 * (4 + n_p)) * heads


@pytest.mark.parametrize("cls", [MapTRDecoupledHead, InstanceMapHead], ids=["maptr_decoupled", "instance"])
def test_head_overfits_two_elements(cls: type[nn.Module]) -> None:
    """Head + MapLoss (with the aux term where the head has one) on one fixed BEV and 2 GT elements:
    80 Adam steps at least halve the loss."""
    torch.manual_seed(0)
    extra = {"num_aux_instances": 12, "aux_repeat": 2} if cls is MapTRDecoupledHead else {}
    head = small(cls, num_instances=8, **extra).train()
    bev = torch.randn(1, C, 16, 8)
    gt_pts, gt_labels = map_gt()
    loss_fn = MapLoss(MAP_RANGE, aux_repeat=2)
    opt = torch.optim.Adam(head.parameters(), lr=2e-3)
    history = []
    for _ in range(80):
        out = head(bev)
        losses, _ = loss_fn(out["map_logits"], out["map_pts"], gt_pts, gt_labels, out.get("map_logits_aux"),
                            out.get("map_pts_aux"))
        loss = losses["map_cls"] + losses["map_reg"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert history[-1] < 0.5 * history[0], (history[0], history[-1])


@pytest.mark.parametrize("name", NEW_HEADS)
def test_head_trains_inside_the_full_model(name: str) -> None:
    """A tiny PIP with model/map_head=<name>: forward + multi-task loss + backward are finite, the map
    head gets gradients, the interactor sees N_I instances; maptr_decoupled's aux outputs reach
    PIPOutput in training (and the loss, with the head's aux_repeat), and are None in eval."""
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, f"model/map_head={name}"]))
    assert module.model.map_head.__class__ is {"maptr_decoupled": MapTRDecoupledHead, "instance": InstanceMapHead}[name]
    batch = collate_samples([sample(0), sample(1)])
    module.train()
    out = module.model(batch)
    assert out.map_logits.shape == (2, 2, 6, 3) and out.map_pts.shape == (2, 2, 6, 8, 2)
    assert out.motion_map_mask.shape[-1] == 6
    if name == "maptr_decoupled":
        assert module.criterion.map_loss.aux_repeat == module.model.map_head.aux_repeat == 6
        assert out.map_logits_aux.shape == (2, 2, 36, 3) and out.map_pts_aux.shape == (2, 2, 36, 8, 2)
    else:
        assert out.map_logits_aux is None and out.map_pts_aux is None
    losses = module.criterion(out, batch)
    assert all(torch.isfinite(v).all() for v in losses.values())
    losses["loss/total"].backward()
    grads = [p.grad for p in module.model.map_head.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads) and any(g.any() for g in grads)
    module.eval()
    with torch.no_grad():
        out = module.model(batch)
    assert out.map_logits_aux is None and out.map_pts_aux is None and out.map_logits.shape == (2, 2, 6, 3)


@pytest.mark.parametrize("name", ["maptr_decoupled", "instance"])
def test_head_runs_a_lightning_fast_dev_run_step_in_the_full_model(name: str, tmp_path) -> None:
    """Lightning's fast_dev_run (one train and one val step, real Trainer) with the head inside the full model."""
    import lightning as L
    from torch.utils.data import DataLoader

    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, f"model/map_head={name}"]))
    loader = DataLoader([sample(0), sample(1)], batch_size=2, collate_fn=collate_samples)
    trainer = L.Trainer(fast_dev_run=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path))
    trainer.fit(module, train_dataloaders=loader, val_dataloaders=loader)
    assert trainer.global_step == 1 and torch.isfinite(trainer.callback_metrics["train/loss_step"])
