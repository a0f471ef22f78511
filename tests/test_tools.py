"""The tool commands (`pipkit anchors`, `diagnose-agents`, `diagnose-map`, `val-curve`) and
:mod:`pipkit.diagnostics`, in this process (:func:`test_cli.pipkit_in_process`) on the tiny world and an
untrained checkpoint of the tiny network."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from helpers.checkpoints import TINY_DATA, write_checkpoint
from test_cli import assert_one_line_error, pipkit_in_process

HORIZON = ["data.num_future_steps=4"]
"""The tiny world's scenes last 12 key frames: a 4-step future is complete for most of their samples."""


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One working directory (and index cache) for the module's commands."""
    return tmp_path_factory.mktemp("tools")


@pytest.fixture(scope="module")
def tiny_ckpt(work: Path, tiny_synth_root: Path) -> Path:
    """An untrained checkpoint of the tiny network with a 4-step horizon."""
    return write_checkpoint(work / "tiny.ckpt", ["data=nuscenes", f"data.root={tiny_synth_root}", *HORIZON])


def _data(root: Path) -> list[str]:
    return ["data=nuscenes", f"data.root={root}", *TINY_DATA]


def test_checkpoint_and_data_follows_the_model_and_fixes_the_samples(tiny_ckpt: Path, tiny_synth_root: Path,
                                                                     work: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The data module has the checkpoint's history and horizon, the anchors are its loss's, and two calls
    draw the same shuffled samples."""
    from pipkit.diagnostics import checkpoint_and_data

    monkeypatch.setenv("PIPKIT_CACHE_DIR", str(work / "cache"))
    runs = [checkpoint_and_data(str(tiny_ckpt), _data(tiny_synth_root), batch_size=2) for _ in range(2)]
    run = runs[0]
    assert not run.model.training and run.model.num_future_steps == 4
    params = run.datamodule.index_params
    assert params["num_history_frames"] == run.model.num_history_frames
    assert params["history_stride"] == run.model.history_stride
    assert params["num_future_steps"] == 4 and run.datamodule.batch_size == 2
    assert run.anchors_m.tolist() == [[0.0, 0.0], [20.0, 0.0], [-20.0, 0.0]]
    tokens = []
    for again in runs:
        import torch

        torch.manual_seed(0)
        batch = next(iter(again.datamodule.dataloader("val", shuffle=True)))
        tokens.append([m["sample_token"] for m in batch.meta])
    assert tokens[0] == tokens[1]


def test_a_file_that_is_not_a_checkpoint_is_one_line(tmp_path: Path) -> None:
    """checkpoint_and_data names the file it could not read as a checkpoint, before any data is read."""
    from pipkit.diagnostics import checkpoint_and_data
    from pipkit.errors import PipkitError

    bogus = tmp_path / "x.ckpt"
    bogus.write_bytes(b"not a checkpoint")
    with pytest.raises(PipkitError, match="ckpt_path="):
        checkpoint_and_data(str(bogus))


def test_diagnose_agents_prints_its_tables(tiny_ckpt: Path, tiny_synth_root: Path, work: Path,
                                          monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """The GT count, the matched agents' table with every perception and FDE column, and the mode detail."""
    out = pipkit_in_process("diagnose-agents", f"ckpt_path={tiny_ckpt}", *_data(tiny_synth_root), "samples=4",
                            cwd=work, monkeypatch=monkeypatch, capsys=capsys)
    assert out.returncode == 0, out.stderr[-2000:]
    assert re.search(r"GT boxes centred inside the BEV grid: \d+ of \d+", out.stdout)
    assert "matched dynamic agents, val, 4 samples" in out.stdout
    for column in ("centre_err_m", "velocity_err_mps", "fde_cv_gt_m", "minfde_model_m", "fde_top_mode_m"):
        assert re.search(rf"^{re.escape(column)} +-?\d", out.stdout, flags=re.M), column
    assert "highest-scored mode (count per mode): [" in out.stdout
    assert "score's target, the anchor nearest the GT end" in out.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        ([], "required option ckpt_path is not set"),
        (["ckpt_path=CKPT", "split=test"], "split must be one of train, val, got 'test'"),
        (["ckpt_path=CKPT", "samples=0"], "samples must be a positive integer, got 0"),
        (["ckpt_path=CKPT", "head.track_gate_m=nan"], "head.track_gate_m must be a finite number"),
        (["ckpt_path=CKPT", "model.num_modes=6"], "model.num_modes=6: ckpt_path="),
    ],
)
def test_diagnose_agents_mistakes_are_one_line(args: list[str], needle: str, tiny_ckpt: Path, tiny_synth_root: Path,
                                               work: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """A missing checkpoint, a bad option or a model override the checkpoint does not have: one line each."""
    args = [a.replace("CKPT", str(tiny_ckpt)) for a in args]
    out = pipkit_in_process("diagnose-agents", *args, *_data(tiny_synth_root), cwd=work, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert_one_line_error(out, needle)


def test_diagnose_map_prints_ap_and_segment_turns(tiny_ckpt: Path, tiny_synth_root: Path, work: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """Strict and lenient AP with each class, the two road-angle groups, each GT element's nearest prediction
    and the dividers' turns; with every sample turned and blinded, the header says so."""
    out = pipkit_in_process("diagnose-map", f"ckpt_path={tiny_ckpt}", *_data(tiny_synth_root), "samples=2",
                            "turned_deg=20", "turn_deg=25", "blind=true", "min_score=0",
                            cwd=work, monkeypatch=monkeypatch, capsys=capsys)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "val, 2 samples, every sample turned by 25 deg, every image replaced by its mean colour" in out.stdout
    assert re.search(r"^MapTR thresholds 0.5 / 1 / 1.5 m: mAP \d\.\d{3} \(divider \d", out.stdout, flags=re.M)
    assert re.search(r"^lenient thresholds 1 / 2 / 3 m: mAP \d\.\d{3}", out.stdout, flags=re.M)
    assert "roads (< / >= 20 deg off the ego axes)" in out.stdout
    assert re.search(r"^GT elements \(\d+\): nearest prediction scored >= 0, chamfer median", out.stdout, flags=re.M)
    # the dividers' turns close the printout (an untrained head may label no element a divider)
    assert re.search(r"^(dividers scored >= 0: \d+ turns between segments|no divider scored >= 0)", out.stdout.splitlines()[-1])


def test_diagnose_map_refuses_a_turned_ego_without_a_turn(tiny_ckpt: Path, tiny_synth_root: Path, work: Path,
                                                         monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """turn_ego warps the images to a turned ego: without turn_deg there is no turn to warp to."""
    out = pipkit_in_process("diagnose-map", f"ckpt_path={tiny_ckpt}", *_data(tiny_synth_root), "turn_ego=true",
                            cwd=work, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, "turn_ego=true needs turn_deg=A > 0")


def test_anchors_prints_k_anchors_and_their_override(tiny_synth_root: Path, work: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """One table row per anchor, shares summing to 1, and an override with K [x, y] pairs."""
    out = pipkit_in_process("anchors", *_data(tiny_synth_root), *HORIZON, "k=3", cwd=work, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = re.findall(r"^\| (\d) \| (-?[\d.]+) \| (-?[\d.]+) \| ([\d.]+) \|", out.stdout, flags=re.M)
    assert [r[0] for r in rows] == ["0", "1", "2"]
    assert abs(sum(float(r[3]) for r in rows) - 1.0) < 0.02
    assert re.search(r"^train: mean distance of the \d+ endpoints", out.stdout, flags=re.M)
    (pairs,) = re.findall(r"^loss.motion.assignment=anchor 'loss.motion.anchors_m=\[(.*)\]'$", out.stdout, flags=re.M)
    assert len(re.findall(r"\[-?[\d.]+,-?[\d.]+\]", pairs)) == 3


def test_anchors_in_the_agent_frame_name_the_agent_frame_options(tiny_synth_root: Path, work: Path,
                                                                 monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """``frame=agent`` clusters the endpoints in each agent's frame, where moving agents end ahead (x > 0),
    and its override switches the loss and the decoder to that frame."""
    out = pipkit_in_process("anchors", *_data(tiny_synth_root), *HORIZON, "k=2", "symmetry=none", "frame=agent",
                            cwd=work, monkeypatch=monkeypatch, capsys=capsys)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "none, agent frame" in out.stdout
    (line,) = re.findall(r"^loss.motion.assignment=anchor .*$", out.stdout, flags=re.M)
    assert line.endswith("loss.motion.anchor_frame=agent model.traj_decoder.agent_frame=true")
    xs = [float(x) for x, _ in re.findall(r"\[(-?[\d.]+),(-?[\d.]+)\]", line)]
    assert max(xs) > 0.0 and min(xs) > -1.0, line  # nobody's endpoint lies behind it in its own frame


def test_anchors_a_bad_option_is_one_line(tiny_synth_root: Path, work: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """An unknown symmetry is named with the choices, before any data is read."""
    out = pipkit_in_process("anchors", *_data(tiny_synth_root), "symmetry=rot8", cwd=work, monkeypatch=monkeypatch,
                            capsys=capsys)
    assert_one_line_error(out, "symmetry must be one of none, mirror, rot4, got 'rot8'")


def test_fit_anchors_finds_separated_clusters() -> None:
    """Four tight clusters of endpoints give four anchors at their centres, each nearest a quarter of them;
    rot4 copies of one cluster give its four quarter turns."""
    from pipkit.commands.anchors import direction_counts, fit_anchors

    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 30.0], [-30.0, 0.0]])
    points = np.concatenate([c + rng.normal(0, 0.5, (50, 2)) for c in centres])
    fit = fit_anchors(points, 4, "none", horizon_s=6.0)
    assert np.allclose(sorted(map(tuple, fit.anchors_m.round())), sorted(map(tuple, centres)), atol=1.0)
    assert np.allclose(fit.shares, 0.25) and abs(fit.entropy_nats - np.log(4)) < 1e-6
    assert direction_counts(points) == {"ahead": 50, "left": 50, "behind": 50, "right": 0}
    turned = fit_anchors(centres[1:2] + rng.normal(0, 0.5, (40, 2)), 4, "rot4", horizon_s=6.0)
    assert np.allclose(np.abs(turned.anchors_m).max(axis=1), 30.0, atol=1.0)
    assert turned.shares.max() == 1.0  # every real endpoint is nearest the anchor ahead


def _metrics_csv(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("epoch,step,train/loss_epoch,val/det_mAP,val/minADE\n"
                    "0,9,,0.1,3.5\n0,9,2.0,,\n1,19,,0.2,nan\n")
    return path


def test_val_curve_reads_the_newest_metrics_csv(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """One row per validation with the epoch's training loss where it ended, `-` for missing or NaN."""
    _metrics_csv(tmp_path / "run" / "csv" / "version_0" / "metrics.csv")
    out = pipkit_in_process("val-curve", f"run={tmp_path / 'run'}", "keys=[det_mAP,minADE]", cwd=tmp_path,
                            monkeypatch=monkeypatch, capsys=capsys)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].endswith("metrics.csv: 2 validations")
    assert lines[1:] == ["| step | epoch | det_mAP | minADE | train_loss |", "|---|---|---|---|---|",
                         "| 9 | 0 | 0.100 | 3.500 | 2.000 |", "| 19 | 1 | 0.200 | - | - |"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["keys=[EPA]"], "the run logged no val/EPA; it logged: det_mAP, minADE"),
        (["run=missing"], "run=missing: no such run directory or metrics.csv"),
        (["keys=[]"], "keys must name at least one"),
    ],
)
def test_val_curve_mistakes_are_one_line(args: list[str], needle: str, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """A key the run never logged lists the logged ones; a missing run and an empty key list are named."""
    csv = _metrics_csv(tmp_path / "metrics.csv")
    run = [] if any(a.startswith("run=") for a in args) else [f"run={csv}"]
    out = pipkit_in_process("val-curve", *run, *args, cwd=tmp_path, monkeypatch=monkeypatch, capsys=capsys)
    assert_one_line_error(out, needle)
