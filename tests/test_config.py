"""The Hydra tree: every file composes and resolves; overrides are validated before any work."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from pipkit.config import compose, config_root, validate_overrides
from pipkit.errors import ConfigError

ROOT = config_root()
TOP_LEVEL = sorted(p.stem for p in ROOT.glob("*.yaml"))
# Group files, as the override that selects each: "trainer=ddp_sim", "model/backbone=resnet50", ...
GROUP_OPTIONS = sorted(
    f"{p.parent.relative_to(ROOT).as_posix()}={p.stem}"
    for p in ROOT.rglob("*.yaml")
    if p.parent != ROOT and not p.parent.relative_to(ROOT).as_posix().startswith("hydra")
)


def resolved(cfg) -> dict:
    """Resolve every interpolation (the run directory stands in for hydra's output_dir)."""
    cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    if "paths" in cfg:
        cfg.paths.output_dir = "/tmp/pipkit-run"
    return OmegaConf.to_container(cfg, resolve=True)


def test_tree_is_found_and_has_the_documented_groups() -> None:
    """The tree holds the top-level configs and the groups of DESIGN.md."""
    assert {"train", "eval", "predict", "synth", "prepare", "viz"} <= set(TOP_LEVEL)
    groups = {p.name for p in ROOT.iterdir() if p.is_dir()}
    assert {"data", "model", "loss", "trainer", "logger", "callbacks", "paths", "experiment", "debug"} <= groups
    for sub in ("backbone", "bev_encoder", "det_head", "map_head", "map_encoder", "map_filter", "traj_decoder"):
        assert (ROOT / "model" / sub).is_dir(), sub
    assert {"cpu", "gpu", "ddp", "ddp_sim"} <= {p.stem for p in (ROOT / "trainer").glob("*.yaml")}
    assert {"csv", "tensorboard", "wandb"} <= {p.stem for p in (ROOT / "logger").glob("*.yaml")}
    assert {"fdr", "limit", "overfit"} <= {p.stem for p in (ROOT / "debug").glob("*.yaml")}


@pytest.mark.parametrize("name", TOP_LEVEL)
def test_top_level_config_composes(name: str) -> None:
    """Each top-level config composes with its defaults and every interpolation resolves."""
    cfg = compose(name)
    assert resolved(cfg)


@pytest.mark.parametrize("override", GROUP_OPTIONS)
def test_every_group_option_composes(override: str) -> None:
    """Every file of every config group composes into train.yaml and resolves."""
    extra = ["data.root=/tmp/nuscenes"] if override == "data=nuscenes" else []
    cfg = compose("train", [override, *extra])
    out = resolved(cfg)
    assert out


def test_ddp_sim_is_two_cpu_processes_on_gloo() -> None:
    """trainer=ddp_sim is 2 CPU devices with a gloo DDP strategy."""
    cfg = compose("train", ["trainer=ddp_sim"])
    assert cfg.trainer.accelerator == "cpu" and cfg.trainer.devices == 2
    assert cfg.trainer.strategy.process_group_backend == "gloo"


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["trainer.max_epoch=3"], "unknown config key 'trainer.max_epoch'; did you mean 'trainer.max_epochs'"),
        (["trainer.max_epochs=three"], "config key 'trainer.max_epochs' expects an integer, got 'three'"),
        (["data.batch_size=1.5"], "config key 'data.batch_size' expects an integer"),
        (["data.photometric_aug=maybe"], "config key 'data.photometric_aug' expects true or false"),
        (["data.image_size=96"], "config key 'data.image_size' expects a list"),
        (["trainer=dpp"], "unknown option 'dpp' for config group 'trainer'"),
        (["model/traj_decoder=gol"], "unknown option 'gol' for config group 'model/traj_decoder'"),
        (["trainer=cpu,dpp"], "unknown option 'dpp'"),
        (["seed=1,x"], "config key 'seed' expects an integer, got 'x'"),
        (["+seed=3"], "config key 'seed' already exists"),
        (["seed="], None),
    ],
    ids=["unknown-key", "int-type", "int-not-float", "bool", "list", "group-option", "nested-group", "sweep-option",
         "sweep-value", "add-existing", "empty-value"],
)
def test_bad_overrides_fail_naming_the_key(overrides: list[str], needle: str | None) -> None:
    """A bad key, value type or group option is a one-line ConfigError that names it."""
    with pytest.raises(ConfigError) as err:
        validate_overrides("train", overrides)
        if needle is None:  # an empty value is legal Hydra: it must then fail the type check
            raise AssertionError("expected a ConfigError")
    msg = str(err.value)
    assert "\n" not in msg
    if needle:
        assert needle in msg, msg


def test_good_overrides_pass() -> None:
    """Legal overrides, sweeps, additions and group choices pass validation."""
    validate_overrides(
        "train",
        ["trainer=cpu,ddp_sim", "seed=1,2", "data.batch_size=4", "+new.key=1", "trainer.max_epochs=2",
         "model/backbone=resnet50", "model.backbone.pretrained=/x.pth", "data.image_size=[96,176]",
         "experiment=demo", "debug=fdr", "trainer.gradient_clip_val=1"],
    )


def test_config_ships_in_the_source_tree() -> None:
    """The tree lives at <repo>/conf (shipped as pipkit/conf in the wheel)."""
    assert (Path(ROOT) / "train.yaml").is_file()


def test_synthetic_data_config_lists_every_world_parameter() -> None:
    """data=synthetic's `synthetic` node holds exactly SynthConfig's fields, with its defaults."""
    import dataclasses

    from pipkit.data.synth import SynthConfig

    node = OmegaConf.to_container(compose("train").data.synthetic)
    fields = {f.name: f.default for f in dataclasses.fields(SynthConfig)}
    assert node == fields


def test_experiment_overrides_top_level_values() -> None:
    """An experiment preset wins over train.yaml's own values (train.yaml lists _self_ first)."""
    base = compose("train")
    demo = compose("train", ["experiment=demo"])
    assert base.predict_after_fit is False and demo.predict_after_fit is True
    assert demo.optim.lr != base.optim.lr
    assert compose("train", ["experiment=demo", "optim.lr=0.5"]).optim.lr == 0.5


@pytest.mark.parametrize(("stride", "interval_s"), [(1, 0.5), (2, 1.0), (3, 1.5)])
def test_the_cost_volume_frame_interval_follows_the_history_stride(stride: int, interval_s: float) -> None:
    """The det head's velocity.frame_interval_s (the track's and its cost volume's) is 0.5 s key frames times
    data.history_stride, so a longer stride does not silently halve the velocity the cost volume reads."""
    cfg = compose("train", ["experiment=demo", f"data.history_stride={stride}"])
    velocity = cfg.model.det_head.velocity
    assert velocity.frame_interval_s == velocity.source.frame_interval_s == pytest.approx(interval_s)


def test_the_demo_decoder_reads_the_loss_anchors() -> None:
    """regression_cv's anchors_m is the motion loss's (the demo's 6 rot4 anchors, one per mode), follows an
    override of loss.motion.anchors_m, and is null where the loss has none; the plain regression decoder
    takes none."""
    demo = compose("train", ["experiment=demo"])
    assert list(demo.model.traj_decoder.anchors_m) == list(demo.loss.motion.anchors_m)
    assert len(demo.model.traj_decoder.anchors_m) == demo.model.num_modes
    moved = compose("train", ["experiment=demo", "model.num_modes=2", "loss.motion.anchors_m=[[0,0],[9,0]]"])
    assert [list(a) for a in moved.model.traj_decoder.anchors_m] == [[0, 0], [9, 0]]
    assert compose("train", ["model/traj_decoder=regression_cv"]).model.traj_decoder.anchors_m is None
    assert compose("train", ["experiment=demo", "model/traj_decoder=regression"]).model.traj_decoder.anchors_m is None
