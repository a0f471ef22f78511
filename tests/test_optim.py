"""AdamW parameter groups: weight decay only on weights, and per-module lr factors (``optim.lr_mult``)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.errors import ConfigError
from pipkit.training.module import flat_keys, optimizer_param_groups


class Tiny(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4))
        self.head = nn.ModuleDict({"vel": nn.Linear(4, 2), "cls": nn.Linear(4, 5)})
        self.frozen = nn.Linear(2, 2).requires_grad_(False)


def lr_and_decay_of(groups: list[dict], model: nn.Module) -> dict[str, tuple[float, float]]:
    by_id = {id(p): (g["lr"], g["weight_decay"]) for g in groups for p in g["params"]}
    return {name: by_id[id(p)] for name, p in model.named_parameters() if id(p) in by_id}


def test_each_parameter_takes_the_factor_of_its_longest_prefix_and_decay_only_on_weights() -> None:
    """lr 1e-3, {head: 2, head.vel: 5}: head.vel.* run at 5e-3, head.cls.* at 2e-3, encoder.* at 1e-3;
    weight decay 0.01 on the Linear weights only (not on biases or the LayerNorm); frozen ones are left out."""
    model = Tiny()
    groups = optimizer_param_groups(model.named_parameters(), 1e-3, 0.01, {"head": 2.0, "head.vel": 5})
    got = lr_and_decay_of(groups, model)
    assert got == {
        "encoder.0.weight": (1e-3, 0.01), "encoder.0.bias": (1e-3, 0.0),
        "encoder.1.weight": (1e-3, 0.0), "encoder.1.bias": (1e-3, 0.0),
        "head.vel.weight": (5e-3, 0.01), "head.vel.bias": (5e-3, 0.0),
        "head.cls.weight": (2e-3, 0.01), "head.cls.bias": (2e-3, 0.0),
    }
    assert sum(len(g["params"]) for g in groups) == 8  # each trainable parameter exactly once


def test_a_prefix_matches_whole_name_parts_only() -> None:
    """"head.v" is not a prefix of "head.vel.weight" (names match on whole dotted parts), so it names nothing."""
    with pytest.raises(ConfigError, match=r"optim\.lr_mult\.head\.v: names no trainable parameter"):
        optimizer_param_groups(Tiny().named_parameters(), 1e-3, 0.01, {"head.v": 2.0})


@pytest.mark.parametrize("factor", [0, -1.0, float("inf"), "fast", True], ids=["zero", "negative", "inf", "str", "bool"])
def test_a_factor_that_is_not_a_positive_number_is_refused_by_key(factor) -> None:
    with pytest.raises(ConfigError, match=r"optim\.lr_mult\.head: the factor must be a positive number"):
        optimizer_param_groups(Tiny().named_parameters(), 1e-3, 0.01, {"head": factor})


def test_nested_and_dotted_keys_flatten_alike() -> None:
    assert flat_keys({"model": {"det_head": {"velocity_map_head": 5}}, "model.backbone": 0.5}) == {
        "model.det_head.velocity_map_head": 5, "model.backbone": 0.5,
    }


def test_the_train_config_takes_lr_mult_and_a_wrong_key_fails_when_the_module_is_built() -> None:
    """`optim.lr_mult={model.det_head.velocity:5}` on the command line gives the velocity part 5x the demo's
    lr; a misspelt module path is a ConfigError naming it before any data is read."""
    cfg = compose("train", ["experiment=demo", "optim.lr_mult={model.det_head.velocity:5}"])
    module = build_module(cfg)
    lrs = {id(p): g["lr"] for g in module._param_groups() for p in g["params"]}
    head = module.model.det_head.velocity
    assert [lrs[id(p)] for p in head.parameters()] == pytest.approx([5 * cfg.optim.lr] * len(list(head.parameters())))
    backbone = list(module.model.backbone.parameters())
    assert [lrs[id(p)] for p in backbone] == pytest.approx([cfg.optim.lr] * len(backbone))
    bad = compose("train", ["experiment=demo", "optim.lr_mult={model.det_head.velocity_head:5}"])
    with pytest.raises(ConfigError, match=r"optim\.lr_mult\.model\.det_head\.velocity_head"):
        build_module(bad)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("lr", -1, "optim.lr must be a positive number, got -1"),
        ("lr", float("nan"), "optim.lr must be a positive number, got nan"),
        ("weight_decay", -0.01, "optim.weight_decay must be a number >= 0, got -0.01"),
        ("warmup_steps", 2.5, "optim.warmup_steps must be an integer >= 0, got 2.5"),
        ("min_lr_ratio", 1.5, "optim.min_lr_ratio must be a number in [0, 1], got 1.5"),
        ("time_budget_s", 0, "optim.time_budget_s must be null or a positive number of seconds, got 0"),
        ("fused", "yes", "optim.fused must be null (auto), true or false, got 'yes'"),
    ],
    ids=["negative-lr", "nan-lr", "negative-decay", "fractional-warmup", "ratio-past-1", "zero-budget", "fused-str"],
)
def test_a_bad_scalar_optim_option_is_named_when_the_module_is_built(key: str, value, needle: str) -> None:
    """Each scalar optim option out of its range is a ConfigError naming it and its value, raised when the module
    is built (before any data is read), not by AdamW or the schedule at the first step."""
    from pipkit.training.module import check_optim_options

    good = {"lr": 2e-4, "weight_decay": 0.01, "warmup_steps": 100, "min_lr_ratio": 0.01, "time_budget_s": None,
            "fused": None}
    check_optim_options(good)
    with pytest.raises(ConfigError) as info:
        check_optim_options({**good, key: value})
    assert str(info.value) == needle


def test_the_schedule_keeps_each_group_s_factor() -> None:
    """LambdaLR scales every group's own initial lr, so a 5x group stays 5x through warm-up and decay."""
    from pipkit.training.module import warmup_cosine

    model = Tiny()
    opt = torch.optim.AdamW(optimizer_param_groups(model.named_parameters(), 1e-3, 0.01, {"head.vel": 5}), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(20, 5, 0.01))
    for _ in range(12):
        opt.step()
        sched.step()
    lrs = sorted({round(g["lr"] / 1e-3, 9) for g in opt.param_groups})
    assert len(lrs) == 2 and lrs[1] == pytest.approx(5 * lrs[0]) and lrs[0] < 1.0


def test_fused_adamw_is_chosen_on_cpu_and_steps_as_the_loop_does() -> None:
    """`optim.fused` null picks the fused kernel for CPU parameters, false the loop; five steps of both
    from the same start, over weight-decay and lr_mult groups, leave the same weights (to fp32 rounding);
    a value other than null / true / false is refused naming the option."""
    assert build_module(compose("train", ["experiment=demo"]))._fused() is True
    assert build_module(compose("train", ["experiment=demo", "optim.fused=false"]))._fused() is False
    with pytest.raises(ConfigError, match=r"optim\.fused must be null \(auto\), true or false, got 'yes'"):
        build_module(compose("train", ["experiment=demo", "optim.fused=yes"]))
    torch.manual_seed(0)
    loop, fused = Tiny(), Tiny()
    fused.load_state_dict(loop.state_dict())
    start = {k: v.clone() for k, v in loop.state_dict().items()}
    x = torch.randn(6, 3)
    for model, kind in ((loop, False), (fused, True)):
        opt = torch.optim.AdamW(optimizer_param_groups(model.named_parameters(), 1e-2, 0.01, {"head": 3}), lr=1e-2,
                                fused=kind)
        for _ in range(5):
            opt.zero_grad()
            model.head["cls"](model.encoder(x)).square().mean().backward()
            opt.step()
    for (name, a), b in zip(loop.state_dict().items(), fused.state_dict().values(), strict=True):
        assert torch.allclose(a, b, atol=1e-6), name
    assert not torch.allclose(loop.state_dict()["encoder.0.weight"], start["encoder.0.weight"])  # the steps moved them


class _ClipProbe:
    """A PIPModule whose training step is ``1000 * sum`` of one part's parameters (so every true gradient entry
    is 1000), recording the smallest and largest gradient entry the clipping hook leaves: what AdamW applies."""

    @staticmethod
    def build(cfg):
        from omegaconf import OmegaConf

        from pipkit.training.module import PIPModule

        class Probe(PIPModule):
            def __init__(self, **kwargs) -> None:
                super().__init__(**kwargs)
                self.part = self.model.traj_decoder
                self.entries = sum(p.numel() for p in self.part.parameters())
                self.clipped: list[tuple[float, float]] = []

            def training_step(self, batch, batch_idx):
                loss = 1e3 * sum(p.sum() for p in self.part.parameters())
                return {"loss": loss, "losses": {"loss/total": loss.detach()}}

            def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
                super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)
                grads = torch.cat([p.grad.float().flatten() for p in self.part.parameters()])
                self.clipped.append((float(grads.min()), float(grads.max())))

            def train_dataloader(self):
                return torch.utils.data.DataLoader([0, 1], batch_size=1)

        model, loss = (OmegaConf.to_container(node, resolve=True) for node in (cfg.model, cfg.loss))
        return Probe(model=model, loss=loss, optim={"fused": True, "warmup_steps": 0})


@pytest.mark.parametrize("precision", ["bf16-mixed", "16-mixed"], ids=["bf16", "fp16-scaler"])
@pytest.mark.parametrize(("algorithm", "clip"), [("norm", 1.0), ("value", 0.5), ("norm", 1e9), ("value", 1e4)],
                         ids=["norm-clips", "value-clips", "norm-above", "value-above"])
def test_fused_adamw_clips_true_gradients_under_mixed_precision(precision: str, algorithm: str, clip: float) -> None:
    """A real Trainer with the fused AdamW, gradient clipping and mixed precision (bf16 without a scaler; fp16
    with a GradScaler at 2^16) takes its steps, and the clipping hook leaves the unscaled gradients clipped:
    every entry (true value 1000) is clip/sqrt(entries) where the norm clip bites, the clip where the value
    clip bites, and 1000 where the clip lies above the true gradient but below the fp16-scaled one (a clip of
    scaled gradients would leave other values). Lightning's own hook refuses to clip for a fused optimizer
    under mixed precision."""
    import lightning as L
    from lightning.pytorch.plugins.precision import MixedPrecision

    module = _ClipProbe.build(compose("train", ["experiment=demo"]))
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**16) if precision == "16-mixed" else None
    trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=2, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, gradient_clip_val=clip,
                        gradient_clip_algorithm=algorithm, plugins=[MixedPrecision(precision, "cpu", scaler)])
    trainer.fit(module)
    bound = clip / module.entries**0.5 if algorithm == "norm" else clip
    expected = min(1e3, bound)
    assert trainer.global_step == 2 and len(module.clipped) == 2
    for smallest, largest in module.clipped:
        assert smallest == pytest.approx(expected, rel=1e-3) and largest == pytest.approx(expected, rel=1e-3)
