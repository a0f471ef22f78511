"""`pipkit bench`: per-stage latency table and JSON (timings are printed, never asserted)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipkit.bench import STAGES
from pipkit.config import compose
from test_cli import TINY_MODEL, assert_one_line_error, pipkit

STAT_KEYS = {"median_ms", "p10_ms", "p90_ms", "min_ms", "max_ms"}


def test_bench_prints_the_table_and_writes_json(tmp_path: Path) -> None:
    """Every stage is in the table and in the JSON with median and spread; the stages add up to the total."""
    target = tmp_path / "b" / "bench.json"
    out = pipkit("bench", *TINY_MODEL, "device=cpu", "repeats=3", "warmup=1", f"out={target}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    for name in (*STAGES, "total", "forward (plain)", "samples/s"):
        assert name in out.stdout, name
    report = json.loads(target.read_text())
    assert set(report["stages"]) == {*STAGES, "total"}
    for stats in [*report["stages"].values(), report["forward"]]:
        assert STAT_KEYS <= set(stats) and stats["min_ms"] <= stats["median_ms"] <= stats["max_ms"]
    total = report["stages"]["total"]["median_ms"]
    summed = sum(report["stages"][name]["median_ms"] for name in STAGES)
    assert 0.5 * total <= summed <= 1.5 * total, (summed, total)
    assert report["samples_per_s"] > 0 and report["params"] > 0 and report["device"] == "cpu"
    frames = compose("train", ["experiment=demo"]).data.num_history_frames  # TINY_MODEL keeps the demo's T_h
    assert report["input_shape"] == [1, frames, 6, 3, 64, 112]  # B x T_h x N_v x 3 x H x W
    assert {"device_name", "torch", "threads", "repeats", "warmup", "overrides"} <= set(report)


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
@pytest.mark.parametrize(
    ("args", "needle"),
    [(["ckpt_path=/no/such.ckpt"], "/no/such.ckpt"), (["repeats=0"], "repeats"), (["batch_sise=2"], "batch_sise")],
    ids=["missing-ckpt", "zero-repeats", "unknown-key"],
)
def test_bench_bad_inputs_are_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    out = pipkit("bench", *TINY_MODEL, "device=cpu", *args, cwd=tmp_path)
    assert_one_line_error(out, needle)


def test_summarize_percentiles() -> None:
    from pipkit.bench import summarize

    stats = summarize([i / 1000 for i in range(1, 12)])  # 1..11 ms
    assert stats["median_ms"] == pytest.approx(6.0) and stats["min_ms"] == pytest.approx(1.0)
    assert stats["p10_ms"] == pytest.approx(2.0) and stats["p90_ms"] == pytest.approx(10.0)
    assert summarize([0.005])["p90_ms"] == pytest.approx(5.0)
