"""Every benchmark of bench/, one after the other, into one JSON file (``make bench``).

    python bench/run_all.py                                # all of BENCHMARKS -> outputs/bench/bench.json
    python bench/run_all.py --only bench_synth bench_model --out /tmp/bench.json

Each benchmark runs in its own process (so that one's threads, caches and memory do not reach the next),
with its default arguments, and reports its tables through :func:`pipkit.bench.report_table`. The JSON
holds, per benchmark, its command, status (``ok``, ``failed`` with the last lines of its stderr, or
``skipped`` with why: a GPU benchmark on a machine without CUDA), wall seconds and tables (title, rows,
note), beside the machine it ran on. A benchmark that fails does not stop the others; the exit status
is 1 when any failed.

The diagnosis scripts of bench/ (``diagnose_*.py``, ``probe_*.py``, ``road_angles.py``,
``ego_turn_fidelity.py``) read a checkpoint or answer one question; they are not benchmarks and are
not run here.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from pipkit.bench import ROWS_ENV, read_tables

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Benchmark:
    """A script of bench/ and what it needs."""

    name: str
    args: tuple[str, ...] = ()
    needs_cuda: bool = False


BENCHMARKS = (
    Benchmark("bench_synth"),
    Benchmark("bench_dataset"),
    Benchmark("bench_backbones"),
    Benchmark("bench_bev", ("--only", "demo")),  # the paper-size row takes minutes and ~12 GB on a CPU
    Benchmark("bench_det_heatmap"),
    Benchmark("bench_map_heads"),
    Benchmark("bench_model"),
    Benchmark("bench_streaming"),
    Benchmark("bench_sca_rebatch"),
    Benchmark("bench_precision"),
    Benchmark("bench_logging"),
    Benchmark("profile_demo_step"),
    Benchmark("bench_motion_metrics"),
    Benchmark("bench_ap_metrics"),
    Benchmark("bench_memory"),  # paper_r50 under fake tensors: about 2 min, little RAM
    Benchmark("bench_gpu_latency", needs_cuda=True),
)
"""The suite, cheapest set-up first; ``bench_synth`` also generates the default world the next ones read."""


def machine() -> dict[str, object]:
    """What the numbers depend on: CPU, cores, torch and its threads, the GPU where there is one."""
    import torch

    from pipkit.bench import device_name

    info: dict[str, object] = {"cpu": device_name(torch.device("cpu")), "cores": os.cpu_count(),
                               "python": platform.python_version(), "torch": torch.__version__,
                               "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info


def run_one(bench: Benchmark, has_cuda: bool, timeout_s: float | None) -> dict[str, object]:
    """Run one benchmark in a fresh process; its entry of the JSON."""
    command = [sys.executable, str(HERE / f"{bench.name}.py"), *bench.args]
    entry: dict[str, object] = {"name": bench.name, "command": " ".join(["python", f"bench/{bench.name}.py",
                                                                          *bench.args])}
    if bench.needs_cuda and not has_cuda:
        return {**entry, "status": "skipped", "reason": "needs a CUDA device", "tables": []}
    with tempfile.TemporaryDirectory(prefix="pipkit_bench_") as tmp:
        rows_file = Path(tmp) / "tables.jsonl"
        start = time.perf_counter()
        try:
            proc = subprocess.run(command, env={**os.environ, ROWS_ENV: str(rows_file)}, stderr=subprocess.PIPE,
                                  text=True, timeout=timeout_s)
            failed, error = proc.returncode != 0, "\n".join(proc.stderr.strip().splitlines()[-5:])
        except subprocess.TimeoutExpired:
            failed, error = True, f"timed out after {timeout_s:g} s"
        entry.update(wall_s=round(time.perf_counter() - start, 1), tables=read_tables(rows_file))
    entry["status"] = "failed" if failed else "ok"
    if failed:
        entry["error"] = error
    return entry


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/bench/bench.json"))
    parser.add_argument("--only", nargs="+", metavar="NAME", choices=[b.name for b in BENCHMARKS],
                        help="run these benchmarks only")
    parser.add_argument("--timeout-s", type=float, default=None, help="stop a benchmark after this many seconds")
    args = parser.parse_args(argv)
    import torch

    chosen = [b for b in BENCHMARKS if args.only is None or b.name in args.only]
    results = []
    for bench in chosen:
        print(f"== {bench.name}", flush=True)
        results.append(run_one(bench, torch.cuda.is_available(), args.timeout_s))
        print(f"== {bench.name}: {results[-1]['status']}", flush=True)
    payload = {"created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": machine(), "benchmarks": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    tmp.replace(args.out)
    print(f"bench -> {args.out}")
    return 1 if any(r["status"] == "failed" for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
