"""bench/bench_gpu_latency.py, the paper config's GPU check, in its ``--device cpu`` form, run as a user runs it.

Timings are printed, never asserted: the tests check that the script runs the protocol (the samples stream after
the scene's first frame, every precision x attention row and the training step's row are there, the JSON names
the machine) and that a bad flag is one line.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "bench_gpu_latency.py"
SMALL = ["--device", "cpu", "--image-size", "64", "112", "--bev", "16", "--repeats", "2", "--warmup", "1",
         "--override", "model.bev_encoder.num_layers=1", "--override", "model.det_head.num_layers=1",
         "--override", "model.map_head.num_layers=1"]


def run_script(args: list[str], tmp_path: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """The script in a fresh process, as ``python bench/bench_gpu_latency.py ...`` from the repository root."""
    full_env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")]),
                **(env or {})}
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=REPO, env=full_env, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.slow  # ~1 min: a reduced paper_r50 through 3 streamed samples in two precisions and two training steps
def test_the_cpu_form_streams_the_scene_and_measures_a_training_step(tmp_path: Path) -> None:
    """fp32 and bf16 rows of inference with the reference attention: the two timed samples both stream (the warm-up
    holds the scene's first frame, which recomputes); one training-step row per precision with a positive peak;
    the JSON names the CPU and holds what the table printed."""
    out_json = tmp_path / "gpu.json"
    res = run_script([*SMALL, "--precision", "fp32", "bf16", "--out", str(out_json)], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads(out_json.read_text())
    assert report["card"].startswith("CPU") and report["device"] == "cpu" and report["samples"] == "synthetic"
    inference = [r for r in report["rows"] if r["measure"] == "inference"]
    training = [r for r in report["rows"] if r["measure"] == "training step"]
    assert [(r["precision"], r["attention"]) for r in inference] == [("fp32", "reference"), ("bf16", "reference")]
    assert all(r["inference"] == "streaming (2/2)" for r in inference), inference
    assert all(r["mean_ms"] > 0 and r["median_ms"] > 0 for r in inference)
    assert [r["precision"] for r in training] == ["fp32", "bf16"]
    assert all(r["peak_GiB"] > 0 and math.isnan(r["mean_ms"]) for r in training), training
    assert "streaming (2/2)" in res.stdout and "training step" in res.stdout


@pytest.mark.slow  # ~1 min: the tiny world's val scene read as pipkit eval reads it
def test_val_samples_are_read_in_scene_order_and_stream(tmp_path: Path, tiny_synth_root: Path) -> None:
    """``--samples val`` reads the configured data's val split through pipkit eval's loader (index built on the
    way, under the cache dir given): the scene's samples after the first stream; ``--recompute`` streams none."""
    env = {"PIPKIT_CACHE_DIR": str(tmp_path / "cache")}
    data = ["--samples", "val", "--override", "data=nuscenes", "--override", f"data.root={tiny_synth_root}",
            "--precision", "fp32", "--no-train-step"]
    for extra, expected in (([], "streaming (2/2)"), (["--recompute"], "recompute")):
        out_json = tmp_path / f"val{len(extra)}.json"
        res = run_script([*SMALL, *data, *extra, "--out", str(out_json)], tmp_path, env)
        assert res.returncode == 0, res.stderr[-3000:]
        rows = json.loads(out_json.read_text())["rows"]
        assert [r["inference"] for r in rows] == [expected], rows


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--device", "cpu", "--attention", "fused"], "--attention fused needs CUDA tensors"),
        (["--device", "cpu", "--repeats", "0"], "--repeats must be >= 1"),
        (["--device", "cpu", "--bev", "0"], "--bev >= 1"),
    ],
    ids=["fused-on-cpu", "no-repeats", "no-bev"],
)
def test_bad_flags_are_one_line(args: list[str], needle: str, capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    """A flag the script cannot run with stops it before any model is built: exit status 2 and one line
    naming the flag (its argument parser, in this process)."""
    monkeypatch.syspath_prepend(str(REPO / "bench"))
    import bench_gpu_latency

    with pytest.raises(SystemExit) as stop:
        bench_gpu_latency.parse_args(args)
    assert stop.value.code == 2
    lines = [line for line in capsys.readouterr().err.strip().splitlines() if line]
    assert len(lines) == 1 and needle in lines[0], lines
