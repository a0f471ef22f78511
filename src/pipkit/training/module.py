"""The LightningModule that trains PIP with the multi-task loss."""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any, NamedTuple

import lightning as L
import torch
import torch.distributed as dist
from torch import nn

from pipkit.config import is_finite_number
from pipkit.data.types import Batch
from pipkit.errors import ConfigError, PipkitError
from pipkit.losses.multitask import MultiTaskLoss, check_motion_options
from pipkit.models.output import PIPOutput
from pipkit.models.pip import PIP, check_model_sizes
from pipkit.models.postprocess import Predictions, postprocess, postprocess_options
from pipkit.training.streaming import StreamMemory


class NonFiniteLossError(PipkitError):
    """A loss became NaN or inf; training stops before that step's update and writes no checkpoint after it."""


def check_finite_losses(losses: Mapping[str, torch.Tensor], step: int, kept: Callable[[], str]) -> None:
    """Raise :class:`NonFiniteLossError` where a loss term is NaN or inf, on this process or on another DDP rank.

    Inside a process group the ranks agree by one all-reduce, so that every rank stops at the same step: a
    rank that stopped alone would leave the others waiting in the gradient all-reduce until its timeout.
    Every rank must therefore call this at each step, as the module's steps do.

    Args:
        losses: scalar loss terms by name (``loss/<task>``, ``loss/total``).
        step: the global step, for the message.
        kept: what the message says of the run's checkpoints (called only when raising).
    """
    values = torch.stack([v.detach().float().sum() for v in losses.values()])
    non_finite = (~torch.isfinite(values).all()).to(torch.int32)  # one check for all the terms
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(non_finite, op=dist.ReduceOp.MAX)
    if not bool(non_finite):
        return
    stopped = f"training stopped before this step's update, {kept()}"
    for name, value in losses.items():
        if not torch.isfinite(value).all():
            raise NonFiniteLossError(f"{name} is {value.item()} at step {step}; {stopped}")
    raise NonFiniteLossError(f"a loss is not finite on another DDP process at step {step}; {stopped}")


class ViewCapWarning(UserWarning):
    """The BEV encoder's cross-attention dropped camera views: its per-camera cap is below what the data needs."""


def dropped_views_message(dropped: torch.Tensor | None, visible_share: torch.Tensor | None, cap: float,
                          inference: bool = False) -> str | None:
    """The one-line warning for a step (or, ``inference``, a test / predict epoch) whose encoder dropped views
    (``dropped``, ``visible_share``: ``(B,)`` or summed / maxed, see :class:`~pipkit.models.output.PIPOutput`),
    or None where it dropped none. Reads both on the host (a sync): called at the logging steps and at the
    end of an inference epoch only. At inference the cap is the checkpoint's (its model is used as saved),
    so the remedy named is training with a larger one."""
    if dropped is None or visible_share is None or not int(dropped.sum()):
        return None
    need = float(visible_share.max())
    least = f"{math.ceil(need * 100) / 100:g}"
    where, remedy = (("in this split", f"the checkpoint was trained with it; train with at least {least}")
                     if inference else ("in this step", f"set it to at least {least}"))
    return (f"model.bev_encoder.max_visible_share={cap:g} is below the share of the BEV cells one camera sees "
            f"({need:.3f}): {int(dropped.sum())} camera views of cells were dropped {where}; {remedy} (warned once)")


class StepResult(NamedTuple):
    """One step's losses by name, its scored predictions (None unless asked for) and the model's output."""

    losses: dict[str, torch.Tensor]
    preds: list[Predictions] | None
    output: PIPOutput


class PIPModule(L.LightningModule):
    """PIP + its loss + AdamW with a warm-up / cosine schedule by step.

    Args:
        model: the ``model`` config node as a dict (see :class:`pipkit.models.pip.PIP`).
        loss: the ``loss`` config node (``weights`` and loss options).
        optim: ``lr`` (2e-4), ``weight_decay`` (0.01), ``warmup_steps``, ``min_lr_ratio``, and
            ``time_budget_s``: when set, the cosine follows elapsed wall time over that budget
            instead of steps (for a demo that trains for a fixed time; pair it with
            ``trainer.max_time``); ``lr_mult``: ``{parameter-name prefix: factor}``, e.g.
            ``{model.det_head.velocity: 5}`` trains that module at 5x the lr (BEVFormer's
            ``paramwise_cfg``); the longest matching prefix wins, and a prefix that names no
            trainable parameter is an error; ``fused``: PyTorch's fused AdamW kernel (one kernel
            over all parameters instead of a Python loop over 324 tensors: 76 -> 11 ms a step on the
            demo model on a 2-core CPU, ``bench/profile_demo_step.py``); null (default) uses it where every parameter is on a CPU or
            CUDA device, false never.
        postprocess: ``max_agents``, ``max_map_elements`` for predictions.
        metrics: ``protocol`` (motion-metric protocol, ``pip``), ``cv_baseline`` (also score the
            constant-velocity baseline), ``min_score`` / ``score_threshold`` (see
            :class:`~pipkit.metrics.evaluator.StageMetrics`) and ``enabled`` (False: losses only).
            Val and test get separate :class:`~pipkit.metrics.evaluator.StageMetrics`, logged per
            epoch as ``val/<key>`` / ``test/<key>`` (e.g. ``val/EPA``, ``val/cv_minFDE``).
    """

    def __init__(
        self,
        model: Mapping[str, Any],
        loss: Mapping[str, Any],
        optim: Mapping[str, Any] | None = None,
        postprocess: Mapping[str, Any] | None = None,
        metrics: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        # the model's sizes, then the loss's own options: regression_cv's anchors_m comes from
        # loss.motion.anchors_m, one per mode
        check_model_sizes(dict(model))
        check_motion_options(dict(dict(loss).get("motion") or {}), int(dict(model).get("num_modes", 0)))
        self.model = PIP(**dict(model))
        self.criterion = MultiTaskLoss(model=self.model, **dict(loss))
        self.optim_cfg = {"lr": 2e-4, "weight_decay": 0.01, "warmup_steps": 100, "min_lr_ratio": 0.01,
                          "time_budget_s": None, "lr_mult": {}, "fused": None, **dict(optim or {})}
        check_optim_options(self.optim_cfg)
        self._param_groups()  # a bad optim.lr_mult fails here, before any data is read
        self.post_cfg = postprocess_options(postprocess)
        metrics_cfg = {"protocol": "pip", "cv_baseline": True, "enabled": True, "min_score": 0.3,
                       "score_threshold": None, "perception_range_m": None, **dict(metrics or {})}
        self.val_metrics = self._stage_metrics(metrics_cfg) if metrics_cfg["enabled"] else None
        self.test_metrics = self._stage_metrics(metrics_cfg) if metrics_cfg["enabled"] else None
        # this epoch's training losses: key -> (sum of value x batch size, sum of batch sizes)
        self._train_sums: dict[str, tuple[torch.Tensor, int]] = {}
        self._warned_dropped_views = False
        self._inference_views: tuple[torch.Tensor, torch.Tensor] | None = None  # dropped views, largest share
        self.streaming = False
        """Test and predict steps stream (:class:`StreamMemory`) where the model can; the inference
        commands set it from their ``streaming`` key. Training and its validation always recompute."""
        self.stream_memory = StreamMemory(self.model.history_stride)

    def _stage_metrics(self, cfg: Mapping[str, Any]):
        from pipkit.metrics.evaluator import StageMetrics

        return StageMetrics(
            protocol=str(cfg["protocol"]), num_modes=self.model.num_modes,
            num_future_steps=self.model.num_future_steps, with_det=self.model.det_head is not None,
            with_map=self.model.map_head is not None, with_motion=self.model.has_motion,
            cv_baseline=bool(cfg["cv_baseline"]), min_score=float(cfg["min_score"]),
            score_threshold=cfg["score_threshold"], perception_range_m=self._perception_range(cfg),
        )

    def _perception_range(self, cfg: Mapping[str, Any]) -> tuple[float, ...] | None:
        """``metrics.perception_range_m``, else, for a protocol that reads one (``pip``), the model's BEV range
        (the paper scores its perception range, the 102.4 m x 102.4 m BEV around the ego)."""
        if cfg["perception_range_m"] is not None:
            return tuple(cfg["perception_range_m"])
        from pipkit.metrics.functional.motion import resolve_protocol

        if not resolve_protocol(str(cfg["protocol"])).rules.has_perception_range:
            return None
        bev_range = getattr(self.model.bev_encoder, "bev_range_m", None)
        return tuple(float(v) for v in bev_range) if bev_range is not None else None

    def _param_groups(self) -> list[dict[str, Any]]:
        cfg = self.optim_cfg
        return optimizer_param_groups(
            self.named_parameters(), float(cfg["lr"]), float(cfg["weight_decay"]), flat_keys(cfg["lr_mult"] or {})
        )

    def _fused(self) -> bool:
        """Whether AdamW runs fused: ``optim.fused``, or where it is null, whether the kernel exists
        for every trainable parameter's device (CPU and CUDA)."""
        choice = self.optim_cfg["fused"]
        if choice is not None:
            return bool(choice)
        return all(p.device.type in ("cpu", "cuda") for p in self.parameters() if p.requires_grad)

    # ------------------------------------------------------------------ plumbing
    def transfer_batch_to_device(self, batch: Any, device: torch.device, dataloader_idx: int) -> Any:
        return batch.to(device) if isinstance(batch, Batch) else super().transfer_batch_to_device(
            batch, device, dataloader_idx
        )

    def forward(self, batch: Batch):
        return self.model(batch)

    # ------------------------------------------------------------------ steps
    def infer(self, batch: Batch) -> PIPOutput:
        """The model's outputs at inference: streamed from the previous frame's state where
        :attr:`streaming` is on, the model can stream and :class:`StreamMemory` holds the state the batch
        needs; else over the batch's window. Either way the batch's own state is stored for the next, and
        the camera views the encoder dropped are added up (tensors: read once, when the epoch ends)."""
        if not (self.streaming and self.model.can_stream):
            out = self.model(batch)
        else:
            stream = self.stream_memory.previous(batch.meta)
            out = self.model(batch, stream=stream)
            self.stream_memory.store(batch.meta, out.stream, streamed=stream is not None)
        if out.bev_dropped_views is not None and out.bev_visible_share is not None:
            dropped, share = out.bev_dropped_views.sum(), out.bev_visible_share.max()
            if self._inference_views is not None:
                dropped, share = dropped + self._inference_views[0], share.maximum(self._inference_views[1])
            self._inference_views = (dropped, share)
        return out

    def _warn_inference_views(self) -> None:
        """At the end of a test / predict epoch: :meth:`_warn_dropped_views` over the views it dropped."""
        if self._inference_views is not None:
            self._warn_dropped_views(*self._inference_views, inference=True)
        self._inference_views = None

    def _step(self, batch: Batch, stage: str, metrics=None) -> StepResult:
        """Losses and, when ``metrics`` is given, the batch's predictions (scored); val / test losses are
        logged here, training losses by :meth:`on_train_batch_end`. The test stage infers with
        :meth:`infer` (streaming where on)."""
        out = self.infer(batch) if stage == "test" else self.model(batch)
        losses = self.criterion(out, batch)
        preds = None
        if metrics is not None:
            preds = postprocess(out, batch.meta, **self.post_cfg)
            metrics.update(preds, batch)
        if stage != "test":
            # The test stage's ranks may run different numbers of steps (whole scenes each,
            # pipkit.data.sampling.SceneSampler): no per-step collective may run there.
            self._check_finite(losses)
        if stage != "train":
            logged = {f"{stage}/{k}": v.detach() for k, v in losses.items()}
            self.log_dict(logged, batch_size=len(batch), on_step=False, on_epoch=True, sync_dist=True)
            self.log(f"{stage}/loss", losses["loss/total"].detach(), batch_size=len(batch), prog_bar=True,
                     on_step=False, on_epoch=True, sync_dist=True)
        return StepResult(losses, preds, out)

    def training_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        """``{"loss": the total to step on, "losses": every term, detached (for the logging),
        "bev_dropped_views", "bev_visible_share": the model's (None, or tensors; see :meth:`on_train_batch_end`)}``."""
        step = self._step(batch, "train")
        return {"loss": step.losses["loss/total"], "losses": {k: v.detach() for k, v in step.losses.items()},
                "bev_dropped_views": step.output.bev_dropped_views, "bev_visible_share": step.output.bev_visible_share}

    def on_train_batch_end(self, outputs: Mapping[str, Any], batch: Batch, batch_idx: int) -> None:
        """Log the training losses: the keys and values Lightning's ``on_step=True, on_epoch=True`` gives
        (``<key>_step`` on the steps the loggers write, ``<key>_epoch`` = the batch-size-weighted
        epoch mean, and ``train/loss_step`` / ``train/loss_epoch``), at a fraction of its cost.

        Lightning's ``log`` costs about 0.5 ms a key whether or not the step is written
        (``bench/bench_logging.py``, a 2-core CPU): the demo's 22 keys every step were ~10 ms of a
        ~230 ms step.
        So only ``train/loss_step`` (the progress bar) goes through it every step; the other keys are
        summed here and handed to Lightning on the steps its loggers write (``trainer.log_every_n_steps``,
        the rule its own LearningRateMonitor reads) and at the epoch's end. Not synced over ranks.

        On those steps it also reads whether the BEV encoder's cross-attention dropped camera views (its
        ``max_visible_share`` below what the data needs; the forward itself never reads it on the host)
        and warns once (:class:`ViewCapWarning`), naming the option and the share the data needs.
        """
        losses, batch_size = outputs["losses"], len(batch)
        for key, value in losses.items():  # a plugin's loss may give a term on some batches only
            total, count = self._train_sums.get(key, (0.0, 0))
            self._train_sums[key] = (total + value * batch_size, count + batch_size)
        self.log("train/loss_step", losses["loss/total"], prog_bar=True, batch_size=batch_size,
                 on_step=True, on_epoch=False)
        if self._loggers_write_this_step():
            self.log_dict({f"{k}_step": v for k, v in losses.items()}, batch_size=batch_size,
                          on_step=True, on_epoch=False)
            self._warn_dropped_views(outputs.get("bev_dropped_views"), outputs.get("bev_visible_share"))

    def _warn_dropped_views(self, dropped: torch.Tensor | None, visible_share: torch.Tensor | None,
                            inference: bool = False) -> None:
        """Warn once where the BEV encoder dropped camera views (:func:`dropped_views_message`)."""
        if self._warned_dropped_views:
            return
        cap = float(getattr(self.model.bev_encoder, "max_visible_share", 1.0))
        message = dropped_views_message(dropped, visible_share, cap, inference)
        if message is not None:
            self._warned_dropped_views = True
            warnings.warn(message, ViewCapWarning, stacklevel=2)

    def _loggers_write_this_step(self) -> bool:
        """Whether Lightning writes step metrics to the loggers after this training step; True where a
        trainer without that rule runs the module."""
        connector = getattr(self.trainer, "_logger_connector", None)
        return bool(getattr(connector, "should_update_logs", True) or self.trainer.fast_dev_run)

    def on_train_epoch_start(self) -> None:
        self._train_sums.clear()

    def on_train_epoch_end(self) -> None:
        """Log this epoch's means as ``<key>_epoch`` (and ``train/loss_epoch``)."""
        means = {f"{k}_epoch": total / count for k, (total, count) in self._train_sums.items()}
        self._train_sums.clear()
        if means:
            means["train/loss_epoch"] = means["loss/total_epoch"]
            self.log_dict(means, on_step=False, on_epoch=True)

    def validation_step(self, batch: Batch, batch_idx: int) -> list[Predictions] | None:
        """Scores the batch; returns its predictions (for callbacks such as the validation pictures)."""
        return self._step(batch, "val", self.val_metrics).preds

    def test_step(self, batch: Batch, batch_idx: int) -> list[Predictions] | None:
        """Scores the batch; returns its predictions (for callbacks such as the devkit writer)."""
        return self._step(batch, "test", self.test_metrics).preds

    def on_test_epoch_start(self) -> None:
        self.stream_memory.clear()
        self._inference_views = None

    def on_predict_epoch_start(self) -> None:
        self.stream_memory.clear()
        self._inference_views = None

    def on_predict_epoch_end(self) -> None:
        self._warn_inference_views()

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val", self.val_metrics)

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test", self.test_metrics)
        self._warn_inference_views()

    def _log_metrics(self, stage: str, metrics) -> None:
        """Compute (synced over ranks by torchmetrics), log ``<stage>/<key>`` and reset."""
        if metrics is None:
            return
        values = metrics.compute()
        metrics.reset()
        if not self.trainer.sanity_checking:
            self.log_dict({f"{stage}/{k}": v for k, v in values.items()}, on_epoch=True, sync_dist=False)

    def predict_step(self, batch: Batch, batch_idx: int, dataloader_idx: int = 0) -> list[Predictions]:
        return postprocess(self.infer(batch), batch.meta, **self.post_cfg)

    def _check_finite(self, losses: Mapping[str, torch.Tensor]) -> None:
        check_finite_losses(losses, self.global_step, self._kept_checkpoint)

    def _kept_checkpoint(self) -> str:
        """Where the run's last checkpoint lies, for the error that stops training (nothing is written after it)."""
        callback = getattr(self._trainer, "checkpoint_callback", None) if self._trainer is not None else None
        path = getattr(callback, "last_model_path", "") or getattr(callback, "best_model_path", "")
        if path and os.path.isfile(path):
            return f"its last checkpoint {path} is kept"
        return "and no checkpoint had been written yet"

    # ------------------------------------------------------------------ optimizer
    def configure_gradient_clipping(self, optimizer: torch.optim.Optimizer, gradient_clip_val: float | None = None,
                                    gradient_clip_algorithm: str | None = None) -> None:
        """Clip as ``trainer.gradient_clip_val`` / ``gradient_clip_algorithm`` say, also for the fused AdamW
        under mixed precision (``16-mixed`` of ``trainer=gpu`` / ``ddp``, ``bf16-mixed`` of the demo on a
        CPU with bf16).

        A fused optimizer unscales fp16 gradients inside its step, so Lightning's mixed-precision plugin
        refuses to clip for it and stops at the first step. Here the gradients are unscaled first
        (``GradScaler.unscale_``; the scaler then hands the fused step no scale, and still skips the step on
        inf), then clipped on their true values; bf16 has no scaler and needs only the clip. Any other
        optimizer takes Lightning's own path.
        """
        if not gradient_clip_val or not getattr(optimizer, "_step_supports_amp_scaling", False):
            return super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)
        scaler = getattr(self.trainer.precision_plugin, "scaler", None)
        if scaler is not None:
            scaler.unscale_(optimizer)
        params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        if gradient_clip_algorithm == "value":
            torch.nn.utils.clip_grad_value_(params, float(gradient_clip_val))
        else:
            torch.nn.utils.clip_grad_norm_(params, float(gradient_clip_val))

    def configure_optimizers(self):
        cfg = self.optim_cfg
        optimizer = torch.optim.AdamW(self._param_groups(), lr=cfg["lr"], fused=self._fused())
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warmup = min(int(cfg["warmup_steps"]), max(1, total // 10))
        budget = cfg["time_budget_s"]
        schedule = warmup_cosine(total, warmup, float(cfg["min_lr_ratio"]), float(budget) if budget else None)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


def check_optim_options(cfg: Mapping[str, Any]) -> None:
    """The scalar ``optim`` options; a bad one is one ConfigError naming it (``optim.lr_mult`` is checked
    by :func:`optimizer_param_groups`)."""
    rules = (
        ("lr", lambda v: is_finite_number(v) and v > 0, "a positive number"),
        ("weight_decay", lambda v: is_finite_number(v) and v >= 0, "a number >= 0"),
        ("warmup_steps", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0, "an integer >= 0"),
        ("min_lr_ratio", lambda v: is_finite_number(v) and 0 <= v <= 1, "a number in [0, 1]"),
        ("time_budget_s", lambda v: v is None or (is_finite_number(v) and v > 0), "null or a positive number of seconds"),
        ("fused", lambda v: v is None or isinstance(v, bool), "null (auto), true or false"),
    )
    for key, ok, what in rules:
        if not ok(cfg[key]):
            raise ConfigError(f"optim.{key} must be {what}, got {cfg[key]!r}")


def flat_keys(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}, "c.d": 2}`` -> ``{"a.b": 1, "c.d": 2}``: nested YAML and dotted keys alike."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        flat.update(flat_keys(value, name + ".") if isinstance(value, Mapping) else {name: value})
    return flat


def optimizer_param_groups(
    named_parameters: Iterable[tuple[str, nn.Parameter]],
    lr: float,
    weight_decay: float,
    lr_mult: Mapping[str, float] | None = None,
) -> list[dict[str, Any]]:
    """AdamW parameter groups: weight decay on weights with >= 2 dims only (no decay on biases and
    norms), and each trainable parameter's lr = ``lr`` x the factor of the longest ``lr_mult`` key that is
    its name or a dotted prefix of it (1 without one).

    Raises:
        ConfigError: a factor that is not a positive number, or a key that names no trainable
            parameter (``optim.lr_mult.<key>``).
    """
    lr_mult = dict(lr_mult or {})
    for key, factor in lr_mult.items():
        if not (is_finite_number(factor) and factor > 0):
            raise ConfigError(f"optim.lr_mult.{key}: the factor must be a positive number, got {factor!r}")
    prefixes = sorted(lr_mult, key=len, reverse=True)
    used: set[str] = set()
    groups: dict[tuple[float, bool], list[nn.Parameter]] = {}
    for name, param in named_parameters:
        if not param.requires_grad:
            continue
        key = next((k for k in prefixes if name == k or name.startswith(k + ".")), None)
        if key is not None:
            used.add(key)
        decay = param.dim() > 1 and not name.endswith(".bias")
        groups.setdefault((float(lr_mult[key]) if key is not None else 1.0, decay), []).append(param)
    unused = [k for k in lr_mult if k not in used]
    if unused:
        raise ConfigError(
            f"optim.lr_mult.{unused[0]}: names no trainable parameter (keys are dotted parameter-name "
            "prefixes such as model.det_head.velocity)"
        )
    return [
        {"params": params, "lr": lr * factor, "weight_decay": weight_decay if decay else 0.0}
        for (factor, decay), params in groups.items()
    ]


def warmup_cosine(total_steps: int, warmup_steps: int, min_ratio: float, time_budget_s: float | None = None):
    """LR multiplier by step: linear warm-up to 1, then cosine down to ``min_ratio``.

    With ``time_budget_s`` the cosine's progress is the wall time since the first step after
    warm-up over the budget (or the step fraction, whichever is further along).
    """
    clock: dict[str, float] = {}

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        if time_budget_s:
            start = clock.setdefault("start", time.monotonic())
            progress = max(progress, (time.monotonic() - start) / time_budget_s)
        progress = min(1.0, progress)
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor
