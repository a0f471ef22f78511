"""Inference latency and throughput of a PIP config, stage by stage (``pipkit bench``).

The model's own sub-steps are called in :meth:`pipkit.models.pip.PIP.forward`'s order, each
timed on the wall clock (``time.perf_counter``, with ``torch.cuda.synchronize()`` around every
stage on CUDA), so no model code changes for the bench:

    backbone  model.features_for(batch, stream) (B, T, N_v, C, h, w) per level
    bev       model.encode_features(feats, ...)  (B, C, H_bev, W_bev)
    det_head  model.det_head(bev)
    map_head  model.map_head(bev)
    motion    model._predict_motion(...)         interactor + trajectory decoder
    postprocess  postprocess(out, metas)         -> Predictions
    total     the sum of the above, timed end to end

A plain ``postprocess(model(batch))`` is timed as well (``forward``): it should agree with
``total`` within noise. Warm-up runs are excluded; every figure is over ``repeats`` runs.

Streaming (``pipkit bench streaming=true``, the default, where the model can stream): every run after a
first untimed one reads the previous run's BEV state (``PIP.forward(batch, stream)``), as inference over a
scene in time order does, so the backbone sees the current frame only and the encoder computes one BEV;
``streaming=false`` times the recompute of the whole history window.

:func:`report_table` is how the scripts in ``bench/`` report: each prints its tables as Markdown and,
under ``bench/run_all.py`` (``make bench``), also hands their rows over for the suite's one JSON file.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from pipkit.data.types import Batch
from pipkit.errors import ConfigError, PipkitError
from pipkit.geometry import rig_img_from_ego
from pipkit.models.output import BEVStream, PIPOutput
from pipkit.models.postprocess import postprocess
from pipkit.validation import check_nonnegative_int, check_positive_int

STAGES = ("backbone", "bev_encoder", "det_head", "map_head", "motion", "postprocess")
"""The timed stages, in the order PIP.forward runs them; ``total`` is their end-to-end sum."""


def resolve_device(device: str) -> torch.device:
    """``auto`` (CUDA when available, else CPU), ``cpu`` or ``cuda[:N]``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PipkitError(f"device={device}: CUDA is not available here (torch {torch.__version__}); use device=cpu")
    try:
        return torch.device(device)
    except RuntimeError:
        raise ConfigError(f"device={device}: expected auto, cpu or cuda[:N]") from None


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "cpu"


def synthetic_batch(image_hw: tuple[int, int], num_history_frames: int, num_cameras: int, batch_size: int,
                    device: torch.device, seed: int = 0) -> Batch:
    """A batch of the configured shape: ``imgs (B, T_h, N_v, 3, H, W)`` random normal images, a
    plausible camera ring (:func:`pipkit.geometry.rig_img_from_ego`), a static ego; no GT."""
    h, w = (int(v) for v in image_hw)
    rig = torch.from_numpy(rig_img_from_ego((h, w))).float()
    if rig.shape[0] != num_cameras:
        raise ConfigError(f"model.num_cameras={num_cameras}: the synthetic rig has {rig.shape[0]} cameras")
    gen = torch.Generator().manual_seed(seed)
    b, t = int(batch_size), int(num_history_frames)
    return Batch(
        imgs=torch.randn(b, t, num_cameras, 3, h, w, generator=gen).to(device),
        img_from_ego=rig.expand(b, t, num_cameras, 4, 4).clone().to(device),
        ego_from_past=torch.eye(4).expand(b, t, 4, 4).clone().to(device),
        gt_boxes=[], gt_labels=[], gt_future=[], gt_future_valid=[], gt_map_pts=[], gt_map_labels=[],
        meta=[{} for _ in range(b)],
    )


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass(frozen=True)
class StagedPass:
    """One timed pass: ``times`` seconds per stage and ``total``; ``stream`` the BEV state it leaves for
    the next frame (None where the model does not stream)."""

    times: dict[str, float]
    stream: BEVStream | None


def staged_pass(model, batch: Batch, post_cfg: Mapping[str, Any], device: torch.device,
                stream: BEVStream | None = None) -> StagedPass:
    """One inference pass through PIP's sub-steps, streaming from ``stream`` where given.

    Mirrors :meth:`PIP.forward` (+ postprocess), so the outputs are those of ``model(batch, stream)``.
    """
    times: dict[str, float] = {}

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        _sync(device)
        start = time.perf_counter()
        result = fn()
        _sync(device)
        times[name] = time.perf_counter() - start
        return result

    model.check_batch(batch)
    _sync(device)
    start = time.perf_counter()
    feats = timed("backbone", lambda: model.features_for(batch, stream))
    enc = timed("bev_encoder", lambda: model.encode_features(feats, batch, stream))
    out = PIPOutput()
    det = timed("det_head", lambda: model.run_det_head(enc.bev, enc.history_bev))
    maps = timed("map_head", lambda: model.map_head(enc.bev) if model.map_head is not None else None)
    if det is not None:
        out.det_logits, out.det_boxes = det["det_logits"], det["det_boxes"]
        out.det_heatmap, out.det_query_scores = det.get("det_heatmap"), det.get("det_query_scores")
    if maps is not None:
        out.map_logits, out.map_pts = maps["map_logits"], maps["map_pts"]
    timed("motion", lambda: model._predict_motion(out, det, maps, batch) if model.has_motion else None)
    timed("postprocess", lambda: postprocess(out, batch.meta, **post_cfg))
    _sync(device)
    times["total"] = time.perf_counter() - start
    return StagedPass(times=times, stream=enc.stream)


def plain_forward(model, batch: Batch, post_cfg: Mapping[str, Any], device: torch.device,
                  stream: BEVStream | None = None) -> float:
    """Seconds of one ``postprocess(model(batch, stream))``, for checking the staged total."""
    _sync(device)
    start = time.perf_counter()
    postprocess(model(batch, stream=stream), batch.meta, **post_cfg)
    _sync(device)
    return time.perf_counter() - start


def summarize(seconds: list[float]) -> dict[str, float]:
    """Milliseconds: median, p10, p90, min, max of ``seconds``."""
    ms = sorted(s * 1e3 for s in seconds)
    if len(ms) >= 2:
        deciles = statistics.quantiles(ms, n=10, method="inclusive")
        p10, p90 = deciles[0], deciles[-1]
    else:
        p10 = p90 = ms[0]
    return {"median_ms": statistics.median(ms), "p10_ms": p10, "p90_ms": p90, "min_ms": ms[0], "max_ms": ms[-1]}


@dataclass
class BenchResult:
    stages: dict[str, dict[str, float]]
    forward: dict[str, float]
    samples_per_s: float
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {**self.info, "stages": self.stages, "forward": self.forward, "samples_per_s": self.samples_per_s}


@torch.no_grad()
def run_bench(model, batch: Batch, post_cfg: Mapping[str, Any], device: torch.device, repeats: int,
              warmup: int, streaming: bool = False) -> BenchResult:
    """Time ``repeats`` staged passes and ``repeats`` plain passes (after ``warmup`` of each); with
    ``streaming`` (where ``model.can_stream``) each pass streams from the state of the one before, the first
    from an untimed recompute (see the module docstring)."""
    check_positive_int("repeats", repeats, error=ConfigError)
    check_nonnegative_int("warmup", warmup, error=ConfigError)
    model.eval()
    streams = bool(streaming) and model.can_stream
    state = model(batch).stream if streams else None
    runs: dict[str, list[float]] = {name: [] for name in (*STAGES, "total")}
    plain: list[float] = []
    for i in range(warmup + repeats):  # interleaved, so that drift on a busy machine hits both alike
        staged = staged_pass(model, batch, post_cfg, device, state)
        forward_s = plain_forward(model, batch, post_cfg, device, state)
        state = staged.stream if streams else None
        if i >= warmup:
            for name, seconds in staged.times.items():
                runs[name].append(seconds)
            plain.append(forward_s)
    stages = {name: summarize(values) for name, values in runs.items()}
    batch_size = int(batch.imgs.shape[0])
    return BenchResult(stages=stages, forward=summarize(plain),
                       samples_per_s=batch_size / (stages["total"]["median_ms"] / 1e3), info={"streaming": streams})


def environment(model, batch: Batch, device: torch.device) -> dict[str, Any]:
    return {
        "device": str(device),
        "device_name": device_name(device),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "params": sum(p.numel() for p in model.parameters()),
        "batch_size": int(batch.imgs.shape[0]),
        "input_shape": list(batch.imgs.shape),
    }


def rich_table(result: BenchResult, title: str = "pipkit bench"):
    """The result as a rich Table: one row per stage, total and the plain forward."""
    from rich.table import Table

    table = Table(title=title)
    for column in ("stage", "median (ms)", "p10-p90 (ms)", "min-max (ms)", "share"):
        table.add_column(column, justify="left" if column == "stage" else "right")
    total = result.stages["total"]["median_ms"]

    def row(name: str, s: dict[str, float], share: str) -> None:
        table.add_row(name, f"{s['median_ms']:.2f}", f"{s['p10_ms']:.2f}-{s['p90_ms']:.2f}",
                      f"{s['min_ms']:.2f}-{s['max_ms']:.2f}", share)

    for name in STAGES:
        s = result.stages[name]
        row(name, s, f"{100 * s['median_ms'] / total:.0f} %" if total > 0 else "-")
    row("total", result.stages["total"], "100 %")
    row("forward (plain)", result.forward, f"{100 * result.forward['median_ms'] / total:.0f} %" if total else "-")
    info = result.info
    table.caption = (f"{result.samples_per_s:.2f} samples/s | batch {info.get('batch_size')} | "
                     f"params {info.get('params', 0) / 1e6:.2f} M | {info.get('device_name')} ({info.get('device')}) | "
                     f"torch {info.get('torch')} | threads {info.get('threads')} | "
                     f"{info.get('repeats')} repeats after {info.get('warmup')} warm-up | "
                     f"{'streaming' if info.get('streaming') else 'recomputing the history window'}")
    return table


ROWS_ENV = "PIPKIT_BENCH_ROWS"
"""Where :func:`report_table` appends its tables (one JSON object a line): set by ``bench/run_all.py``."""


def _cell(value: Any, fmt: str | None) -> str:
    if value is None:
        return "-"
    if fmt is not None:
        return format(value, fmt)
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1e-2 and value != 0 else f"{value:.2f}"
    return str(value)


def markdown_table(rows: Sequence[Mapping[str, Any]], formats: Mapping[str, str] | None = None) -> str:
    """``rows`` (dicts with the same keys, the columns) as a Markdown table; ``formats`` maps a column to
    a format spec (``".1f"``), other floats get 2 decimals (3 significant digits below 0.01)."""
    if not rows:
        return "(no rows)"
    columns = list(rows[0])
    formats = formats or {}
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row.get(c), formats.get(c)) for c in columns) + " |" for row in rows]
    return "\n".join(lines)


def report_table(title: str, rows: Sequence[Mapping[str, Any]], formats: Mapping[str, str] | None = None,
                 note: str = "") -> None:
    """Print ``title``, ``rows`` as a Markdown table (:func:`markdown_table`) and ``note``; where
    ``$PIPKIT_BENCH_ROWS`` names a file, also append ``{"title", "rows", "note"}`` to it as one JSON line
    (the rows' values as they are: numbers stay numbers)."""
    print(f"{title}\n\n{markdown_table(rows, formats)}" + (f"\n\n{note}" if note else "") + "\n", flush=True)
    target = os.environ.get(ROWS_ENV)
    if target:
        with open(target, "a") as fh:
            fh.write(json.dumps({"title": title, "rows": [dict(r) for r in rows], "note": note}, default=str) + "\n")


def read_tables(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The tables :func:`report_table` appended to ``path`` (none where it does not exist)."""
    try:
        with open(path) as fh:
            return [json.loads(line) for line in fh if line.strip()]
    except FileNotFoundError:
        return []
