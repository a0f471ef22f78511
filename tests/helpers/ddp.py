"""Real 2-process gloo runs for the DDP tests: a torchmetrics Metric, or any function of the rank."""

from __future__ import annotations

import importlib
import socket
import warnings
from collections.abc import Callable
from typing import Any


def free_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _metric_rounds(rank: int, metric_path: str, shards: list) -> list[Any]:
    """This rank's ``compute()`` of every round of :func:`metric_on_two_ranks`."""
    module, name = metric_path.rsplit(".", 1)
    metric_cls = getattr(importlib.import_module(module), name)
    warnings.simplefilter("ignore")  # compute() before update() on the empty rank
    results = []
    for per_rank in shards:
        metric = metric_cls()
        for batch in per_rank[rank]:
            metric.update(*batch)
        results.append(metric.compute())
    return results


def metric_on_two_ranks(metric_path: str, shards: list[list[list[tuple[Any, Any]]]]) -> list[Any]:
    """Run ``metric_path`` (``"pkg.module.Class"``, built with no arguments) on 2 gloo ranks.

    ``shards[k][rank]`` is the list of ``(preds, targets)`` update batches rank ``rank`` sees in
    round k (a rank may get none). Returns rank 0's ``compute()`` of every round.
    """
    return on_two_gloo_ranks(_metric_rounds, metric_path, shards)[0]


def _rank_entry(rank: int, port: int, queue, fn: Callable[..., Any], args: tuple) -> None:
    import pickle

    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        # pickled by value: a tensor put as is travels as a shared-memory handle that dies with this process
        queue.put(pickle.dumps((rank, fn(rank, *args))))
    finally:
        dist.destroy_process_group()


def on_two_gloo_ranks(fn: Callable[..., Any], *args: Any, timeout_s: float = 120) -> list[Any]:
    """``[fn(0, *args), fn(1, *args)]``, each run in its own spawned process of a 2-rank gloo group.

    ``fn`` must be a module-level function (spawn pickles it by name) and return a picklable value.
    Asserts that both processes exit cleanly.
    """
    import pickle

    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=_rank_entry, args=(rank, port, queue, fn, args)) for rank in range(2)]
    for proc in procs:
        proc.start()
    results = dict(pickle.loads(queue.get(timeout=timeout_s)) for _ in procs)
    for proc in procs:
        proc.join(timeout=60)
        assert proc.exitcode == 0, f"rank {procs.index(proc)} exited with {proc.exitcode}"
    return [results[0], results[1]]
