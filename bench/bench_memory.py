"""Memory of one PIP training step, by stage, measured without materialising the tensors.

    python bench/bench_memory.py                                   # paper_r50, 448x800, T_h=4, batch 1
    python bench/bench_memory.py --json memory.json
    python bench/bench_memory.py --check                           # the tracker vs a real run's RSS, reduced size
    python bench/bench_memory.py --time 5                          # the options' step time, reduced size

Method: the model is built (random weights, ``FROM_SCRATCH_OVERRIDES``) and its parameters replaced
by fake tensors (``FakeTensorMode``); one warm-up step makes the AdamW states, then the measured
step runs forward, loss, backward (``layer_reduction`` as configured), gradient clipping and the
AdamW step under :class:`pipkit.profiling.MemoryTracker`, which counts live storage bytes as the
operators make and free them (see its docstring). ``16-mixed`` runs the forward and the loss under
fp16 autocast with CUDA's cast policy (:func:`pipkit.profiling.cuda_autocast_policy`), the loss
scaled as GradScaler scales it, fp32 parameters, grads and AdamW states, as ``trainer=ddp`` on a GPU.

The counts are tensor bytes: a CUDA card also holds its context (about 0.5 GB), cuDNN / cuBLAS
workspaces and the caching allocator's fragmentation on top (docs/memory.md).

The operators on real inputs alone (the GT's masks, the camera geometry: how many BEV cells each
camera sees) run for real, so the data-dependent shapes they give are exact; the Hungarian
matching of fake predictions gets a stand-in of the right shape (the first min(Q, G) queries
matched to the GT in order; the cost matrix is still built and counted).

``--check`` runs the same code at a reduced size with real tensors, in a fresh subprocess per
variant, and compares the tracker's peak with the process's peak RSS growth over the step
(``ru_maxrss``; what the allocator really took from the OS, which includes glibc's
fragmentation and the CPU kernels' scratch buffers).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

import torch
from torch._subclasses.fake_tensor import FakeTensor, FakeTensorMode

from pipkit.bench import report_table
from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import Batch
from pipkit.geometry import rig_img_from_ego
from pipkit.models.backbones import FROM_SCRATCH_OVERRIDES
from pipkit.profiling import MemoryTracker, cuda_autocast_policy, fake_copy

PAPER = ["experiment=paper_r50", *FROM_SCRATCH_OVERRIDES.split()]
OPTIONS = {
    "none": [],
    "checkpointing": ["model.bev_encoder.activation_checkpointing=true", "model.det_head.activation_checkpointing=true",
                      "model.map_head.activation_checkpointing=true"],
}
OPTIONS["checkpointing+chunking"] = [*OPTIONS["checkpointing"], "model.bev_encoder.sampling_chunk_queries=4096"]
GIB = 1024**3
# a reduced size for --check: fits this machine's RAM with real tensors
CHECK_SIZE = ["data.image_size=[224,400]", "data.num_history_frames=2", "model.bev_encoder.bev_shape=[50,50]"]


def training_batch(data: dict, num_gt: int = 40, num_map: int = 30) -> Batch:
    """A batch of the config's image shapes with ``num_gt`` agents and ``num_map`` map elements in range."""
    h, w = data["image_size"]
    t_h, n_v, t_f = data["num_history_frames"], 6, data["num_future_steps"]
    n_p = data["map_num_points"]
    g = torch.Generator().manual_seed(0)
    rig = torch.from_numpy(rig_img_from_ego((h, w)))
    boxes = torch.cat([torch.rand(num_gt, 2, generator=g) * 60 - 30, torch.zeros(num_gt, 1),
                       torch.tensor([2.0, 4.5, 1.6]).expand(num_gt, 3), torch.rand(num_gt, 1, generator=g) * 6,
                       torch.randn(num_gt, 2, generator=g)], dim=1)
    future = boxes[:, None, :2] + torch.cumsum(torch.randn(num_gt, t_f, 2, generator=g), dim=1)
    xs = torch.linspace(-10, 10, n_p)
    map_pts = torch.stack([xs.expand(num_map, n_p), torch.linspace(-12, 12, num_map)[:, None].expand(num_map, n_p)], -1)
    return Batch(
        imgs=torch.randn(1, t_h, n_v, 3, h, w, generator=g),
        img_from_ego=rig.expand(1, t_h, n_v, 4, 4).clone(),
        ego_from_past=torch.eye(4).expand(1, t_h, 4, 4).clone(),
        gt_boxes=[boxes], gt_labels=[torch.randint(0, 10, (num_gt,), generator=g)],
        gt_future=[future], gt_future_valid=[torch.ones(num_gt, t_f, dtype=torch.bool)],
        gt_map_pts=[map_pts], gt_map_labels=[torch.randint(0, 3, (num_map,), generator=g)],
        meta=[{}],
    )


@contextlib.contextmanager
def fake_stand_ins() -> Iterator[None]:
    """The Hungarian matching of fake predictions: the first min(Q, G) queries to the GT in order."""
    from pipkit.losses import matching

    real_hungarian = matching.hungarian

    def hungarian(cost: torch.Tensor):
        if not isinstance(cost, FakeTensor):
            return real_hungarian(cost)
        n = min(cost.shape)
        return torch.arange(n, device=cost.device), torch.arange(n, device=cost.device)

    with mock.patch.object(matching, "hungarian", hungarian):
        yield


STAGES = {"backbone": "backbone", "bev_encoder": "bev_encoder", "det_head": "det_head", "map_head": "map_head",
          "map_encoder": "motion", "interactor": "motion", "traj_decoder": "motion"}


def _optimizer(module) -> torch.optim.Optimizer:
    """AdamW as PIPModule.configure_optimizers builds it (fused, as on a GPU: no foreach temporaries)."""
    return torch.optim.AdamW(module._param_groups(), lr=module.optim_cfg["lr"], fused=True)


def _step(module, batch: Batch, optimizer, tracker: MemoryTracker | None, mixed: bool, clip: float | None) -> None:
    """One training step as Lightning runs it: forward + loss (under autocast for 16-mixed), the scaled
    loss's backward, gradient clipping, the optimizer step, gradients set to None."""
    stage = tracker.stage if tracker is not None else (lambda _: contextlib.nullcontext())
    autocast = torch.autocast("cpu", dtype=torch.float16) if mixed else contextlib.nullcontext()
    with cuda_autocast_policy(enabled=mixed):  # also for the backward: checkpointed layers recompute under autocast
        with autocast:
            with stage("forward"):  # what runs between the named parts (the assembler's own steps)
                out = module.model(batch)
            with stage("loss"):
                loss = module.criterion(out, batch)["loss/total"]
        del out
        with stage("backward"):
            (loss * 65536.0 if mixed else loss).backward()  # GradScaler's initial scale
        del loss
    with stage("optimizer"):
        if clip:
            torch.nn.utils.clip_grad_norm_([p for p in module.parameters() if p.grad is not None], clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)


def measure(overrides: list[str], mixed: bool, fake: bool = True) -> dict:
    """The tracker's figures (bytes) of the second training step of ``overrides``' config."""
    cfg = compose("train", overrides)
    torch.manual_seed(0)
    module = build_module(cfg).train()
    clip = cfg.trainer.get("gradient_clip_val")
    data = dict(cfg.data)
    mode = FakeTensorMode(allow_non_fake_inputs=True) if fake else contextlib.nullcontext()
    if fake:
        fake_copy(module, mode)
    batch = training_batch(data)
    tracker = MemoryTracker(real_without_fake_inputs=fake)
    params = [p for p in module.parameters()]
    tracker.track(params, "param")
    tracker.track([b for b in module.buffers()], "param")
    tracker.track_grads(params)
    optimizer = _optimizer(module)
    with mode, fake_stand_ins():
        batch = batch.to("cpu") if not fake else _fake_batch(batch, mode)
        tracker.track([batch.imgs, batch.img_from_ego, batch.ego_from_past], "activation")
        with tracker:
            _step(module, batch, optimizer, None, mixed, clip)  # the warm-up: makes the AdamW states
            tracker.track([t for s in optimizer.state.values() for t in s.values() if torch.is_tensor(t)],
                          "optimizer")
            tracker.reset_peaks()
            with tracker.stage_modules({STAGES[n]: getattr(module.model, n, None) for n in STAGES}):
                _step(module, batch, optimizer, tracker, mixed, clip)
    report = tracker.report().as_dict()
    report["param_bytes"] = sum(p.numel() * p.element_size() for p in params)
    report["grad_bytes"] = sum(p.numel() * p.element_size() for p in params if p.requires_grad)
    report["optimizer_bytes"] = tracker.bytes_of("optimizer")
    report["num_params"] = sum(p.numel() for p in params)
    return report


def _fake_batch(batch: Batch, mode: FakeTensorMode) -> Batch:
    """The batch's images as fake tensors (the GT stays real: the loss's masks read its values)."""
    return Batch(**{**batch.__dict__, "imgs": mode.from_tensor(batch.imgs)})


def _rss_child(overrides: list[str], mixed: bool) -> None:
    """In a fresh process: the tracker's peak and the RSS growth (bytes) of one real training step."""
    torch.set_num_threads(1)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    report = measure(overrides, mixed, fake=False)
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"tracker": report["peak_bytes"], "rss_growth": peak_rss - base}))


def check(mixed: bool) -> list[dict]:
    """The real run's tracker peak vs its RSS growth at the reduced size, and the tracker's fake-mode peak."""
    rows = []
    for name, extra in OPTIONS.items():
        overrides = [*PAPER, *CHECK_SIZE, *extra]
        cmd = [sys.executable, __file__, "--rss-child", json.dumps(overrides)] + (["--mixed"] if mixed else [])
        real = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
        fake = measure(overrides, mixed)["peak_bytes"]
        rows.append({"options": name, "fake_peak_GiB": fake / GIB, "real_peak_GiB": real["tracker"] / GIB,
                     "rss_growth_GiB": real["rss_growth"] / GIB, "rss_over_tracker": real["rss_growth"] / real["tracker"]})
    return rows


def step_times(repeats: int) -> list[dict]:
    """CPU seconds of a real fp32 training step at the reduced size, per option set: the variants' steps
    alternate (A, B, C, A, B, C, ...) in this one process, so that other load hits them alike; medians."""
    import statistics
    import time

    runs = {}
    for name, extra in OPTIONS.items():
        cfg = compose("train", [*PAPER, *CHECK_SIZE, *extra])
        torch.manual_seed(0)
        module = build_module(cfg).train()
        runs[name] = (module, _optimizer(module), training_batch(dict(cfg.data)), cfg.trainer.get("gradient_clip_val"))
    times: dict[str, list[float]] = {name: [] for name in runs}
    for i in range(repeats + 1):  # the first round warms up
        for name, (module, optimizer, batch, clip) in runs.items():
            start = time.perf_counter()
            _step(module, batch, optimizer, None, False, clip)
            if i:
                times[name].append(time.perf_counter() - start)
    base = statistics.median(times["none"])
    return [{"options": name, "step_median_s": statistics.median(t), "min_s": min(t), "max_s": max(t),
             "vs_none": statistics.median(t) / base} for name, t in times.items()]


def table_rows(name: str, precision: str, report: dict) -> list[dict]:
    """Per stage: live bytes at its end and its peaks, GiB."""
    rows = [{"options": name, "precision": precision, "stage": s["stage"], "live_end_GiB": s["live_end_bytes"] / GIB,
             "peak_GiB": s["peak_bytes"] / GIB, "act_peak_GiB": s["activation_peak_bytes"] / GIB}
            for s in report["stages"] if s["stage"] != "other"]
    rows.append({"options": name, "precision": precision, "stage": "STEP", "live_end_GiB": None,
                 "peak_GiB": report["peak_bytes"] / GIB, "act_peak_GiB": report["activation_peak_bytes"] / GIB})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="also write every figure (bytes) here")
    parser.add_argument("--check", action="store_true",
                        help="only the tracker vs RSS at a reduced size (real tensors), not the paper table")
    parser.add_argument("--time", type=int, metavar="N",
                        help="only the step time of each option set at the reduced size, N alternating rounds")
    parser.add_argument("--override", action="append", default=[], help="extra config overrides (repeatable)")
    parser.add_argument("--rss-child", help=argparse.SUPPRESS)
    parser.add_argument("--mixed", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.rss_child:
        _rss_child(json.loads(args.rss_child), args.mixed)
        return
    fmt = {"live_end_GiB": ".2f", "peak_GiB": ".2f", "act_peak_GiB": ".2f"}
    results: dict = {"config": [*PAPER, *args.override], "variants": {}}
    if args.time:
        rows = step_times(args.time)
        report_table(f"real fp32 CPU training step, {torch.get_num_threads()} threads, variants alternating, "
                     + " ".join(CHECK_SIZE), rows, {"step_median_s": ".2f", "min_s": ".2f", "max_s": ".2f",
                                                   "vs_none": ".2f"})
        return
    if args.check:
        rows = check(mixed=False)
        report_table("tracker vs peak RSS growth, real CPU step, fp32, " + " ".join(CHECK_SIZE), rows,
                     {"fake_peak_GiB": ".3f", "real_peak_GiB": ".3f", "rss_growth_GiB": ".3f", "rss_over_tracker": ".2f"})
        if args.json:
            args.json.write_text(json.dumps({"check": rows}, indent=1))
        return
    rows, totals = [], []
    for precision, mixed in (("32", False), ("16-mixed", True)):
        for name, extra in OPTIONS.items():
            report = measure([*PAPER, *args.override, *extra], mixed)
            results["variants"][f"{precision}/{name}"] = report
            rows += table_rows(name, precision, report)
            totals.append({"options": name, "precision": precision, "params_M": report["num_params"] / 1e6,
                           "params_GiB": report["param_bytes"] / GIB, "grads_GiB": report["grad_bytes"] / GIB,
                           "adamw_GiB": report["optimizer_bytes"] / GIB,
                           "act_peak_GiB": report["activation_peak_bytes"] / GIB,
                           "step_peak_GiB": report["peak_bytes"] / GIB, "peak_stage": report["peak_stage"]})
    report_table("memory of one training step, by stage (tensor bytes; GiB = 2**30 B)", rows, fmt)
    report_table("totals", totals, {k: ".2f" for k in ("params_M", "params_GiB", "grads_GiB", "adamw_GiB",
                                                         "act_peak_GiB", "step_peak_GiB")})
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
