"""The `pipkit` command run as a user runs it: a subprocess of the installed console script.

The mistakes that must fail before any work are run through the same entry point,
``pipkit.cli.main``, in the test's own process (:func:`pipkit_in_process`): each new interpreter
spends 10-25 s importing torch and Lightning on a slow 2-core machine, and those cases only need
the exit code and stderr. The real console script's one-line errors stay covered by the
subprocess cases below (an unknown command, a missing root). Of the runs that succeed,
the first of each command is the console script; a second run of the same command (a resume, a
warm start, a cached world, a prepare with bad images) goes through ``main`` in this process.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from conftest import TINY_SYNTH_OVERRIDES
from helpers.plugins import GOOD_PLUGIN, write_distribution
from helpers.worlds import linked_copy, own_file

PIPKIT = str(Path(sys.executable).with_name("pipkit"))
TINY_DATA = [f"data.synthetic.{k}={v}" for k, v in TINY_SYNTH_OVERRIDES.items()]


def pipkit(*args: str, cwd: Path, env: dict[str, str] | None = None, timeout: int = 300):
    environ = dict(os.environ, PIPKIT_CACHE_DIR=str(cwd / "cache"), PIPKIT_LOG_DIR=str(cwd / "outputs"))
    environ.update(env or {})
    return subprocess.run([PIPKIT, *args], cwd=cwd, capture_output=True, text=True, env=environ, timeout=timeout)


def pipkit_in_process(*args: str, cwd: Path, monkeypatch: pytest.MonkeyPatch,
                      capsys: pytest.CaptureFixture[str]) -> subprocess.CompletedProcess:
    """``pipkit ARGS`` by the console script's ``main`` in this process, with :func:`pipkit`'s
    environment and working directory: its exit code, stdout and stderr."""
    from hydra.core.global_hydra import GlobalHydra

    from pipkit import cli

    monkeypatch.chdir(cwd)
    monkeypatch.setenv("PIPKIT_CACHE_DIR", str(cwd / "cache"))
    monkeypatch.setenv("PIPKIT_LOG_DIR", str(cwd / "outputs"))
    monkeypatch.setattr(sys, "argv", [PIPKIT, *args])
    capsys.readouterr()
    code: int | str | None = 0
    try:
        cli.main(list(args))
    except SystemExit as exc:
        code = exc.code
    finally:
        GlobalHydra.instance().clear()
    out = capsys.readouterr()
    return subprocess.CompletedProcess([PIPKIT, *args], code, out.out, out.err)


def assert_one_line_error(proc, *needles: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("pipkit: error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert "Traceback" not in proc.stderr


def test_help_lists_the_commands(tmp_path: Path) -> None:
    """`pipkit --help` prints every command."""
    out = pipkit("--help", cwd=tmp_path)
    assert out.returncode == 0
    for command in ("synth", "prepare", "viz", "list", "train", "predict", "anchors", "diagnose-agents",
                    "diagnose-map", "val-curve"):
        assert f"  {command} " in out.stdout


def test_unknown_command_suggests(tmp_path: Path) -> None:
    """A misspelled command is one line with a suggestion."""
    assert_one_line_error(pipkit("prepar", cwd=tmp_path), "unknown command 'prepar'", "did you mean 'prepare'")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["synth", "sed=3"], "unknown config key 'sed'; did you mean 'seed'"),
        (["synth", "seed=three"], "config key 'seed' expects an integer, got 'three'"),
        (["prepare", "data=nuscene"], "unknown option 'nuscene' for config group 'data'"),
        (["synth", "data.synthetic.image_width=-5"], "image_width"),
        (["prepare", "data.root=/data/nuscenes"], "data.root=/data/nuscenes would be ignored: data.synthetic "
                                                  "generates the world it reads; for a nuScenes-format root write "
                                                  "data=nuscenes data.root=..."),
    ],
    ids=["unknown-key", "wrong-type", "unknown-group-option", "bad-world-value", "root-beside-synthetic"],
)
def test_bad_config_fails_before_any_work(tmp_path: Path, args: list[str], needle: str) -> None:
    """A bad key, type, option or value is one line naming it, and nothing is written."""
    out = pipkit(*args, f"root={tmp_path / 'world'}" if args[0] == "synth" else "force=false", cwd=tmp_path)
    assert_one_line_error(out, needle)
    assert not (tmp_path / "world").exists() and not (tmp_path / "cache").exists()


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("model.det_head.velocity.frame_interval_s=0",
         "det_velocity 'track': frame_interval_s must be in (0, inf), got 0"),
        ("model.bev_encoder.bev_shape=[0,0]", "bev_encoder 'bevformer': bev_shape must be 2 positive integers"),
        ("data.history_stride=0", "data.history_stride must be an integer >= 1, got 0"),
        # the demo's class-agnostic heatmap peaks give at most one query per cell of the 16 x 16 grid, upsampled 2x
        ("model.num_agent_queries=1100", "model.det_head: num_queries=1100 heatmap queries do not fit a 32x32 BEV "
                                         "(a 16x16 BEV upsampled 2x) with peak_mode='class_agnostic' (at most 1024)"),
        ("model.det_head.queries.peak_mode=per_cell",
         "det_query_init 'heatmap': peak_mode must be one of per_class, class_agnostic, got 'per_cell'"),
        ("model.num_modes=0", "model.num_modes must be a positive integer, got 0"),
        ("model.num_future_steps=0", "model.num_future_steps must be a positive integer, got 0"),
    ],
    ids=["component-value", "bev-shape", "resolver-value", "queries-over-cells", "peak-mode", "zero-modes",
         "zero-future-steps"],
)
def test_a_bad_model_value_is_one_line_before_any_work(tmp_path: Path, override: str, needle: str,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """A value a component's constructor (or a config resolver) refuses is one line naming it, not a
    traceback, and no run directory or table is written."""
    out = pipkit_in_process("bench", *TINY_MODEL, "device=cpu", override, f"out={tmp_path / 'b' / 'bench.json'}",
                            cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, needle)
    assert not (tmp_path / "b").exists()


def test_synth_writes_a_world_and_reuses_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """`pipkit synth root=DIR seed=N` writes a nuScenes-format root; a second call (by the console
    script's main in this process) reuses it."""
    root = tmp_path / "world"
    args = ["synth", f"root={root}", "seed=7", *TINY_DATA]
    out = pipkit(*args, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert (root / "v1.0-trainval" / "sample.json").is_file() and (root / "splits.json").is_file()
    assert len(list((root / "samples" / "CAM_FRONT").glob("*.jpg"))) == 36
    again = pipkit_in_process(*args, cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert again.returncode == 0 and "True" in again.stdout  # cached


def test_synth_refuses_a_foreign_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """Writing into a non-empty directory that is not a pipkit world fails and touches nothing."""
    foreign = tmp_path / "real_nuscenes"
    (foreign / "v1.0-trainval").mkdir(parents=True)
    (foreign / "v1.0-trainval" / "scene.json").write_text("[]")
    out = pipkit_in_process("synth", f"root={foreign}", *TINY_DATA, cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, str(foreign))
    assert sorted(p.name for p in foreign.rglob("*")) == ["scene.json", "v1.0-trainval"]


def test_prepare_prints_the_documented_json(tmp_path: Path, tiny_synth_root: Path) -> None:
    """`pipkit prepare data=nuscenes data.root=DIR` ends with one JSON object of counts."""
    out = pipkit("prepare", "data=nuscenes", f"data.root={tiny_synth_root}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(stats) == {"samples", "boxes_per_class", "agents_with_full_future", "map_elements_per_class",
                          "skipped", "dropped_records", "index"}
    assert stats["samples"] == {"train": 24, "val": 12}
    assert Path(stats["index"]).is_file()


def test_prepare_skips_and_counts_bad_images(tmp_path: Path, tiny_synth_root: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A missing camera file and a truncated JPEG are skipped and counted, not fatal (by the console
    script's main in this process; the case above runs the console script)."""
    root = linked_copy(tiny_synth_root, tmp_path / "root")
    files = sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))
    files[3].unlink()
    corrupt = own_file(root, files[5].relative_to(root))
    corrupt.write_bytes(corrupt.read_bytes()[:200])
    out = pipkit_in_process("prepare", "data=nuscenes", f"data.root={root}", cwd=tmp_path, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert out.returncode == 0, out.stderr
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    assert sum(stats["skipped"].values()) == 2, stats["skipped"]
    assert sum(stats["samples"].values()) == 36 - 2


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["data=nuscenes", "data.root=/no/such/root"], "/no/such/root"),
        pytest.param(["data=nuscenes", "data.root=NOTNUSC"], "v1.0-trainval", marks=pytest.mark.slow),
        pytest.param(["data=nuscenes", "data.root=TINY", "data.name=nuscens"], "did you mean 'nuscenes'",
                     marks=pytest.mark.slow),
    ],
    ids=["missing-root", "not-nuscenes", "unknown-registry-name"],
)
def test_prepare_bad_roots_are_one_line(tmp_path: Path, tiny_synth_root: Path, args: list[str], needle: str) -> None:
    """A missing root, a root that is not nuScenes-format, an unknown dataset name: one line each."""
    (tmp_path / "NOTNUSC").mkdir()
    (tmp_path / "NOTNUSC" / "readme.txt").write_text("not a dataset")
    args = [a.replace("NOTNUSC", str(tmp_path / "NOTNUSC")).replace("TINY", str(tiny_synth_root)) for a in args]
    command = "viz" if any("data.name" in a for a in args) else "prepare"
    out = pipkit(command, *(["sample"] if command == "viz" else []), *args, cwd=tmp_path)
    assert_one_line_error(out, needle)


def test_viz_sample_draws_one_index_or_a_list_in_one_process(tmp_path: Path, tiny_synth_root: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """`index=2 out=FILE` writes a PNG with the 2x3 camera grid and the BEV panel; `indices=[0,2]` with
    `%d` in `out` writes one per index (what `make demo` runs); a list with one index out of range
    writes none of them; a list with an `out` lacking `%d` is refused."""
    common = ("viz", "sample", "data=nuscenes", f"data.root={tiny_synth_root}")
    png = tmp_path / "one" / "gt.png"
    out = pipkit_in_process(*common, "index=2", f"out={png}", cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert out.returncode == 0, out.stderr
    image = cv2.imread(str(png))
    assert image is not None and image.shape[1] >= 3 * 480 and image.shape[0] >= 2 * 270
    assert image.std() > 10  # not a blank canvas
    pattern = tmp_path / "pics" / "gt_%d.png"
    out = pipkit_in_process(*common, "indices=[0,2]", f"out={pattern}", cwd=tmp_path, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in (tmp_path / "pics").iterdir()) == ["gt_0.png", "gt_2.png"]
    assert all(cv2.imread(str(tmp_path / "pics" / n)).std() > 10 for n in ("gt_0.png", "gt_2.png"))
    bad = tmp_path / "bad" / "gt_%d.png"
    out = pipkit_in_process(*common, "indices=[1,999]", f"out={bad}", cwd=tmp_path, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert_one_line_error(out, "index=999", "has 12 samples")
    assert not (tmp_path / "bad").exists()
    out = pipkit_in_process(*common, "indices=[0,1]", f"out={tmp_path / 'one.png'}", cwd=tmp_path,
                            monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, "must hold %d")
    assert not (tmp_path / "one.png").exists()


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_viz_index_out_of_range(tmp_path: Path, tiny_synth_root: Path) -> None:
    """An index past the split's end names the index and the split size; no file is written."""
    out = pipkit("viz", "sample", "data=nuscenes", f"data.root={tiny_synth_root}", "index=999",
                 f"out={tmp_path / 'x.png'}", cwd=tmp_path)
    assert_one_line_error(out, "index=999", "has 12 samples")
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    ("command", "option"),
    [(["bench", "experiment=demo", "device=cpu"], "out"), (["viz", "sample"], "out"), (["synth"], "root")],
    ids=["bench-out", "viz-out", "synth-root"],
)
def test_an_output_path_under_a_file_is_one_line_before_any_work(command: list[str], option: str, tmp_path: Path,
                                                                tiny_synth_root: Path,
                                                                monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """An output path whose parent is a file is named (the option, the path and the file in the way) before a
    model is built or a world generated, and nothing is written beside it."""
    blocker = tmp_path / "afile"
    blocker.write_text("not a directory")
    data = ["data=nuscenes", f"data.root={tiny_synth_root}"] if command[0] == "viz" else []
    target = blocker / "sub" / "out.x"
    out = pipkit_in_process(*command, *data, f"{option}={target}", cwd=tmp_path, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert_one_line_error(out, f"{option}={target}: {blocker} is a file, not a directory")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "outputs") == ["afile"]  # no cache, no world
    written = [p for p in (tmp_path / "outputs").rglob("*")
               if p.is_file() and ".hydra" not in p.parts and not p.name.endswith(".log")]
    assert not written, written  # only Hydra's records of the run: its config and its log


def test_a_path_the_system_refuses_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """An OSError on a path that no early check foresees (here a directory under /proc, which the kernel
    refuses) is one line naming the path, not a traceback."""
    if not Path("/proc/self").is_dir():
        pytest.skip("needs Linux /proc")
    target = Path("/proc") / f"pipkit-test-{os.getpid()}" / "world"
    out = pipkit_in_process("synth", f"root={target}", *TINY_DATA, cwd=tmp_path, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert_one_line_error(out, f"{target.parent}: No such file or directory")


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_list_shows_builtins_and_a_plugin_with_its_config(tmp_path: Path) -> None:
    """An installed plugin shows in `pipkit list` and its Hydra file is selectable by override."""
    site = tmp_path / "site"
    site.mkdir()
    write_distribution(site, "pipkit-tiny-plugin", "pipkit_tiny_plugin", GOOD_PLUGIN, "pipkit_tiny_plugin:PLUGIN")
    env = {"PYTHONPATH": str(site)}
    listed = pipkit("list", cwd=tmp_path, env=env)
    assert listed.returncode == 0, listed.stderr
    assert "nuscenes" in listed.stdout and "builtin" in listed.stdout
    row = next(ln for ln in listed.stdout.splitlines() if "tiny_plugin_decoder" in ln)
    assert "pipkit-tiny-plugin" in row and "tpd" in row
    cfg = pipkit("train", "model/traj_decoder=tiny_plugin_decoder", "--cfg", "job", cwd=tmp_path, env=env)
    assert cfg.returncode == 0, cfg.stderr
    assert "name: tiny_plugin_decoder" in cfg.stdout and "width: 4" in cfg.stdout
    missing = pipkit("train", "model/traj_decoder=tiny_plugin_decoder", "--cfg", "job", cwd=tmp_path)
    assert_one_line_error(missing, "unknown option 'tiny_plugin_decoder'")


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_list_one_kind_and_a_bad_kind(tmp_path: Path) -> None:
    """`pipkit list KIND` keeps to that kind; a misspelled kind is one line with a suggestion."""
    out = pipkit("list", "map_filter", cwd=tmp_path)
    assert out.returncode == 0 and "score_distance" in out.stdout and "nuscenes" not in out.stdout
    assert_one_line_error(pipkit("list", "map_filtr", cwd=tmp_path), "did you mean 'map_filter'")


def test_installed_wheel_finds_its_config_anywhere(tmp_path: Path) -> None:
    """The config tree ships in the wheel: an installed pipkit composes from any directory."""
    if shutil.which("git") is None:
        pytest.skip("git is needed to export the source tree")
    repo = Path(__file__).resolve().parents[1]
    wheel_dir = tmp_path / "wheel"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", str(wheel_dir), str(repo)],
        capture_output=True, text=True, timeout=300,
    )
    if build.returncode != 0:
        pytest.skip(f"wheel build unavailable here: {build.stderr[-300:]}")
    import zipfile

    wheel = next(wheel_dir.glob("pipkit-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "pipkit/conf/train.yaml" in names and "pipkit/conf/model/pip.yaml" in names


TINY_MODEL = [
    "experiment=demo", "data.image_size=[64,112]", "data.num_workers=0", "data.batch_size=2",
    "model.embed_dims=32", "model.num_agent_queries=12", "model.num_modes=3",
    "model.bev_encoder.bev_shape=[16,16]", "model.map_head.num_instances=6", "model.map_head.num_points=8",
    "trainer.limit_val_batches=1", "trainer.num_sanity_val_steps=0", "trainer.log_every_n_steps=1",
    "loss.motion.anchors_m=[[0,0],[20,0],[-20,0]]",  # the demo's anchor assignment, one anchor per mode
]


def _global_step(ckpt: Path) -> int:
    import torch

    return int(torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"])


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory, tiny_synth_root: Path) -> tuple[Path, Path]:
    """``(cwd, last.ckpt)`` of `pipkit train` for 2 steps with a validation at step 2, run once per module
    (the tests that read it share an xdist group, so one worker runs them all)."""
    cwd = tmp_path_factory.mktemp("trained")
    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "predict_after_fit=false"]
    first = pipkit("train", *data, "trainer.max_steps=2", "trainer.val_check_interval=2", cwd=cwd, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    (ckpt,) = (cwd / "outputs" / "train").glob("*/checkpoints/last.ckpt")
    return cwd, ckpt


@pytest.mark.xdist_group("trained_run")
def test_train_resumes_from_last_checkpoint(tmp_path: Path, tiny_synth_root: Path, trained_run,
                                            monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """`pipkit train` (the fixture's console script) writes last.ckpt and CSV logs; `ckpt_path=last`
    continues the step count (by the console script's main in this process)."""
    cwd, ckpt = trained_run
    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "predict_after_fit=false"]
    assert _global_step(ckpt) == 2
    metrics = next((cwd / "outputs" / "train").glob("*/csv/version_0/metrics.csv")).read_text()
    assert "loss/total" in metrics and "loss_weighted/mot_reg" in metrics and "val/loss" in metrics
    header = metrics.splitlines()[0].split(",")
    assert {"val/EPA", "val/minADE", "val/minFDE", "val/MR", "val/det_mAP", "val/map_mAP", "val/cv_minFDE"} <= set(header)
    # resume in a copy of the run's outputs, so the shared run stays as the other tests expect it
    shutil.copytree(cwd / "outputs", tmp_path / "outputs")
    shutil.copytree(cwd / "cache", tmp_path / "cache")
    first = next((tmp_path / "outputs" / "train").glob("*/checkpoints/last.ckpt"))
    second = pipkit_in_process("train", *data, "trainer.max_steps=4", "ckpt_path=last", cwd=tmp_path,
                               monkeypatch=monkeypatch, capsys=capsys)
    assert second.returncode == 0, second.stderr[-3000:]
    assert f"resuming from {first}" in second.stdout
    ckpts = sorted((tmp_path / "outputs" / "train").glob("*/checkpoints/last.ckpt"))
    assert len(ckpts) == 2 and _global_step(ckpts[-1]) == 4 and _global_step(first) == 2


def test_a_loss_that_turns_nan_is_one_line_naming_step_and_kept_checkpoint(tmp_path: Path, tiny_synth_root: Path,
                                                                             monkeypatch: pytest.MonkeyPatch,
                                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A learning rate of 1e9 blows the weights up after the first step: `pipkit train` stops with one line
    naming the loss term, the step and the kept last.ckpt, which holds the step before (saved after the last
    step with a finite loss, and nothing after it)."""
    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "predict_after_fit=false"]
    out = pipkit_in_process("train", *data, "trainer.max_steps=6", "optim.lr=1e9",
                            "+callbacks.model_checkpoint.every_n_train_steps=1", cwd=tmp_path,
                            monkeypatch=monkeypatch, capsys=capsys)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-3000:]
    last = [ln for ln in out.stderr.splitlines() if ln.strip()][-1]  # Lightning's INFO lines come before
    found = re.fullmatch(r"pipkit: error: loss/\w+ is (nan|inf|-inf) at step (\d+); training stopped before this "
                         r"step's update, its last checkpoint (\S+) is kept", last)
    assert found, last
    step, ckpt = int(found[2]), Path(found[3])
    assert ckpt.name == "last.ckpt" and ckpt.is_relative_to(tmp_path / "outputs")
    assert step >= 1 and _global_step(ckpt) == step
    assert max(_global_step(p) for p in ckpt.parent.glob("*.ckpt")) == step


def _model_params(ckpt: Path, part: str) -> dict:
    """The trainable tensors of one model part (no norm statistics, which a train step updates at any lr)."""
    import torch

    weights = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]
    return {k: v for k, v in weights.items() if k.startswith(f"model.{part}.") and v.is_floating_point()
            and "running_" not in k}


@pytest.mark.xdist_group("trained_run")
def test_train_init_from_starts_a_new_run_from_named_parts(tmp_path: Path, tiny_synth_root: Path, trained_run,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """`init_from=CKPT init_modules=[backbone,det_head]`: a new run (step count from 0) whose backbone and
    det head start from the checkpoint, while the other parts get this run's own initialization
    (by the console script's main in this process)."""
    import torch

    source = trained_run[1]
    shutil.copytree(trained_run[0] / "cache", tmp_path / "cache")
    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "predict_after_fit=false"]
    # another seed, so a fresh part cannot match the source by chance; a tiny lr, so one step keeps the copy
    out = pipkit_in_process("train", *data, f"init_from={source}", "init_modules=[backbone,det_head]", "seed=7",
                            "optim.lr=1e-9", "trainer.max_steps=1", cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert out.returncode == 0, out.stderr[-3000:]
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith(f"init_from={source}: loaded backbone ("))
    assert "det_head (" in line and "initialized afresh: bev_encoder" in line and "map_head" in line.split("afresh")[1]
    (ckpt,) = (tmp_path / "outputs" / "train").glob("*/checkpoints/last.ckpt")
    assert _global_step(ckpt) == 1
    for part in ("backbone", "det_head"):
        before, after = _model_params(source, part), _model_params(ckpt, part)
        assert before.keys() == after.keys() and all(torch.allclose(before[k], after[k], atol=1e-6) for k in before)
    before, after = _model_params(source, "map_head"), _model_params(ckpt, "map_head")
    assert max((before[k] - after[k]).abs().max().item() for k in before) > 1e-2


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["init_from=nowhere.ckpt"], "init_from=nowhere.ckpt: no such checkpoint file"),
        (["init_from=nowhere.ckpt", "ckpt_path=last"], "init_from and ckpt_path exclude each other"),
        (["init_modules=[backbone]"], "init_modules needs init_from=CKPT"),
    ],
    ids=["missing-file", "with-resume", "modules-alone"],
)
def test_init_from_mistakes_are_one_line_before_any_work(tmp_path: Path, tiny_synth_root: Path, extra: list[str],
                                                         needle: str, monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """A wrong init_from is named in one line before the index is built or a checkpoint written."""
    out = pipkit_in_process("train", "data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, *extra,
                            cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, needle)
    assert not (tmp_path / "cache").exists() and not list((tmp_path / "outputs").rglob("*.ckpt"))


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["picture_samples=best"], "picture_samples must be one of first, spread, got 'best'"),
        (["num_pictures=-1"], "num_pictures must be an integer >= 0, got -1"),
    ],
    ids=["unknown-rule", "negative-count"],
)
def test_picture_options_are_checked_before_training(tmp_path: Path, tiny_synth_root: Path, extra: list[str],
                                                     needle: str, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """A wrong picture option fails in one line before training, not after it."""
    out = pipkit_in_process("train", "data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL,
                            "predict_after_fit=true", *extra, cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, needle)
    assert not (tmp_path / "cache").exists() and not list((tmp_path / "outputs").rglob("*.ckpt"))


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("data.bev_rotation.max_deg=200", "data.bev_rotation.max_deg must be a number in [0, 180], got 200"),
        ("data.bev_rotation.warp_images=sometimes",
         "config key 'data.bev_rotation.warp_images' expects true or false, got 'sometimes'"),
        ("trainer.devices=0", "trainer (accelerator=cpu, devices=0, strategy=auto): `Trainer(devices=0)` value is "
                              "not a valid input using cpu accelerator"),
        pytest.param("trainer=ddp", "trainer (accelerator=gpu, devices=8, strategy=DDPStrategy): No supported gpu "
                                    "backend found!; this machine has no GPU: use trainer=cpu, or trainer=ddp_sim",
                     marks=pytest.mark.skipif(torch.cuda.is_available(), reason="the machine has a GPU")),
    ],
    ids=["max-deg-past-180", "warp-images-not-a-bool", "zero-cpu-devices", "ddp-without-gpus"],
)
def test_a_bad_train_option_is_one_line_before_any_work(override: str, needle: str, tmp_path: Path,
                                                        tiny_synth_root: Path, monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """A bad data.bev_rotation field, or trainer settings Lightning refuses (no devices; the 8-GPU preset on a
    machine without one, named by accelerator, devices and strategy instead of Hydra's instantiate traceback),
    is one line before the index is built or a checkpoint written."""
    out = pipkit_in_process("train", "data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL,
                            override, cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, needle)
    assert not (tmp_path / "cache").exists() and not list((tmp_path / "outputs").rglob("*.ckpt"))


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["loss.weights.bev_depth=1.0"],
         "loss.weights.bev_depth=1.0 needs data.lidar_depth=true (the LIDAR_TOP points it trains the depth on)"),
        (["loss.weights.bev_depth=1.0", "data.lidar_depth=true"],
         "loss.weights.bev_depth > 0 needs a bev_encoder that predicts depth (model/bev_encoder=lss "
         "model.bev_encoder.depth_supervision=true)"),
    ],
    ids=["without-lidar-points", "encoder-without-depth"],
)
def test_a_bad_depth_setup_is_one_line_before_training(overrides: list[str], needle: str, tmp_path: Path,
                                                       tiny_synth_root: Path, monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """A weighted bev_depth without the LIDAR_TOP points, or with an encoder that predicts no depth (the demo's
    bevformer), is named in one line before a checkpoint is written."""
    out = pipkit_in_process("train", "data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, *overrides,
                            cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, needle)
    assert not list((tmp_path / "outputs").rglob("*.ckpt"))


def test_train_with_depth_supervised_lss(tmp_path: Path, tiny_synth_root: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """`pipkit train` as a user types the README's depth supervision: LSS with depth_supervision, the LIDAR_TOP
    points read by the data module, bev_depth weighted; one train and one val batch log its term."""
    out = pipkit_in_process("train", "data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "debug=fdr",
                            "predict_after_fit=false", "model/bev_encoder=lss", "model.bev_encoder.depth_supervision=true",
                            "data.lidar_depth=true", "loss.weights.bev_depth=1.0", cwd=tmp_path, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "loss/bev_depth_epoch" in out.stdout and "val/loss/bev_depth" in out.stdout


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_train_fast_dev_run_predicts_and_draws(tmp_path: Path, tiny_synth_root: Path) -> None:
    """debug=fdr runs one batch through fit and predict and writes a prediction picture."""
    out = pipkit("train", "data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "debug=fdr",
                 "num_pictures=1", cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "loss/total_epoch" in out.stdout  # the summary table survives predict()
    (png,) = (tmp_path / "outputs" / "train").glob("*/pictures/val_*.png")  # the first full-history val sample
    assert cv2.imread(str(png)).shape[:2] == (560, 560)
    assert next((tmp_path / "outputs" / "train").glob("*/predictions.pkl")).stat().st_size > 0


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_train_ddp_sim_runs_two_gloo_processes(tmp_path: Path, tiny_synth_root: Path) -> None:
    """trainer=ddp_sim trains and validates with 2 CPU processes on gloo; one summary, one run directory.
    The train frames are drawn by turned_sampling's weighted sampler, which each rank builds in its group."""
    out = pipkit("train", "data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "trainer=ddp_sim",
                 "data.turned_sampling.weight=4", "trainer.max_steps=2", "trainer.val_check_interval=2",
                 "predict_after_fit=false", cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "[rank0]" in out.stderr and "[rank1]" in out.stderr  # torch's DDP reducer names both ranks
    assert out.stdout.count("pipkit train") == 1  # rank 0 prints the summary, rank 1 does not
    runs = list((tmp_path / "outputs" / "train").iterdir())
    assert len(runs) == 1 and _global_step(runs[0] / "checkpoints" / "last.ckpt") == 2
    assert "val/EPA" in out.stdout  # the val metrics were synced over both ranks and summarized


@pytest.mark.xdist_group("trained_run")
def test_predict_and_eval_a_checkpoint(tmp_path: Path, tiny_synth_root: Path, trained_run,
                                      monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """`pipkit predict ckpt_path=...` writes one record per val sample with the documented fields;
    `pipkit eval ckpt_path=...` writes metrics.json / metrics.md with the model, the baseline and the devkit
    (predict by the console script's main in this process, eval as a user runs it)."""
    import pickle

    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL]
    ckpt = trained_run[1]
    shutil.copytree(trained_run[0] / "cache", tmp_path / "cache")  # the prepared index: not built again
    target = tmp_path / "preds.pkl"
    in_process = {"cwd": tmp_path, "monkeypatch": monkeypatch, "capsys": capsys}
    out = pipkit_in_process("predict", *data, f"ckpt_path={ckpt}", f"out={target}", **in_process)  # eval: below
    assert out.returncode == 0, out.stderr[-3000:]
    records = pickle.loads(target.read_bytes())
    assert len(records) == 12
    rec = records[0]
    assert {"boxes", "scores", "labels", "trajs", "mode_scores", "map_pts", "map_scores", "map_labels",
            "meta"} <= set(rec)
    assert rec["boxes"].shape[1] == 9 and rec["trajs"].shape[1:] == (3, 12, 2)
    # streaming=false recomputes every window: the same records, in the same (scene, time) order
    recomputed = tmp_path / "recomputed.pkl"
    off = pipkit_in_process("predict", *data, f"ckpt_path={ckpt}", "streaming=false", f"out={recomputed}", **in_process)
    assert off.returncode == 0, off.stderr[-3000:]
    assert [r["meta"]["sample_token"] for r in pickle.loads(recomputed.read_bytes())] == [
        r["meta"]["sample_token"] for r in records]
    assert_one_line_error(pipkit_in_process("predict", *data, f"ckpt_path={ckpt}", "streaming=maybe", **in_process),
                          "'streaming' expects true or false")
    missing = pipkit_in_process("predict", *data, f"ckpt_path={tmp_path / 'nope.ckpt'}", **in_process)
    assert_one_line_error(missing, "nope.ckpt")
    # the demo's frames are 2 key frames apart: data 1 apart would halve the velocity it reads
    other = pipkit_in_process("predict", *data, f"ckpt_path={ckpt}", "data.history_stride=1",
                              f"out={tmp_path / 'other.pkl'}", **in_process)
    assert_one_line_error(other, "was trained with data.history_stride=2", "add data.history_stride=2")
    assert not (tmp_path / "other.pkl").exists()
    # the model and loss come from the checkpoint: TINY_MODEL's model.* overrides above repeat its values and
    # pass, one that differs would be ignored and is refused
    differs = pipkit_in_process("predict", *data, f"ckpt_path={ckpt}", "loss.weights.map_reg=9.0",
                                f"out={tmp_path / 'differs.pkl'}", **in_process)
    assert_one_line_error(differs, "loss.weights.map_reg=9.0: ckpt_path=", "was trained with loss.weights.map_reg=2.0")
    assert not (tmp_path / "differs.pkl").exists()
    # postprocess.nms_radius_m replaces the checkpoint's 0 (off): a 40 m circle NMS keeps fewer agents
    nms_target = tmp_path / "nms.pkl"
    nms = pipkit_in_process("predict", *data, f"ckpt_path={ckpt}", "postprocess.nms_radius_m=40",
                            f"out={nms_target}", **in_process)
    assert nms.returncode == 0, nms.stderr[-3000:]
    kept = [len(r["boxes"]) for r in pickle.loads(nms_target.read_bytes())]
    assert all(k <= len(r["boxes"]) for k, r in zip(kept, records, strict=True)) and sum(kept) < sum(
        len(r["boxes"]) for r in records)
    bad_nms = pipkit_in_process("predict", *data, f"ckpt_path={ckpt}", "postprocess.nms_radius_m=-1",
                                f"out={tmp_path / 'bad_nms.pkl'}", **in_process)
    assert_one_line_error(bad_nms, "postprocess.nms_radius_m must be a distance >= 0 (m; 0 = off), got -1")
    assert not (tmp_path / "bad_nms.pkl").exists()

    ev = pipkit("eval", *data, f"ckpt_path={ckpt}", "metrics.protocol=vad", cwd=tmp_path, timeout=600)
    assert ev.returncode == 0, ev.stderr[-3000:]
    (run,) = (tmp_path / "outputs" / "eval").iterdir()
    report = json.loads((run / "metrics.json").read_text())
    assert report["protocol"] == "vad" and report["split"] == "val" and report["num_samples"] == 12
    # eval streams by default: each val scene's first frames (history padding) recompute, the rest stream
    stream = report["streaming"]
    assert stream["enabled"] and stream["streamed"] > 0 and stream["streamed"] + stream["recomputed"] == 12
    assert {"EPA", "minADE", "minFDE", "MR", "EPA_pedestrian", "det_mAP", "map_mAP"} <= set(report["model"])
    assert {"EPA", "minADE", "minFDE", "MR"} <= set(report["baseline"])
    assert {"mAP", "NDS", "mATE"} <= set(report["devkit"]) and 0.0 <= report["devkit"]["NDS"] <= 1.0
    table = (run / "metrics.md").read_text()
    assert "protocol `vad`" in table and "| minFDE |" in table and "devkit NDS" in table
    assert "constant-velocity baseline" in ev.stdout
    assert "motion metrics: 12 samples scored, 0 dropped" in ev.stdout  # vad keeps every sample
    # pip drops the samples whose scene holds fewer than T_f key frames after them, and says how many
    ev_pip = pipkit_in_process("eval", *data, f"ckpt_path={ckpt}", "devkit=false", **in_process)
    assert ev_pip.returncode == 0, ev_pip.stderr[-3000:]
    line = next(ln for ln in ev_pip.stdout.splitlines() if ln.startswith("motion metrics: "))
    scored, dropped = (int(w) for w in line.replace(",", "").split() if w.isdigit())
    assert scored + dropped == 12 and dropped > 0 and line.endswith("too few key frames after them in their scene")
    assert_one_line_error(pipkit_in_process("eval", *data, **in_process), "ckpt_path")
    bad = tmp_path / "notes.ckpt"  # a file that is not a checkpoint: named, not torch's unpickling traceback
    bad.write_text("not a checkpoint")
    not_one = f"ckpt_path={bad}: not a pipkit checkpoint"
    assert_one_line_error(pipkit_in_process("eval", *data, f"ckpt_path={bad}", **in_process), not_one)
    assert_one_line_error(pipkit_in_process("predict", *data, f"ckpt_path={bad}", **in_process), not_one)


@pytest.mark.slow  # two processes each load the model and stream: ~1 min on 2 cores
@pytest.mark.xdist_group("trained_run")
def test_eval_under_ddp_streams_each_ranks_share_of_the_scenes(tmp_path: Path, tiny_synth_root: Path,
                                                              trained_run) -> None:
    """`pipkit eval trainer=ddp_sim`: 2 gloo processes keep the scene sampler (the tiny val split's one scene is
    cut in two time-contiguous halves), stream within their share though they run different step counts, and
    the report scores every val sample once."""
    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL]
    shutil.copytree(trained_run[0] / "cache", tmp_path / "cache")
    ev = pipkit("eval", *data, f"ckpt_path={trained_run[1]}", "trainer=ddp_sim", "devkit=false", cwd=tmp_path,
                timeout=600)
    assert ev.returncode == 0, ev.stderr[-3000:]
    # each rank prints its own count: 6 frames, the first 2 (history_stride 2) with no state to stream from
    inference = sorted(ln for ln in ev.stdout.splitlines() if ln.startswith("inference: "))
    assert inference == ["inference: 4 samples streamed, 2 recomputed over their window"] * 2, ev.stdout[-3000:]
    # the metrics are synced: both ranks' reports count the 12 val samples
    motion = [ln for ln in ev.stdout.splitlines() if ln.startswith("motion metrics: ")]
    assert len(motion) == 2 and all(sum(int(w) for w in ln.replace(",", "").split() if w.isdigit()) == 12
                                    for ln in motion), motion


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_training_names_an_image_that_broke_after_prepare(tmp_path: Path, tiny_synth_root: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """An image corrupted after prepare stops training with one line naming the file (from a worker)."""
    from pipkit.commands.build import build_datamodule
    from pipkit.config import compose

    root = linked_copy(tiny_synth_root, tmp_path / "root")
    data = ["data=nuscenes", f"data.root={root}", "data.num_history_frames=2"]  # a history frame, as experiment=demo has
    model = [o.replace("data.num_workers=0", "data.num_workers=1") for o in TINY_MODEL]
    monkeypatch.setenv("PIPKIT_CACHE_DIR", str(tmp_path / "cache"))  # where pipkit() points the training
    build_datamodule(compose("train", [*data, *model]), lightning=False).prepare_data()  # the training's own index
    for path in (root / "samples").rglob("*.jpg"):  # every image: whichever the sampler draws first
        own_file(root, path.relative_to(root)).write_bytes(b"not a jpeg")
    out = pipkit("train", *data, *model, "trainer.max_steps=1", cwd=tmp_path, timeout=600)
    assert out.returncode == 2, out.stderr[-2000:]
    last = [ln for ln in out.stderr.splitlines() if ln.strip()][-1]  # Lightning's own warnings come before
    assert last.startswith(f"pipkit: error: {root / 'samples'}") and last.endswith(".jpg: cannot read image"), last
    assert "Traceback" not in out.stderr
    # Prepared afresh (another T_h), every sample is skipped: the split is empty, said in one line.
    empty = pipkit("train", "data=nuscenes", f"data.root={root}", *model, "data.num_history_frames=1",
                   "trainer.max_steps=1", cwd=tmp_path)
    assert empty.returncode == 2, empty.stderr[-2000:]
    last = [ln for ln in empty.stderr.splitlines() if ln.strip()][-1]
    assert "split 'train' has no usable samples" in last and "corrupt_jpeg" in last, last
