"""The assembled PIP model, its multi-task loss and the LightningModule (tiny sizes)."""

from __future__ import annotations

import re

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader

from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import Batch, Sample, collate_samples
from pipkit.errors import ConfigError, DataError
from pipkit.geometry import rig_img_from_ego
from pipkit.losses.multitask import MultiTaskLoss
from pipkit.models.postprocess import postprocess
from pipkit.training.module import NonFiniteLossError, PIPModule

H, W, T_H, N_V, T_F = 64, 112, 2, 6, 12
TINY = [
    "experiment=demo", f"data.image_size=[{H},{W}]", f"data.num_history_frames={T_H}",
    "model.embed_dims=32", "model.num_agent_queries=12", "model.num_modes=3",
    "model.bev_encoder.bev_shape=[16,16]", "model.map_head.num_instances=6", "model.map_head.num_points=8",
    "model.det_head.num_layers=2", "model.map_head.num_layers=2",
    "loss.motion.anchors_m=[[0,0],[20,0],[-20,0]]",  # the demo's anchor assignment, one anchor per mode
]


def rig() -> torch.Tensor:
    """img_from_ego of a nuScenes-like 6-camera rig at the test image size, (N_v, 4, 4)."""
    return torch.from_numpy(rig_img_from_ego((H, W)))


def sample(seed: int, num_agents: int = 3, num_map: int = 2) -> Sample:
    g = torch.Generator().manual_seed(seed)
    boxes = torch.zeros(num_agents, 9)
    boxes[:, :2] = torch.rand(num_agents, 2, generator=g) * 30 - 15
    boxes[:, 3:6] = torch.tensor([1.9, 4.5, 1.6])
    boxes[:, 7] = 5.0
    steps = torch.arange(1, T_F + 1, dtype=torch.float32)[:, None] * torch.tensor([2.5, 0.0])
    return Sample(
        imgs=torch.randn(T_H, N_V, 3, H, W, generator=g),
        img_from_ego=rig().expand(T_H, N_V, 4, 4).clone(),
        ego_from_past=torch.eye(4).expand(T_H, 4, 4).clone(),
        gt_boxes=boxes,
        gt_labels=torch.tensor([0, 8, 5, 1, 3][:num_agents], dtype=torch.long),
        gt_future=boxes[:, None, :2] + steps[None],
        gt_future_valid=torch.ones(num_agents, T_F, dtype=torch.bool),
        gt_map_pts=torch.rand(num_map, 20, 2, generator=g) * 20 - 10,
        gt_map_labels=torch.arange(num_map, dtype=torch.long) % 3,
        meta={"sample_token": f"s{seed}"},
    )


@pytest.fixture(scope="module")
def module():
    torch.manual_seed(0)
    return build_module(compose("train", TINY))


def test_output_shapes_follow_the_contract(module) -> None:
    """PIPOutput holds every documented field with the documented shape."""
    batch = collate_samples([sample(0), sample(1)])
    out = module.model(batch)
    assert out.det_logits.shape == (2, 2, 12, 10) and out.det_boxes.shape == (2, 2, 12, 10)
    assert out.map_logits.shape == (2, 2, 6, 3) and out.map_pts.shape == (2, 2, 6, 8, 2)
    assert out.traj.shape == (2, 12, 3, T_F, 2) and out.mode_logits.shape == (2, 12, 3)
    assert out.motion_map_attn.shape == (2, 12, 3, 6) and out.motion_map_mask.shape == (2, 12, 6)
    preds = postprocess(out, batch.meta, max_agents=5, max_map_elements=4)
    assert len(preds) == 2 and preds[0].boxes.shape == (5, 9) and preds[0].trajs.shape == (5, 3, T_F, 2)
    # trajectories start from the predicted centre: first step = centre + first offset
    first = preds[0].trajs[:, :, 0] - preds[0].boxes[:, None, :2]
    assert torch.allclose(first, out.traj[0][preds[0].query_index][:, :, 0], atol=1e-5)


@pytest.mark.parametrize("queries", ["learned", "heatmap_class_agnostic"])
def test_total_loss_reaches_every_trainable_parameter(queries: str) -> None:
    """The total loss gives a gradient to every trainable parameter, with either detection query init.

    Two set-up choices, both of which the untrained model needs: the map filter is
    ``distance`` (the default score filter drops every map instance while the map head is
    untrained, so VectorNet gets no gradient yet), and one optimizer step is taken first
    (deformable attention zero-initializes its offset and weight projections, as Deformable
    DETR does, so the gradient into the BEV positional embedding is exactly 0 at step 0).
    """
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, "model/map_filter=distance", "model/det_head=detr",
                                            f"model/det_head/queries={queries}"]))
    batch = collate_samples([sample(2), sample(3)])
    opt = torch.optim.SGD(module.parameters(), lr=1e-2)
    for _ in range(2):
        opt.zero_grad()
        losses = module.criterion(module.model(batch), batch)
        losses["loss/total"].backward()
        if _ == 0:
            opt.step()
    missing = [n for n, p in module.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert not missing, missing[:10]
    assert {"loss/det_cls", "loss/det_reg", "loss/map_cls", "loss/map_reg", "loss/mot_reg", "loss/mode_cls",
            "loss/total"} <= set(losses)
    assert ("loss/det_heatmap" in losses) == (queries != "learned")


def test_samples_without_agents_or_map_are_finite(module) -> None:
    """A batch whose samples have no agents and no map elements trains without NaN."""
    batch = collate_samples([sample(4, num_agents=0, num_map=0), sample(5, num_agents=0, num_map=0)])
    losses = module.criterion(module.model(batch), batch)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss/total"].backward()


def test_batch_with_other_camera_count_names_the_field(module) -> None:
    """A batch with 5 cameras when the model expects 6 fails naming imgs and both counts."""
    batch = collate_samples([sample(6)])
    bad = Batch(**{**batch.__dict__, "imgs": batch.imgs[:, :, :5], "img_from_ego": batch.img_from_ego[:, :, :5]})
    with pytest.raises(DataError, match="imgs holds 5 cameras, the model is configured for 6"):
        module.model(bad)


def test_zero_weight_switches_a_task_off_and_missing_head_is_an_error() -> None:
    """Weight 0 drops the task's terms; a weighted task without its head fails at construction."""
    cfg = compose("train", [*TINY, "loss.weights.map_cls=0", "loss.weights.map_reg=0"])
    module = build_module(cfg)
    batch = collate_samples([sample(7)])
    losses = module.criterion(module.model(batch), batch)
    assert "loss/map_cls" not in losses and "loss/det_cls" in losses
    tiny_no_map = [o for o in TINY if not o.startswith("model.map_head.")] + ["model.map_head=null"]
    with pytest.raises(ConfigError, match="no map head"):
        build_module(compose("train", tiny_no_map))
    no_map = build_module(compose("train", [*tiny_no_map, "loss.weights.map_cls=0", "loss.weights.map_reg=0"]))
    assert no_map.model.map_head is None and no_map.model(batch).traj is not None
    with pytest.raises(ConfigError, match="unknown terms"):
        MultiTaskLoss({"det_clss": 1.0}, no_map.model)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["loss.motion.assignment=nearest"], "loss.motion.assignment must be one of fde, anchor"),
        (["loss.motion.assignment=anchor", "loss.motion.anchors_m=null"], "loss.motion.anchors_m must be 3 finite"),
        (["loss.motion.assignment=anchor", "loss.motion.anchors_m=[[0,0],[5,0]]"], "model.num_modes=3"),
        (["loss.motion.assignment=anchor", "loss.motion.anchors_m=[[0,0],[5,0],[0,.inf]]"], "anchors_m must be 3 finite"),
        (["+loss.motion.anchor=[[0,0]]"], "loss.motion has unknown keys ['anchor']"),
        (["loss.motion.assignment=anchor", "loss.motion.anchor_frame=world"],
         "loss.motion.anchor_frame must be one of ego, agent"),
        (["loss.motion.assignment=anchor", "model.traj_decoder.agent_frame=false", "loss.motion.anchor_frame=agent"],
         "loss.motion.anchor_frame=agent but the trajectory decoder predicts in the ego frame"),
        (["loss.motion.assignment=anchor", "model.traj_decoder.agent_frame=true", "loss.motion.anchor_frame=ego"],
         "loss.motion.anchor_frame=ego but the trajectory decoder predicts in the agent frame"),
        (["loss.motion.assignment=fde", "loss.motion.anchor_frame=agent"],
         "loss.motion.anchor_frame=agent needs loss.motion.assignment=anchor"),
        (["loss.det.velocity_shift_window=-1"], "loss.det.velocity_shift_window must be an integer >= 0"),
        (["+loss.det.moving_weight=2"], "loss.det: "),
        (["+loss.map.point_weight=2"], "loss.map: "),
        (["model.map_head.bev_segmentation=false"], "loss.weights.map_seg > 0 needs a map head with bev_segmentation=true"),
    ],
    ids=["bad-assignment", "no-anchors", "too-few-anchors", "inf-anchor", "unknown-key", "bad-frame",
         "agent-anchors-ego-decoder", "ego-anchors-agent-decoder", "agent-frame-without-anchors",
         "det-shift-window", "unknown-det-key", "unknown-map-key",
         "map-seg-without-head"],
)
def test_bad_loss_options_fail_when_the_module_is_built(overrides: list[str], message: str) -> None:
    """Each bad loss.motion / loss.det / loss.map value or key is a ConfigError naming the option or its group
    (one line at the CLI), raised before any data is read."""
    with pytest.raises(ConfigError) as err:
        build_module(compose("train", [*TINY, *overrides]))
    assert message in str(err.value)


@pytest.mark.parametrize("head", ["maptr", "maptr_decoupled", "instance"])
def test_map_segmentation_term_trains_the_segmentation_conv(head: str) -> None:
    """model.map_head.bev_segmentation=true + loss.weights.map_seg (the demo's): the output holds (B, 3, H_bev, W_bev)
    logits, the loss a finite map_seg term, and its gradient reaches both convs of the head."""
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, f"model/map_head={head}", "model.map_head.num_instances=6",
                                            "model.map_head.num_points=8", "model.map_head.num_layers=2",
                                            "model.map_head.bev_segmentation=true", "loss.weights.map_seg=1.0"]))
    batch = collate_samples([sample(2), sample(3, num_map=0)])
    out = module.model(batch)
    assert out.map_bev_seg.shape == (2, 3, 16, 16)
    losses = module.criterion(out, batch)
    assert torch.isfinite(losses["loss/map_seg"]) and losses["loss/map_seg"] > 0
    losses["loss/map_seg"].backward()
    grads = [p.grad for p in module.model.map_head.seg_head.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("frame", ["ego", "agent"])
def test_anchor_assignment_trains_through_the_module(frame: str) -> None:
    """With assignment=anchor (anchors in the ego or the agent frame) the module's loss has finite motion
    terms that reach the decoder, and the anchors follow the module (a non-persistent buffer: not in the
    checkpoint's state_dict)."""
    module = build_module(compose("train", [*TINY, "loss.motion.assignment=anchor",
                                            "loss.motion.anchors_m=[[0,0],[8,0],[-8,0]]",
                                            f"model.traj_decoder.agent_frame={frame == 'agent'}",
                                            f"loss.motion.anchor_frame={frame}"]))
    assert module.criterion.anchor_frame == frame
    assert module.criterion.anchors_m.shape == (3, 2) and "criterion.anchors_m" not in module.state_dict()
    batch = collate_samples([sample(7)])
    losses = module.criterion(module.model(batch), batch)
    assert torch.isfinite(losses["loss/mode_cls"]) and torch.isfinite(losses["loss/mot_reg"])
    losses["loss/total"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.model.traj_decoder.cls.parameters())


def test_one_batch_overfit_halves_the_loss() -> None:
    """Adam on one fixed batch drives the total loss down by at least half within 60 steps."""
    torch.manual_seed(1)
    module = build_module(compose("train", [*TINY, "optim.lr=2e-3"]))
    batch = collate_samples([sample(8)])
    opt = torch.optim.Adam(module.parameters(), lr=2e-3)
    first = None
    for _ in range(60):
        opt.zero_grad()
        loss = module.criterion(module.model(batch), batch)["loss/total"]
        first = first if first is not None else float(loss)
        if float(loss) < 0.5 * first:
            break
        loss.backward()
        opt.step()
    assert float(loss) < 0.5 * first, (first, float(loss))


class _Samples(torch.utils.data.Dataset):
    def __init__(self, samples: list[Sample]) -> None:
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> Sample:
        return self.samples[i]


@pytest.mark.parametrize("checkpointing", [False, True], ids=["no-checkpoint-yet", "checkpoint-of-step-1"])
def test_non_finite_loss_stops_training_naming_task_step_and_kept_checkpoint(tmp_path, checkpointing: bool) -> None:
    """A NaN in the GT futures of the second batch stops fit() with an error naming loss/mot_reg, the step and
    the checkpoint that is kept: last.ckpt of step 1 (saved after the good first step), and nothing written
    after it; without a checkpoint callback the error says that none was written."""
    bad = sample(9)
    bad.gt_future[0, 3] = float("nan")
    loader = DataLoader(_Samples([sample(10), bad]), batch_size=1, collate_fn=collate_samples)
    module = build_module(compose("train", TINY))
    ckpt_dir = tmp_path / "checkpoints"
    callbacks = [ModelCheckpoint(dirpath=ckpt_dir, every_n_train_steps=1, save_last=True)] if checkpointing else []
    trainer = L.Trainer(max_steps=4, logger=False, enable_checkpointing=checkpointing, callbacks=callbacks,
                        enable_progress_bar=False, default_root_dir=tmp_path, accelerator="cpu")
    kept = f"its last checkpoint {ckpt_dir / 'last.ckpt'} is kept" if checkpointing else "no checkpoint had been written yet"
    with pytest.raises(NonFiniteLossError, match=r"loss/mot_reg is nan at step 1; .*" + re.escape(kept)):
        trainer.fit(module, train_dataloaders=loader)
    if checkpointing:
        assert sorted(p.name for p in ckpt_dir.iterdir()) == ["epoch=0-step=1.ckpt", "last.ckpt"]
        state = torch.load(ckpt_dir / "last.ckpt", map_location="cpu", weights_only=True)
        assert state["global_step"] == 1
        assert all(torch.isfinite(v).all() for v in state["state_dict"].values() if v.is_floating_point())


def test_hd_map_mode_feeds_the_gt_map_to_the_interactor() -> None:
    """model.map_source=gt: the interactor sees the batch's GT elements (padded, one slot per element) instead
    of the map queries; a sample without GT elements keeps every slot masked; the loss stays finite."""
    torch.manual_seed(0)
    module = build_module(compose("train", [*TINY, "model.map_source=gt", "model/map_filter=distance"]))
    batch = collate_samples([sample(4, num_map=3), sample(5, num_map=0)])
    out = module.model(batch)
    assert out.motion_map_mask.shape == (2, 12, 3)  # 3 GT slots, not the 6 map queries
    assert not out.motion_map_mask[1].any()  # the sample without elements attends to none
    losses = module.criterion(out, batch)
    assert torch.isfinite(losses["loss/total"])


def test_a_decoder_s_own_loss_terms_are_weighted_and_named() -> None:
    """A decoder with loss_terms gets them computed from the matched agents, weighted by its default
    weight unless loss.weights names the term; an unknown term's error lists the decoder's terms too."""
    from pipkit.errors import ConfigError
    from pipkit.losses.multitask import MultiTaskLoss
    from pipkit.models.motion.decoders.regression import RegressionDecoder

    class Toy(RegressionDecoder):
        loss_terms = ("toy",)
        default_loss_weights = {"toy": 2.0}

        def loss(self, matched):
            assert matched.extras["toy_feat"].shape[0] == matched.traj.shape[0]  # gathered at the matched agents
            return {"toy": matched.traj.abs().mean() + 0.0 * matched.extras["toy_feat"].sum()}

        def forward(self, motion_queries, context=None):
            out = super().forward(motion_queries, context)
            out["toy_feat"] = motion_queries[..., 0, :3]  # (B, N_A, 3)
            return out

    torch.manual_seed(0)
    module = build_module(compose("train", TINY))
    old = module.model.traj_decoder
    module.model.traj_decoder = Toy(old.in_dims // 2, old.num_modes, old.num_future_steps)
    batch = collate_samples([sample(6), sample(7)])
    weights = {"det_cls": 0.8, "det_reg": 0.1, "mot_reg": 0.2}
    out = module.model(batch)
    losses = MultiTaskLoss(weights, module.model)(out, batch)
    assert torch.allclose(losses["loss_weighted/toy"], 2.0 * losses["loss/toy"])
    losses = MultiTaskLoss({**weights, "toy": 0.5}, module.model)(out, batch)
    assert torch.allclose(losses["loss_weighted/toy"], 0.5 * losses["loss/toy"])
    with pytest.raises(ConfigError, match="toy"):
        MultiTaskLoss({**weights, "bogus": 1.0}, module.model)


REGRESSED = ["model/det_head/velocity=dense_map"]
COST_VOLUME = ["model/det_head/velocity=cost_volume", "model.det_head.velocity.radius=2"]


@pytest.mark.parametrize(("encoder", "extra"), [("bevformer", REGRESSED), ("lss", REGRESSED), ("bevformer", COST_VOLUME)],
                         ids=["bevformer", "lss", "bevformer-cost-volume"])
def test_velocity_history_hands_the_aligned_previous_bev_to_the_det_head(encoder: str, extra: list[str]) -> None:
    """A velocity part that reads the history (dense_map with history=true): PIP hands the encoder's aligned previous-frame BEV to the det head,
    so the dense velocity map changes when only the history frame's images do, and the total loss
    reaches the velocity head; with bevformer and with lss (the default forward_with_history), and with
    the cost-volume velocity (whose zero-initialized correction passes gradient to its last conv and the
    temperature first; its loss adds det_vel_shift)."""
    torch.manual_seed(0)
    # without the demo's map segmentation conv, whose parameters would shift the seeded init of the
    # velocity head
    opts = ["model/det_head=detr", f"model/bev_encoder={encoder}", *extra,
            "model.map_head.bev_segmentation=false", "loss.weights.map_seg=0"]
    module = build_module(compose("train", [*TINY, *opts]))
    module.eval()
    batch = collate_samples([sample(4), sample(5)])
    other = collate_samples([sample(4), sample(5)])
    other.imgs[:, 0] = torch.randn(other.imgs[:, 0].shape, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = module.model(batch), module.model(other)
    assert a.det_velocity_map.shape == (2, 2, 16, 16)
    # exactly 0 if the history were ignored; 7e-6 to 9e-6 over seeds at this tiny model's initialization
    assert (a.det_velocity_map - b.det_velocity_map).abs().mean() > 1e-6
    module.train()
    losses = module.criterion(module.model(batch), batch)
    losses["loss/total"].backward()
    cost_volume = extra is COST_VOLUME
    assert ("loss/det_vel_shift" in losses) == cost_volume  # the shift cross-entropy, from the default weights
    head = module.model.det_head.velocity.map_head
    trained = [head.log_inv_temperature, *head.correction[-1].parameters()] if cost_volume else list(head.parameters())
    assert all(p.grad is not None and p.grad.any() for p in trained)


class _LoggedByLightning(PIPModule):
    """The reference: every training term through Lightning's own ``log(on_step=True, on_epoch=True)``."""

    def on_train_batch_end(self, outputs, batch, batch_idx) -> None:
        logged = {**outputs["losses"], "train/loss": outputs["losses"]["loss/total"]}
        self.log_dict(logged, batch_size=len(batch), on_step=True, on_epoch=True)

    def on_train_epoch_end(self) -> None:
        pass


def _csv_rows(module: PIPModule, tmp_path, log_every_n_steps: int) -> list[dict[str, float]]:
    """Train 2 epochs of batches of 2, 2 and 1 samples; the rows of metrics.csv (empty cells left out)."""
    import csv

    from lightning.pytorch.loggers import CSVLogger

    loader = DataLoader(_Samples([sample(20 + i) for i in range(5)]), batch_size=2, collate_fn=collate_samples)
    logger = CSVLogger(tmp_path, name="csv")
    trainer = L.Trainer(max_epochs=2, logger=logger, log_every_n_steps=log_every_n_steps, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    trainer.fit(module, train_dataloaders=loader)
    with open(f"{logger.log_dir}/metrics.csv") as f:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(f)]


@pytest.mark.parametrize("log_every_n_steps", [1, 2], ids=["every-step", "every-2nd-step"])
def test_training_losses_log_as_lightning_would(tmp_path, log_every_n_steps: int) -> None:
    """PIPModule sums the training terms itself and hands Lightning only the steps its loggers write
    (bench/bench_logging.py: Lightning's log costs ~0.45 ms a key). The CSV rows (keys ``<term>_step``
    / ``<term>_epoch``, steps, values, the batch-size-weighted epoch means over batches of 2, 2, 1)
    equal those of the same training logged by Lightning's own ``on_step=True, on_epoch=True``."""
    rows = {}
    for name, cls in (("pipkit", PIPModule), ("lightning", _LoggedByLightning)):
        torch.manual_seed(3)
        module = cls(**{k: v for k, v in build_module(compose("train", TINY)).hparams.items()})
        rows[name] = _csv_rows(module, tmp_path / name, log_every_n_steps)
    assert [sorted(r) for r in rows["pipkit"]] == [sorted(r) for r in rows["lightning"]]
    for mine, theirs in zip(rows["pipkit"], rows["lightning"], strict=True):
        assert mine == pytest.approx(theirs, rel=1e-6, abs=1e-9)
    step_rows = [r for r in rows["pipkit"] if "loss/total_step" in r]
    epoch_rows = [r for r in rows["pipkit"] if "loss/total_epoch" in r]
    assert [int(r["step"]) for r in step_rows] == list(range(log_every_n_steps - 1, 6, log_every_n_steps))
    assert len(epoch_rows) == 2 and {"loss/det_cls_epoch", "loss_weighted/mot_reg_epoch", "train/loss_epoch"} <= set(
        epoch_rows[0])
