"""W&B for teams, with real offline runs read back from their files: metric keys, config, images and
table; one group per multirun; a resumed training reopens its run; a failing training finishes its run."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers.wandb_files import read_run
from helpers.worlds import linked_copy, own_file
from test_cli import TINY_MODEL, pipkit, pipkit_in_process

OFFLINE = {"WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_DISABLE_GIT": "true"}


def _runs(where: Path) -> list[Path]:
    return sorted(where.rglob("offline-run-*"), key=lambda p: p.name)


def test_offline_run_holds_metrics_config_and_pictures(tmp_path: Path, tiny_synth_root: Path,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """A tiny training with logger=wandb writes an offline run holding loss/val keys, the resolved config,
    the git commit and pipkit version, val BEV images (PNG files) and the per-sample table (by the console
    script's main in this process; the slow tier's W&B cases run the console script)."""
    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "logger=wandb", "predict_after_fit=false"]
    for key, value in OFFLINE.items():
        monkeypatch.setenv(key, value)
    first = pipkit_in_process("train", *data, "trainer.max_steps=2", "trainer.val_check_interval=2", cwd=tmp_path,
                              monkeypatch=monkeypatch, capsys=capsys)
    assert first.returncode == 0, first.stderr[-3000:]
    (run_dir,) = (tmp_path / "outputs" / "train").iterdir()
    (offline,) = _runs(run_dir)
    run = read_run(offline)
    assert {"loss/total_step", "train/loss_step", "val/loss", "val/EPA", "val/minFDE", "val/det_mAP", "val/map_mAP", "val/cv_minFDE", "lr-AdamW/pg1",
            "val/bev", "val/samples"} <= {k.split("/_")[0] for k in run["history_keys"]} | run["history_keys"]
    assert run["config"]["config"]["model"]["embed_dims"] == 32 and run["config"]["pipkit_version"]
    assert "git_commit" in run["config"] and run["exit_code"] == 0
    assert list((offline / "files" / "media" / "images").glob("val/bev_*.png"))
    assert list((offline / "files" / "media" / "table").rglob("*.table.json"))
    assert (run_dir / "wandb_run_id").read_text().strip() == run["id"]
    assert list((run_dir / "val_pictures").rglob("*.png"))  # the same pictures as files


def test_the_demo_config_with_loader_workers_and_turned_samples_logs_to_wandb(
        tmp_path: Path, tiny_synth_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As users run it: the console script, `experiment=demo` with a loader worker (`data.num_workers=1`), every
    training sample turned (`data.bev_rotation.share=1`, so the worker loads the nuScenes map API, which imports
    scikit-learn, a library W&B's import hooks watch), `logger=wandb` offline, over an index prepared before
    (so the training process itself never imported the map API). The run exits 0 and its files hold the val
    metrics, the val images and the config. A worker forked from the training process ends in W&B's
    ForkedError here."""
    from pipkit.commands.build import build_datamodule
    from pipkit.config import compose

    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "data.num_workers=1",
            "data.bev_rotation.share=1.0", "predict_after_fit=false"]
    monkeypatch.setenv("PIPKIT_CACHE_DIR", str(tmp_path / "cache"))
    build_datamodule(compose("train", data), lightning=False).prepare_data()  # what `pipkit prepare` leaves
    out = pipkit("train", *data, "logger=wandb", "trainer.max_steps=2", "trainer.val_check_interval=2",
                 cwd=tmp_path, env=OFFLINE, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ForkedError" not in out.stderr
    (offline,) = _runs(tmp_path / "outputs" / "train")
    run = read_run(offline)
    keys = {k.split("/_")[0] for k in run["history_keys"]} | run["history_keys"]
    assert {"val/EPA", "val/minFDE", "val/det_mAP", "val/map_mAP", "val/bev", "val/samples"} <= keys
    assert run["config"]["config"]["data"]["num_workers"] == 1
    assert run["config"]["config"]["data"]["bev_rotation"]["share"] == 1.0 and run["exit_code"] == 0
    assert list((offline / "files" / "media" / "images").glob("val/bev_*.png"))


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_a_resumed_training_reopens_its_run(tmp_path: Path, tiny_synth_root: Path) -> None:
    """`ckpt_path=last` after an offline W&B training logs into the same run id."""
    data = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_MODEL, "logger=wandb", "predict_after_fit=false"]
    first = pipkit("train", *data, "trainer.max_steps=1", cwd=tmp_path, env=OFFLINE, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    (run_dir,) = (tmp_path / "outputs" / "train").iterdir()
    run_id = (run_dir / "wandb_run_id").read_text().strip()
    second = pipkit("train", *data, "trainer.max_steps=2", "ckpt_path=last", cwd=tmp_path, env=OFFLINE, timeout=600)
    assert second.returncode == 0, second.stderr[-3000:]
    resumed = [r for r in _runs(tmp_path / "outputs" / "train") if r.parent.parent != run_dir]
    assert resumed and read_run(resumed[-1])["id"] == run_id


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_multirun_jobs_share_a_group_with_the_variant_as_job_type(tmp_path: Path, tiny_synth_root: Path) -> None:
    """Two jobs of one multirun land in one W&B group, each with its variant as job type and its overrides as tags."""
    out = pipkit("train", "-m", "experiment=demo", "ablation=int_none,int_pe", "data=nuscenes",
                 f"data.root={tiny_synth_root}", *[o for o in TINY_MODEL if o != "experiment=demo"], "logger=wandb",
                 "trainer.max_steps=1", "predict_after_fit=false", cwd=tmp_path, env=OFFLINE, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    runs = [read_run(r) for r in _runs(tmp_path / "outputs" / "multirun")]
    assert len(runs) == 2 and runs[0]["group"] == runs[1]["group"] and runs[0]["group"].startswith("train-")
    assert sorted(r["job_type"] for r in runs) == ["interaction + PE", "w/o interaction"]
    assert any("ablation=int_pe" in r["tags"] for r in runs)


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_a_failing_training_still_finishes_its_run(tmp_path: Path, tiny_synth_root: Path) -> None:
    """Training that stops on a broken image exits with pipkit's one-line error and its W&B run is finished
    (an exit record with a non-zero code), so a multirun never waits on an open run."""
    root = linked_copy(tiny_synth_root, tmp_path / "root")
    data = ["data=nuscenes", f"data.root={root}", "data.num_history_frames=2"]
    assert pipkit("prepare", *data, cwd=tmp_path).returncode == 0
    for path in (root / "samples").rglob("*.jpg"):
        own_file(root, path.relative_to(root)).write_bytes(b"not a jpeg")
    out = pipkit("train", *data, *TINY_MODEL, "logger=wandb", "trainer.max_steps=1", cwd=tmp_path, env=OFFLINE,
                 timeout=600)
    assert out.returncode == 2, out.stderr[-2000:]
    (offline,) = _runs(tmp_path / "outputs" / "train")
    assert read_run(offline)["exit_code"] == 1
