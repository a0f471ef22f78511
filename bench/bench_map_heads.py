"""Map heads: one decoder layer's forward+backward time and its self-attention's size.

    python bench/bench_map_heads.py                  # N_I x N_P = 100 x 10 and 200 x 20, C = 256, B = 1
    python bench/bench_map_heads.py --device cuda    # adds the measured peak memory of the layer

For ``maptr`` (full self-attention over N_I * N_P queries), ``maptr_decoupled`` (within each
instance, then across instances per point index; the ``+ aux`` row is training mode with
MapTRv2's 6 x N_I one-to-many queries in their own group) and ``instance`` (one query per
element), one decoder layer of the head (self-attention, deformable cross-attention to a 50 x 50
BEV, FFN) is timed forward and forward+backward, and its self-attention alone forward+backward.
"attn elems" is the number of attention weights per layer (B * heads * sum of L_q * L_k over the
attention calls), counted by hooks, and "attn MB" their fp32 size: what the softmax materializes
(and keeps for backward) when attention runs as plain matmuls. On CPU there is no allocator
high-water mark to read, so the peak-memory column is filled on CUDA only.

Best of ``--repeat`` after one warm-up, wall seconds; 2 shared CPU cores inflate times but not the
ratios much.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
from torch import nn

from pipkit.bench import report_table
from pipkit.models.heads.map import MapTRHead
from pipkit.models.heads.map_decoupled import MapTRDecoupledHead
from pipkit.models.heads.map_instance import InstanceMapHead

BEV_RANGE = (-32.0, 32.0, -32.0, 32.0)
MAP_RANGE = (-30.0, 30.0, -15.0, 15.0)


def best_of(fn: Callable[[], None], repeat: int, device: torch.device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return min(times)


def layer_inputs(head: nn.Module, batch: int, bev_hw: int, device: torch.device) -> tuple[dict, int, int]:
    """``(kwargs of one layer call, queries Q, instances N)`` as the head's forward would make them."""
    c, n_p = head.embed_dims, head.num_points
    n = head.num_instances
    kwargs: dict = {}
    if isinstance(head, InstanceMapHead):
        q = n
    else:
        groups = [n]
        if isinstance(head, MapTRDecoupledHead) and head.training and head.num_aux_instances:
            groups.append(head.num_aux_instances)
        n = sum(groups)
        q = n * n_p
        kwargs = {"num_instances": n, "num_points": n_p}
        if isinstance(head, MapTRDecoupledHead):
            kwargs["instance_groups"] = groups
    g = torch.Generator(device="cpu").manual_seed(0)
    tensors = {
        "query": torch.randn(batch, q, c, generator=g),
        "query_pos": torch.randn(batch, q, c, generator=g),
        "reference_uv": torch.rand(batch, q, 2, generator=g),
        "bev": torch.randn(batch, c, bev_hw, bev_hw, generator=g),
    }
    tensors = {k: v.to(device).requires_grad_(k in ("query", "bev")) for k, v in tensors.items()}
    return {**tensors, **kwargs}, q, n


def attention_elements(layer: nn.Module, inputs: dict) -> int:
    counts: list[int] = []

    def hook(module: nn.MultiheadAttention, args: tuple, kwargs: dict) -> None:
        counts.append(args[0].shape[0] * args[0].shape[1] * args[1].shape[1] * module.num_heads)

    handles = [m.register_forward_pre_hook(hook, with_kwargs=True)
               for m in layer.modules() if isinstance(m, nn.MultiheadAttention)]
    with torch.no_grad():
        layer(**inputs)
    for h in handles:
        h.remove()
    return sum(counts)


def measure(layer: nn.Module, inputs: dict, repeat: int, device: torch.device) -> tuple[float, float, float, str]:
    """``(forward s, forward+backward s, self-attention forward+backward s, peak MB or "-")`` of one layer."""
    attn_kwargs = {k: v for k, v in inputs.items() if k not in ("reference_uv", "bev")}

    def fwd() -> None:
        with torch.no_grad():
            layer(**inputs)

    def fwd_bwd() -> None:
        layer(**inputs).sum().backward()

    def attn_fwd_bwd() -> None:
        layer.self_attention(**attn_kwargs).sum().backward()

    t_f = best_of(fwd, repeat, device)
    base = 0
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    t_fb = best_of(fwd_bwd, repeat, device)
    peak = f"{(torch.cuda.max_memory_allocated(device) - base) / 2**20:.0f}" if device.type == "cuda" else "-"
    return t_f, t_fb, best_of(attn_fwd_bwd, repeat, device), peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--embed-dims", type=int, default=256)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--sizes", default="100x10,200x20", help="N_I x N_P pairs, comma-separated")
    parser.add_argument("--no-aux", action="store_true", help="skip the maptr_decoupled + aux (training) rows")
    args = parser.parse_args()
    device = torch.device(args.device)
    c = args.embed_dims
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    rows = []
    variants: list[tuple[str, type[nn.Module], dict, bool]] = [
        ("maptr", MapTRHead, {}, False),
        ("maptr_decoupled", MapTRDecoupledHead, {"num_aux_instances": 0}, False),
        ("maptr_decoupled + aux", MapTRDecoupledHead, {"aux_repeat": 6}, True),
        ("instance", InstanceMapHead, {}, False),
    ]
    for n_i, n_p in sizes:
        for label, cls, extra, train in variants:
            if train and args.no_aux:
                continue
            head = cls(embed_dims=c, num_instances=n_i, num_points=n_p, num_layers=1, num_heads=8,
                       num_cross_points=4, bev_range_m=BEV_RANGE, map_range_m=MAP_RANGE, dropout=0.0, **extra)
            head = head.to(device).train(train)
            layer = head.layers[0]
            inputs, q, n = layer_inputs(head, args.batch, 50, device)
            elems = attention_elements(layer, inputs)
            t_f, t_fb, t_a, peak = measure(layer, inputs, args.repeat, device)
            rows.append({"N_I x N_P": f"{n_i}x{n_p}", "head": label, "instances": n, "queries": q,
                         "attn_elems": elems, "attn_MB": elems * 4 / 2**20, "fwd_s": t_f, "fwd_bwd_s": t_fb,
                         "self_attn_fwd_bwd_s": t_a, "peak_MB": peak})
            print(f"  done {label} {n_i}x{n_p}", flush=True)
    report_table(f"map heads, one decoder layer, C={c}, B={args.batch}, 8 heads, BEV 50x50, {device}, "
                 f"{torch.get_num_threads()} threads", rows,
                 {"attn_elems": ".3g", "attn_MB": ".1f", "fwd_s": ".3f", "fwd_bwd_s": ".3f", "self_attn_fwd_bwd_s": ".3f"})


if __name__ == "__main__":
    main()
