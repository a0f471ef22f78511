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
    assert report["streaming"] is True and "streaming" in out.stdout  # the demo model streams by default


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


def _run_all():
    """bench/run_all.py as a module (bench/ is no package)."""
    import importlib.util
    import sys

    if "bench_run_all" not in sys.modules:  # its dataclass looks its module up there
        path = Path(__file__).resolve().parents[1] / "bench" / "run_all.py"
        spec = importlib.util.spec_from_file_location("bench_run_all", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules["bench_run_all"] = module
        spec.loader.exec_module(module)
    return sys.modules["bench_run_all"]


def test_report_table_prints_markdown_and_hands_the_rows_over(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """The title and a Markdown table with the given formats on stdout; under $PIPKIT_BENCH_ROWS the same rows,
    numbers unformatted, as one JSON line per table."""
    from pipkit.bench import ROWS_ENV, read_tables, report_table

    target = tmp_path / "tables.jsonl"
    monkeypatch.setenv(ROWS_ENV, str(target))
    report_table("two rows", [{"name": "a", "ms": 1.234, "n": 3}, {"name": "b", "ms": None, "n": 4}], {"ms": ".1f"},
                 note="a note")
    report_table("empty", [])
    assert capsys.readouterr().out.splitlines()[:7] == [
        "two rows", "", "| name | ms | n |", "|---|---|---|", "| a | 1.2 | 3 |", "| b | - | 4 |", ""]
    tables = read_tables(target)
    assert tables[0] == {"title": "two rows", "rows": [{"name": "a", "ms": 1.234, "n": 3},
                                                       {"name": "b", "ms": None, "n": 4}], "note": "a note"}
    assert tables[1]["rows"] == [] and read_tables(tmp_path / "none.jsonl") == []


def test_run_all_writes_one_json_of_every_benchmark(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One fast real benchmark (bench_motion_metrics on 40 samples) runs in its own process and its table's rows
    land in the JSON with its command and wall time; a GPU benchmark without CUDA is skipped with the reason;
    a benchmark that fails is recorded with its error, the others still run, and the exit status is 1."""
    import torch

    run_all = _run_all()
    monkeypatch.setattr(run_all, "BENCHMARKS", (
        run_all.Benchmark("bench_motion_metrics", ("--samples", "40")),
        run_all.Benchmark("bench_gpu_latency", needs_cuda=True),
        run_all.Benchmark("bench_motion_metrics", ("--no-such-option",)),
    ))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "bench" / "bench.json"
    assert run_all.main(["--out", str(out)]) == 1
    report = json.loads(out.read_text())
    assert {"cpu", "cores", "torch", "torch_threads"} <= set(report["machine"])
    ok, skipped, failed = report["benchmarks"]
    assert ok["status"] == "ok" and ok["command"] == "python bench/bench_motion_metrics.py --samples 40"
    assert ok["wall_s"] > 0
    (table,) = ok["tables"]
    assert [row["protocol"] for row in table["rows"]] == ["pip", "vip3d", "vad"]
    assert all(row["samples"] == 40 and 0.0 <= row["MR"] <= 1.0 for row in table["rows"])
    assert skipped == {"name": "bench_gpu_latency", "command": "python bench/bench_gpu_latency.py",
                       "status": "skipped", "reason": "needs a CUDA device", "tables": []}
    assert failed["status"] == "failed" and "--no-such-option" in failed["error"] and failed["tables"] == []


def test_run_all_lists_every_benchmark_script() -> None:
    """Each bench_*.py (and the demo step's profile) is in the suite, and each entry names a script that exists."""
    run_all = _run_all()
    bench_dir = Path(run_all.__file__).parent
    names = {b.name for b in run_all.BENCHMARKS}
    assert {p.stem for p in bench_dir.glob("bench_*.py")} | {"profile_demo_step"} == names
    assert all((bench_dir / f"{name}.py").is_file() for name in names)
