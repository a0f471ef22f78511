"""Paper-config inference latency on a GPU (the paper reports 220 ms on an RTX 3090); a table naming the card.

    python bench/bench_gpu_latency.py                          # cuda, fp32 and fp16 autocast, streaming
    python bench/bench_gpu_latency.py --recompute              # every forward recomputes the 4-frame window
    python bench/bench_gpu_latency.py --precision bf16 --repeats 50
    python bench/bench_gpu_latency.py --device cpu --image-size 112 200 --precision fp32 \
        --repeats 2 --warmup 0 --override model.bev_encoder.bev_shape=[50,50]   # the same code on a CPU, smaller

The model is ``experiment=paper_r50`` (ResNet-50, BEV 200x200, 300 agent and 100 map queries,
6 modes) on random images of ``data.image_size`` (448x800 unless ``--image-size``), batch 1,
``model.eval()`` under ``torch.no_grad()``, postprocessing included: what ``pipkit predict`` runs per
sample. The samples are the key frames of one synthetic scene in time order (the ego driving and
turning, :func:`bench_streaming.scene_batch`): each forward streams from the previous frame's BEV state
(the current frame through the backbone, one BEV: BEVFormer's test mode, the paper's 220 ms), the
first, untimed, from a recompute; ``--recompute`` times the recompute of every sample's whole history
window instead (T_h = 4 backbone passes and BEVs). Each forward is timed between
``torch.cuda.synchronize()`` calls, after ``--warmup`` forwards.

On the device machine of this workplace (its Python has torch, lightning, torchmetrics and scipy but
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
import statistics
import sys
import time
from contextlib import nullcontext

import torch
from bench_model import EXPERIMENTS, build
from bench_streaming import scene_batch

from pipkit.bench import report_table
from pipkit.models.postprocess import postprocess

PRECISIONS = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}


def time_forward_ms(overrides: list[str], device: str, precision: str, repeats: int, warmup: int,
                    streaming: bool = True) -> dict:
    """Median, p10 and p90 ms of one sample's forward + postprocess over a scene's key frames (streaming
    from the previous frame's state, or recomputing each window), and the peak GPU memory (GiB)."""
    model, data = build(overrides, device)
    streaming = streaming and model.can_stream  # with one frame (or an encoder that cannot stream) it recomputes
    hw = tuple(data["image_size"])
    t_h = int(data["num_history_frames"])
    frames = [torch.randn(model.num_cameras, 3, *hw, device=device) for _ in range(warmup + repeats + 1)]
    dtype = PRECISIONS[precision]
    autocast = torch.autocast(device_type=device, dtype=dtype) if dtype is not None else nullcontext()
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    with torch.no_grad(), autocast:
        state = model(scene_batch(frames, 0, t_h, hw)).stream if streaming else None  # frame 0: untimed
        for i in range(warmup + repeats):
            batch = scene_batch(frames, i + 1, t_h, hw)
            sync()
            start = time.perf_counter()
            out = model(batch, stream=state)
            postprocess(out, batch.meta)
            sync()
            state = out.stream if streaming else None
            if i >= warmup:
                times.append(1e3 * (time.perf_counter() - start))
    deciles = statistics.quantiles(times, n=10) if len(times) > 1 else [times[0]] * 9
    peak = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else float("nan")
    del model, frames, state
    if device == "cuda":
        torch.cuda.empty_cache()
    return {"median": statistics.median(times), "p10": deciles[0], "p90": deciles[-1], "peak_gib": peak,
            "streamed": streaming}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument("--precision", nargs="+", default=["fp32", "fp16"], choices=tuple(PRECISIONS))
    parser.add_argument("--history-frames", nargs="+", type=int, default=[4])
    parser.add_argument("--recompute", action="store_true", help="recompute every window instead of streaming")
    parser.add_argument("--image-size", nargs=2, type=int, default=None, metavar=("H", "W"))
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("bench_gpu_latency: no CUDA device here; --device cpu runs the same code on the CPU")
    if args.repeats < 1 or args.warmup < 0 or min(args.history_frames) < 1:
        sys.exit("bench_gpu_latency: --repeats must be >= 1, --warmup >= 0 and --history-frames >= 1")
    size = ["data.image_size=[{},{}]".format(*args.image_size)] if args.image_size else []
    card = torch.cuda.get_device_name() if args.device == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    extra = f", overrides {' '.join(args.override)}" if args.override else ""
    rows = []
    for frames in args.history_frames:
        overrides = [*EXPERIMENTS["paper_r50"], f"data.num_history_frames={frames}", *size, *args.override]
        for precision in args.precision:
            r = time_forward_ms(overrides, args.device, precision, args.repeats, args.warmup, not args.recompute)
            image = "x".join(map(str, args.image_size)) if args.image_size else "448x800"
            rows.append({"frames": frames, "inference": "streaming" if r["streamed"] else "recompute",
                         "precision": precision, "image": image, "median_ms": r["median"],
                         "p10_ms": r["p10"], "p90_ms": r["p90"], "peak_gpu_memory_GiB": r["peak_gib"]})
            print(f"  done {frames} frames, {precision}", flush=True)
    report_table(f"experiment=paper_r50 on {card}, torch {torch.__version__}, batch 1, "
                 f"{args.repeats} forwards after {args.warmup} warm-up{extra}", rows,
                 {"median_ms": ".1f", "p10_ms": ".1f", "p90_ms": ".1f", "peak_gpu_memory_GiB": ".2f"})


if __name__ == "__main__":
    main()
