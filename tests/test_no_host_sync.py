"""The model's forward makes no device-to-host synchronisation and has static shapes.

:class:`NoHostSync` is a ``TorchDispatchMode`` that fails on every op that reads a tensor's value
on the host (``aten._local_scalar_dense`` behind ``.item()``, ``int(t)``, ``float(t)``,
``bool(t)`` and ``if t:``; ``aten.equal``, ``aten.allclose``; the error-code check of
``torch.linalg.inv``) and on every op whose output shape depends on the data (ops tagged
``torch.Tag.dynamic_output_shape``: ``nonzero``, ``masked_select``, ``unique``, ``bincount``,
``repeat_interleave`` with tensor repeats; and indexing or index assignment with a boolean mask,
which run ``nonzero`` inside). ``F.one_hot`` reads its input's range on the host on CPU, so it
fails too (``labels[..., None] == torch.arange(n)`` is the static spelling). ``Tensor.cpu``,
``Tensor.numpy`` and ``Tensor.tolist`` dispatch no op for a CPU tensor, so the mode also replaces
those three methods while it is active. Each failure names the op and the innermost pipkit source
lines that called it, and is also recorded, so a broad ``except`` in the model cannot hide it.

The forwards run on CPU, where none of these ops would stall anything; the point is that the same
code on a GPU never waits for the device (the rule would otherwise rot, one ``.item()`` at a time).
Post-processing (:mod:`pipkit.models.postprocess`) and the losses may synchronise and are not run.
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import collate_samples
from test_pip import T_H, H, W, sample

pytestmark = pytest.mark.usefixtures("one_thread")

aten = torch.ops.aten

HOST_READS = {aten.equal.default, aten.allclose.default, aten._linalg_check_errors.default}
"""Ops without the ``data_dependent_output`` tag that still return (or check) a value on the host."""

MASK_INDEXING = {aten.index.Tensor, aten.index_put.default, aten.index_put_.default, aten._index_put_impl_.default}
"""Indexing ops that run ``nonzero`` (a data-dependent shape) when an index is a boolean mask."""

SRC = str(Path(__file__).resolve().parents[1] / "src" / "pipkit")


class HostSyncError(AssertionError):
    """An op that would make the host wait for the device, or a data-dependent shape, in a forward."""


def _has_mask_index(args: tuple[Any, ...]) -> bool:
    indices = args[1] if len(args) > 1 else ()
    return any(isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in indices)


def sync_reason(func: torch._ops.OpOverload, args: tuple[Any, ...]) -> str | None:
    """Why ``func`` called with these arguments syncs or has a data-dependent shape, or None."""
    if torch.Tag.data_dependent_output in func.tags or func in HOST_READS:
        return "reads a tensor value on the host (a device-to-host sync)"
    if func in MASK_INDEXING:
        return "indexes with a boolean mask (nonzero inside: a data-dependent shape and a sync)" if _has_mask_index(
            args) else None
    if torch.Tag.dynamic_output_shape in func.tags:
        return "has a data-dependent output shape"
    return None


def caller_hint(limit: int = 4) -> str:
    """The innermost ``limit`` frames of pipkit's own source on the current stack, innermost last."""
    frames = [f for f in traceback.extract_stack() if f.filename.startswith(SRC)][-limit:]
    return "\n".join(f"  {Path(f.filename).relative_to(SRC)}:{f.lineno} in {f.name}: {f.line}" for f in frames) or (
        "  (no pipkit frame on the stack)")


class NoHostSync(TorchDispatchMode):
    """Raise :class:`HostSyncError` on every host sync or data-dependent shape (see the module doc),
    and keep its message in :attr:`offences`."""

    def __init__(self) -> None:
        super().__init__()
        self.offences: list[str] = []

    def offend(self, message: str) -> HostSyncError:
        self.offences.append(message)
        return HostSyncError(message)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204 (torch's protocol)
        reason = sync_reason(func, args)
        if reason is not None:
            raise self.offend(f"{func} {reason}, called from\n{caller_hint()}")
        return func(*args, **(kwargs or {}))


def _refuse(mode: NoHostSync, name: str) -> Callable[..., Any]:
    def method(self: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        raise mode.offend(f"Tensor.{name}() copies to the host, called from\n{caller_hint()}")

    return method


@contextmanager
def no_host_sync(monkeypatch: pytest.MonkeyPatch) -> Iterator[NoHostSync]:
    """:class:`NoHostSync` plus ``Tensor.cpu / numpy / tolist`` refused, for the ``with`` block."""
    mode = NoHostSync()
    with monkeypatch.context() as patch:
        for name in ("cpu", "numpy", "tolist"):
            patch.setattr(torch.Tensor, name, _refuse(mode, name))
        with mode:
            yield mode


# ------------------------------------------------------------------------------ the mode itself
@pytest.mark.parametrize(
    ("offence", "message"),
    [
        (lambda x: x.sum().item(), "_local_scalar_dense"),
        (lambda x: int(x.argmax()), "_local_scalar_dense"),
        (lambda x: 1 if (x > 0).any() else 0, "_local_scalar_dense"),
        (lambda x: x[x > 0], "boolean mask"),
        (lambda x: x.masked_fill(x > 0, 0.0).nonzero(), "nonzero"),
        (lambda x: torch.unique(x), "unique"),
        (lambda x: torch.linalg.inv(x.view(2, 2) + 3 * torch.eye(2)), "_linalg_check_errors"),
        (lambda x: x.tolist(), "Tensor.tolist"),
        (lambda x: x.cpu(), "Tensor.cpu"),
    ],
)
def test_the_mode_catches_each_kind_of_sync(
    offence: Callable[[torch.Tensor], Any], message: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A deliberate ``.item()``, ``int(t)``, ``if t:``, boolean-mask index, ``nonzero``, ``unique``,
    checked ``linalg.inv``, ``.tolist()`` and ``.cpu()`` each fail under the mode, naming the op (so a
    forward that passes is not passing vacuously)."""
    x = torch.randn(4)
    with no_host_sync(monkeypatch) as mode:
        try:
            offence(x)
        except Exception:  # noqa: BLE001 (a model's broad except: the offence is recorded all the same)
            pass
    assert len(mode.offences) == 1 and message in mode.offences[0], mode.offences


def test_the_mode_lets_static_code_through(monkeypatch: pytest.MonkeyPatch) -> None:
    """Integer-index gathers, ``masked_fill``, ``torch.where`` with three arguments and sort / topk
    pass: the mode refuses only what syncs."""
    x = torch.randn(3, 5)
    with no_host_sync(monkeypatch):
        idx = x.topk(2, dim=-1).indices
        y = x.gather(1, idx) + x[torch.arange(3)[:, None], idx]
        z = torch.where(x > 0, x, torch.zeros_like(x)).masked_fill(x < -1, 1.0).sort(-1).values
    assert y.shape == (3, 2) and z.shape == (3, 5)


# ------------------------------------------------------------------------------ the model's forward
DEMO = ["experiment=demo", f"data.image_size=[{H},{W}]"]
"""The demo model at its own sizes (BEV 32 x 32, 60 agent queries, 2 frames), on smaller images."""
PAPER = [
    "experiment=paper_r50", f"data.image_size=[{H},{W}]", f"data.num_history_frames={T_H}",
    "model.backbone.pretrained=null", "model.backbone.frozen_stages=-1", "model.backbone.norm_eval=false",
    "model.bev_encoder.bev_shape=[20,20]", "model.bev_encoder.num_layers=2", "model.num_agent_queries=20",
    "model.det_head.num_layers=2", "model.map_head.num_instances=10", "model.map_head.num_layers=2",
]
"""The paper model (ResNet-50 from scratch, BEVFormer, DETR and MapTR heads, regression decoder), reduced:
2 frames of small images, a 20 x 20 BEV, 2 encoder and decoder layers, few queries."""
VARIANTS = {
    "demo": DEMO,
    "paper_r50": PAPER,
    # the other registered parts and switches, on the demo: each names what the two above do not run
    "lss_depth_learned_aux_goal": DEMO + ["model/bev_encoder=lss", "model.bev_encoder.depth_supervision=true",
                                          "model/det_head=detr", "model.det_head.queries.num_aux_queries=10",
                                          "model/traj_decoder=goal", "model/map_filter=topk_nearest"],
    "ipm_dense_velocity_heatmap_aux": DEMO + ["model/bev_encoder=ipm", "model/det_head=detr_velocity",
                                              "model.det_head.velocity.correlation_radius=2",
                                              "model.det_head.queries.num_aux_queries=10",
                                              "model/traj_decoder=heatmap", "model/map_filter=score"],
    "decoupled_map_gt_cost_volume_no_pe": DEMO + ["model/map_head=maptr_decoupled", "model.map_source=gt",
                                                  "model/det_head=detr_cost_volume", "model/traj_decoder=regression",
                                                  "model/map_filter=distance", "model.interaction_pe=false"],
    "instance_map_plain_interactor": DEMO + ["model/map_head=instance", "model/map_filter=none",
                                             "model/bev_encoder=bevformer", "model.agent_wise_normalization=false"],
}


@pytest.mark.parametrize("name", list(VARIANTS))
def test_the_forward_makes_no_host_sync(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole forward (backbone, BEV encoder, det and map heads, interactor, trajectory decoder) of
    each configuration, in train mode with gradients and in eval mode without, runs under
    :func:`no_host_sync` and gives finite trajectories; a bevformer encoder at its default cap drops no
    camera view."""
    torch.manual_seed(0)
    model = build_module(compose("train", VARIANTS[name])).model
    batch = collate_samples([sample(0), sample(1)])
    for train in (True, False):
        model.train(train)
        with torch.set_grad_enabled(train), no_host_sync(monkeypatch) as mode:
            out = model(batch)
        assert not mode.offences, "\n".join(mode.offences)
        assert torch.isfinite(out.traj).all(), f"train={train}"
        if out.bev_dropped_views is not None:  # bevformer's default cap fits the rig
            assert out.bev_dropped_views.tolist() == [0, 0], out.bev_visible_share


# ------------------------------------------------------------------------------ the cap's warning
def test_training_warns_once_where_the_cross_attention_cap_drops_views(tmp_path) -> None:
    """Two training steps, logged at every step, of the tiny demo model with a cap (max_visible_share
    0.1) below the quarter of the cells the rig's rear camera sees: one ViewCapWarning, naming the option
    and the share the data needs (the forward's bev_visible_share); the forward's count of the dropped
    views is a tensor."""
    import lightning as L
    from torch.utils.data import DataLoader

    from pipkit.training.module import ViewCapWarning
    from test_pip import TINY, _Samples

    torch.manual_seed(0)
    module = build_module(compose("train", TINY + ["model.bev_encoder.max_visible_share=0.1"]))
    out = module.model(collate_samples([sample(0)]))
    assert out.bev_dropped_views.shape == (1,) and int(out.bev_dropped_views) > 0
    loader = DataLoader(_Samples([sample(1), sample(2)]), batch_size=1, collate_fn=collate_samples)
    trainer = L.Trainer(max_steps=2, logger=False, log_every_n_steps=1, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path,
                        accelerator="cpu")
    with pytest.warns(ViewCapWarning) as record:
        trainer.fit(module, train_dataloaders=loader)
    caps = [str(w.message) for w in record if issubclass(w.category, ViewCapWarning)]
    assert len(caps) == 1, caps
    need = float(out.bev_visible_share.max())  # the rig's rear camera: about a quarter of the cells
    assert 0.24 < need < 0.3 and "model.bev_encoder.max_visible_share=0.1 " in caps[0]
    assert f"({need:.3f})" in caps[0] and f"at least {math.ceil(need * 100) / 100:g} " in caps[0]


@pytest.mark.parametrize("streaming", [True, False], ids=["streaming", "recompute"])
def test_inference_warns_once_at_the_end_of_a_predict_epoch(tmp_path, streaming: bool) -> None:
    """A predict epoch of the tiny demo model with the cap below what the rig needs: the dropped views are
    added up without a host sync in the steps and warned once when the epoch ends, naming the checkpoint's
    cap as the thing to train with (eval and predict run the model as saved); a cap that fits warns nothing."""
    import warnings

    import lightning as L
    from torch.utils.data import DataLoader

    from pipkit.training.module import ViewCapWarning
    from test_pip import TINY, _Samples

    def predict(share: float) -> list[str]:
        torch.manual_seed(0)
        module = build_module(compose("train", TINY + [f"model.bev_encoder.max_visible_share={share}"]))
        module.streaming = streaming
        loader = DataLoader(_Samples([sample(1), sample(2)]), batch_size=1, collate_fn=collate_samples)
        trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                            enable_model_summary=False, default_root_dir=tmp_path, accelerator="cpu")
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            trainer.predict(module, dataloaders=loader)
        return [str(w.message) for w in record if issubclass(w.category, ViewCapWarning)]

    caps = predict(0.1)
    assert len(caps) == 1 and "dropped in this split" in caps[0], caps
    assert "the checkpoint was trained with it; train with at least 0." in caps[0]
    assert predict(0.28) == []
