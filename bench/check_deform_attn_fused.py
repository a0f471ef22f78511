"""The fused Triton deformable attention against the grid_sample reference on a GPU: errors and times.

    python bench/check_deform_attn_fused.py                        # cuda, fp32 / fp16 / bf16, the model's calls
    python bench/check_deform_attn_fused.py --cases tsa --dtypes fp16 --repeats 50
    TRITON_INTERPRET=1 python bench/check_deform_attn_fused.py --device cpu --tiny --repeats 2   # the script itself

For each call of the op at the paper configuration's sizes (``experiment=paper_r50``: 200 x 200 BEV,
8 heads of 32 channels; ``tsa`` the encoder's temporal self-attention, ``sca`` its spatial
cross-attention on the 14 x 25 C5 map of a 448 x 800 image, ``det`` / ``map`` the heads'
cross-attention to the BEV) and each input dtype it prints, first, the largest error of the fused
output and of its three gradients (values, locations, weights) against the reference run in float64,
as a share of the reference's largest magnitude; second, the median forward and forward + backward
milliseconds of both, measured alternately (reference, fused, reference, ...) in one process after
``--warmup`` rounds, between ``torch.cuda.synchronize()`` calls, with the speed-up (reference / fused).
No torch.compile, no autocast: the op alone, with the dtype given to every input.

``--tiny`` shrinks every case to a few queries on small levels, for running the script on a CPU under
Triton's interpreter (its times there mean nothing).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import torch

from pipkit.bench import report_table
from pipkit.models.ops.deform_attn import multi_scale_deformable_attention_reference
from pipkit.models.ops.msda_triton import multi_scale_deformable_attention_fused

DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


class Case(NamedTuple):
    """One call's sizes: batch N (x cameras), queries Q, heads M, channels per head D, levels (H, W), points P."""

    n: int
    q: int
    m: int
    d: int
    levels: tuple[tuple[int, int], ...]
    p: int


CASES = {
    "tsa": Case(2, 200 * 200, 8, 32, ((200, 200),), 4),  # current and previous BEV stacked, 2 x 2 points
    "sca": Case(6, 10000, 8, 32, ((14, 25),), 8),  # per camera, its visible cells, 2 points x 4 pillar heights
    "det": Case(1, 300, 8, 32, ((200, 200),), 4),
    "map": Case(1, 100 * 20, 8, 32, ((200, 200),), 4),
}
TINY = Case(2, 9, 2, 4, ((5, 7), (3, 2)), 3)


def inputs(case: Case, dtype: torch.dtype, device: str, seed: int = 0):
    """Values per level, locations (10 % of them outside [0, 1]), softmax weights; leaves that require grad."""
    gen = torch.Generator(device=device).manual_seed(seed)
    num_levels = len(case.levels)
    values = [torch.randn(case.n, case.m, case.d, h, w, device=device, generator=gen).to(dtype).requires_grad_()
              for h, w in case.levels]
    loc = torch.rand(case.n, case.q, case.m, num_levels, case.p, 2, device=device, generator=gen) * 1.1 - 0.05
    logits = torch.randn(case.n, case.q, case.m, num_levels * case.p, device=device, generator=gen)
    weights = logits.softmax(-1).view(case.n, case.q, case.m, num_levels, case.p)
    return values, loc.to(dtype).requires_grad_(), weights.to(dtype).requires_grad_()


def errors(case: Case, dtype: torch.dtype, device: str) -> dict[str, float]:
    """Largest |fused - float64 reference| of the output and each gradient, over the reference's largest |value|."""
    values, loc, weights = inputs(case, dtype, device)
    grad_out = torch.randn(case.n, case.q, case.m * case.d, device=device).to(dtype)
    leaves = [*values, loc, weights]
    out = multi_scale_deformable_attention_fused(values, loc, weights)
    got = [out, *torch.autograd.grad(out, leaves, grad_out)]
    leaves64 = [t.detach().double().requires_grad_() for t in leaves]
    ref = multi_scale_deformable_attention_reference(leaves64[:-2], leaves64[-2], leaves64[-1])
    want = [ref, *torch.autograd.grad(ref, leaves64, grad_out.double())]
    rel = [((g.double() - w).abs().max() / w.abs().max().clamp_min(1e-30)).item() for g, w in zip(got, want, strict=True)]
    return {"out": rel[0], "grad values": max(rel[1:-2]), "grad loc": rel[-2], "grad weights": rel[-1]}


def median_ms(fns: dict[str, Callable[[], object]], repeats: int, warmup: int, sync: Callable[[], None]) -> dict:
    """Median ms of each function, called in turn round after round (A, B, A, B, ...)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for i in range(warmup + repeats):
        for name, fn in fns.items():
            sync()
            start = time.perf_counter()
            fn()
            sync()
            if i >= warmup:
                times[name].append(1e3 * (time.perf_counter() - start))
    return {name: statistics.median(ts) for name, ts in times.items()}


def timings(case: Case, dtype: torch.dtype, device: str, repeats: int, warmup: int) -> dict[str, float]:
    """Median forward and forward + backward ms of the reference and the fused op, alternated."""
    values, loc, weights = inputs(case, dtype, device)
    leaves = [*values, loc, weights]
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    impls = {"ref": multi_scale_deformable_attention_reference, "fused": multi_scale_deformable_attention_fused}

    def forward(fn):  # noqa: ANN001, ANN202
        return lambda: fn(values, loc, weights)

    def both(fn):  # noqa: ANN001, ANN202
        return lambda: torch.autograd.grad(fn(values, loc, weights).float().square().sum(), leaves)

    with torch.no_grad():
        fwd = median_ms({k: forward(f) for k, f in impls.items()}, repeats, warmup, sync)
    fwd_bwd = median_ms({k: both(f) for k, f in impls.items()}, repeats, warmup, sync)
    return {"fwd ref ms": fwd["ref"], "fwd fused ms": fwd["fused"], "fwd speed-up": fwd["ref"] / fwd["fused"],
            "fwd+bwd ref ms": fwd_bwd["ref"], "fwd+bwd fused ms": fwd_bwd["fused"],
            "fwd+bwd speed-up": fwd_bwd["ref"] / fwd_bwd["fused"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=tuple(CASES))
    parser.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=tuple(DTYPES))
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--tiny", action="store_true", help="small shapes, to run the script under the interpreter")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("check_deform_attn_fused: no CUDA device here (--device cpu --tiny runs it under TRITON_INTERPRET=1)")
    err_rows, time_rows = [], []
    for name in args.cases:
        case = TINY if args.tiny else CASES[name]
        for dtype_name in args.dtypes:
            dtype = DTYPES[dtype_name]
            label = {"case": name, "dtype": dtype_name}
            err_rows.append({**label, **errors(case, dtype, args.device)})
            time_rows.append({**label, **timings(case, dtype, args.device, args.repeats, args.warmup)})
            if args.device == "cuda":
                torch.cuda.empty_cache()
    card = torch.cuda.get_device_name() if args.device == "cuda" else "cpu (interpreter: times mean nothing)"
    report_table(f"Fused deformable attention: largest error against float64 grid_sample, share of its scale "
                 f"({card})", err_rows, {k: ".1e" for k in ("out", "grad values", "grad loc", "grad weights")})
    report_table(f"Fused deformable attention vs grid_sample: median ms, alternated, {args.repeats} rounds ({card})",
                 time_rows, {k: ".3f" for k in time_rows[0] if k not in ("case", "dtype")})


if __name__ == "__main__":
    main()
