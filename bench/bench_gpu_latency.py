"""The paper config's GPU check: inference latency timed as the peers time it, and a training step's peak memory.

    python bench/bench_gpu_latency.py                           # cuda: fp32 and fp16, reference and fused attention
    python bench/bench_gpu_latency.py --samples val --override data=nuscenes --override data.root=/data/nuscenes
    python bench/bench_gpu_latency.py --recompute               # every sample recomputes its 4-frame window
    python bench/bench_gpu_latency.py --device cpu --image-size 112 200 --bev 50 --repeats 3 --warmup 1 \
        --no-train-step                                         # the same code on a CPU, smaller (the slow test's form)

The model is ``experiment=paper_r50`` (ResNet-50, BEV 200x200, 300 agent and 100 map queries, 6 modes) from
random weights, at ``data.image_size`` (448x800 unless ``--image-size``). Inference as BEVFormer's and VAD's
benchmarks run it and as ``pipkit eval`` / ``predict`` do: the samples of a scene in time order, batch 1,
``model.eval()`` under ``torch.no_grad()``, streaming (each frame's BEV from the previous frame's state,
:class:`pipkit.training.streaming.StreamMemory`; a scene's first frame recomputes its window), post-processing
included. ``--warmup`` samples run first, untimed (they include the scene's first frame); then each of
``--repeats`` samples is timed between ``torch.cuda.synchronize()`` calls (data loading and the copy to the
device excluded) and the table gives the mean (the peers' figure), the median and the 90th percentile. One row
per precision (``fp32``; ``fp16`` / ``bf16``: autocast) and deformable attention implementation (``reference``:
grid_sample; ``fused``: the Triton op, CUDA only; :func:`pipkit.models.ops.deform_attn_impl`), with the peak GPU
memory of inference.

Then, unless ``--no-train-step``, one training step per precision and implementation (forward, loss, backward
of the scaled loss, AdamW step, after one warm-up step that makes the AdamW states) on a batch with 40 agents
and 30 map elements (``bench_memory.training_batch``): its peak memory, ``torch.cuda.max_memory_allocated`` on a
GPU, and on a CPU the live tensor bytes :class:`pipkit.profiling.MemoryTracker` counts (``bench_memory.py`` gives
the full-size figure by stage without a GPU).

Samples: ``synthetic`` (default): one synthetic scene of random images, the ego driving and turning
(:func:`bench_streaming.scene_batch`); no data needed. ``val``: the configured data's val split through
``pipkit eval``'s loader (whole scenes in time order, batch 1); set the data with ``--override``.

The table and a JSON (``--out``, default ``outputs/bench/gpu_latency.json``) name the card, torch and the
settings. On the device machine of this workplace (its Python has torch, lightning, torchmetrics and scipy but
neither hydra-core nor omegaconf), carry these as wheels. Once, here, in the repository root::

    echo /.whl/ >> .git/info/exclude
    python3 -m pip download --no-deps -d .whl hydra-core==1.3.2 omegaconf==2.3.0
    python3 -m pip wheel --no-deps -w .whl antlr4-python3-runtime==4.9.3

and there (the ``run`` tool, ``carry=[".whl"]``)::

    python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && \\
      PYTHONPATH=/tmp/site:src python3 bench/bench_gpu_latency.py
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
from bench_memory import training_batch
from bench_model import EXPERIMENTS, build
from bench_streaming import scene_batch

from pipkit.bench import report_table
from pipkit.data.types import Batch
from pipkit.models.ops import deform_attn_impl
from pipkit.models.postprocess import postprocess
from pipkit.training.streaming import StreamMemory

PRECISIONS = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}
IMPLEMENTATIONS = ("reference", "fused")
GIB = 1024**3


def autocast(device: str, precision: str) -> contextlib.AbstractContextManager:
    """Autocast to ``precision``'s dtype on ``device`` (fp32: none)."""
    dtype = PRECISIONS[precision]
    return torch.autocast(device_type=device, dtype=dtype) if dtype is not None else contextlib.nullcontext()


def synthetic_samples(data: dict, num_cameras: int, count: int) -> list[Batch]:
    """``count`` key frames of one synthetic scene in time order, on the CPU (:func:`bench_streaming.scene_batch`)."""
    hw = tuple(data["image_size"])
    gen = torch.Generator().manual_seed(0)
    frames = [torch.randn(num_cameras, 3, *hw, generator=gen) for _ in range(count)]
    return [scene_batch(frames, k, int(data["num_history_frames"]), hw) for k in range(count)]


def val_samples(overrides: list[str], count: int) -> list[Batch]:
    """The first ``count`` samples of the configured data's val split as ``pipkit eval`` reads it (whole scenes
    in time order, batch 1), on the CPU."""
    from pipkit.commands.build import build_datamodule
    from pipkit.config import compose

    cfg = compose("eval", [*overrides, "ckpt_path=unused"])
    dm = build_datamodule(cfg, lightning=False)
    dm.setup("test")
    loader = dm.inference_dataloader(str(cfg.split), streaming=True)
    out = []
    for batch in loader:
        out.append(batch)
        if len(out) == count:
            break
    return out


def time_inference(model, samples: list[Batch], device: str, precision: str, impl: str, warmup: int,
                   streaming: bool) -> dict:
    """Per-sample ms (mean, median, p90) of forward + post-processing over ``samples`` after ``warmup``, how many
    of the timed ones streamed, and the peak GPU memory (GiB; NaN on a CPU)."""
    sync: Callable[[], None] = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    memory = StreamMemory(model.history_stride)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times, streamed = [], 0
    with torch.no_grad(), autocast(device, precision), deform_attn_impl(impl):
        for i, cpu_batch in enumerate(samples):
            batch = cpu_batch.to(device)
            sync()
            start = time.perf_counter()
            stream = memory.previous(batch.meta) if streaming and model.can_stream else None
            out = model(batch, stream=stream)
            postprocess(out, batch.meta)
            if out.stream is not None:
                memory.store(batch.meta, out.stream, streamed=stream is not None)
            sync()
            if i >= warmup:
                times.append(1e3 * (time.perf_counter() - start))
                streamed += stream is not None
    peak = torch.cuda.max_memory_allocated() / GIB if device == "cuda" else float("nan")
    return {"mean_ms": statistics.fmean(times), "median_ms": statistics.median(times),
            "p90_ms": statistics.quantiles(times, n=10)[-1] if len(times) > 1 else times[0],
            "streamed": streamed, "timed": len(times), "peak_inference_GiB": peak}


def train_step_peak_gib(overrides: list[str], device: str, precision: str, impl: str) -> float:
    """Peak memory (GiB) of the second of two training steps of ``overrides``' config on ``device``:
    ``torch.cuda.max_memory_allocated`` on a GPU, :class:`~pipkit.profiling.MemoryTracker`'s live tensor bytes on
    a CPU. The loss is scaled as GradScaler's first scale under fp16 (the scaling changes no memory)."""
    from pipkit.commands.build import build_module
    from pipkit.config import compose
    from pipkit.profiling import MemoryTracker

    cfg = compose("train", overrides)
    torch.manual_seed(0)
    module = build_module(cfg).to(device).train()
    batch = training_batch(dict(cfg.data)).to(device)
    optimizer = torch.optim.AdamW(module._param_groups(), lr=module.optim_cfg["lr"], fused=True)
    scale = 65536.0 if precision == "fp16" else 1.0

    def step() -> None:
        with autocast(device, precision):
            loss = module.criterion(module.model(batch), batch)["loss/total"]
        (loss * scale).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    with deform_attn_impl(impl):
        step()  # the warm-up: the AdamW states
        if device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            step()
            torch.cuda.synchronize()
            return torch.cuda.max_memory_allocated() / GIB
        tracker = MemoryTracker()
        params = list(module.parameters())
        tracker.track(params, "param")
        tracker.track_grads(params)
        tracker.track([t for s in optimizer.state.values() for t in s.values() if torch.is_tensor(t)], "optimizer")
        with tracker:
            step()
        return tracker.report().peak_bytes / GIB


def rows_for(args: argparse.Namespace, overrides: list[str], impls: list[str]) -> Iterator[dict]:
    """The inference rows, then the training-step rows."""
    model, data = build(overrides, args.device)
    count = args.warmup + args.repeats
    samples = (val_samples(overrides, count) if args.samples == "val"
               else synthetic_samples(data, model.num_cameras, count))
    if len(samples) <= args.warmup:
        sys.exit(f"bench_gpu_latency: the val split holds {len(samples)} samples, fewer than --warmup + 1")
    image = "x".join(str(v) for v in data["image_size"])
    for precision in args.precision:
        for impl in impls:
            r = time_inference(model, samples, args.device, precision, impl, args.warmup, not args.recompute)
            inference = f"streaming ({r['streamed']}/{r['timed']})" if r["streamed"] else "recompute"
            yield {"measure": "inference", "precision": precision, "attention": impl, "image": image,
                   "inference": inference, **{k: r[k] for k in ("mean_ms", "median_ms", "p90_ms")},
                   "peak_GiB": r["peak_inference_GiB"]}
            print(f"  done inference, {precision}, {impl}", flush=True)
    del model, samples
    if args.device == "cuda":
        torch.cuda.empty_cache()
    if args.train_step:
        for precision in args.precision:
            for impl in impls:
                peak = train_step_peak_gib(overrides, args.device, precision, impl)
                yield {"measure": "training step", "precision": precision, "attention": impl, "image": image,
                       "inference": "", "mean_ms": float("nan"), "median_ms": float("nan"),
                       "p90_ms": float("nan"), "peak_GiB": peak}
                print(f"  done training step, {precision}, {impl}", flush=True)
                if args.device == "cuda":
                    torch.cuda.empty_cache()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument("--precision", nargs="+", default=["fp32", "fp16"], choices=tuple(PRECISIONS))
    parser.add_argument("--attention", nargs="+", default=None, choices=IMPLEMENTATIONS,
                        help="deformable attention implementations (default: both on cuda, reference on cpu)")
    parser.add_argument("--samples", default="synthetic", choices=("synthetic", "val"))
    parser.add_argument("--recompute", action="store_true", help="recompute every window instead of streaming")
    parser.add_argument("--image-size", nargs=2, type=int, default=None, metavar=("H", "W"))
    parser.add_argument("--bev", type=int, default=None, help="H_bev = W_bev cells (the paper's 200)")
    parser.add_argument("--repeats", type=int, default=50, help="timed samples")
    parser.add_argument("--warmup", type=int, default=5, help="untimed samples first")
    parser.add_argument("--no-train-step", dest="train_step", action="store_false",
                        help="skip the training step's peak memory")
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    parser.add_argument("--out", default="outputs/bench/gpu_latency.json", help="the JSON written")
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.exit(2, "bench_gpu_latency: no CUDA device here; --device cpu runs the same code on the CPU\n")
    if args.repeats < 1 or args.warmup < 0 or (args.bev is not None and args.bev < 1):
        parser.exit(2, "bench_gpu_latency: --repeats must be >= 1, --warmup >= 0 and --bev >= 1\n")
    args.attention = args.attention or (list(IMPLEMENTATIONS) if args.device == "cuda" else ["reference"])
    if args.device == "cpu" and "fused" in args.attention:
        parser.exit(2, "bench_gpu_latency: --attention fused needs CUDA tensors (on a CPU only Triton's "
                       "interpreter runs it, which times nothing useful)\n")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    size = ["data.image_size=[{},{}]".format(*args.image_size)] if args.image_size else []
    bev = [f"model.bev_encoder.bev_shape=[{args.bev},{args.bev}]"] if args.bev else []
    overrides = [*EXPERIMENTS["paper_r50"], *size, *bev, *args.override]
    card = torch.cuda.get_device_name() if args.device == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    rows = list(rows_for(args, overrides, args.attention))
    title = (f"experiment=paper_r50 on {card}, torch {torch.__version__}, batch 1, {args.samples} samples, "
             f"mean over {args.repeats} after {args.warmup} warm-up; overrides {' '.join(overrides[1:])}")
    report_table(title, rows, {"mean_ms": ".1f", "median_ms": ".1f", "p90_ms": ".1f", "peak_GiB": ".2f"})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"card": card, "torch": torch.__version__, "device": args.device, "samples": args.samples,
               "repeats": args.repeats, "warmup": args.warmup, "overrides": overrides, "rows": rows}
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=2, allow_nan=True) + "\n")
    tmp.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
