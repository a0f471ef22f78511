"""Live tensor memory of a run, by stage and by kind, from the operators themselves.

:class:`MemoryTracker` is a ``TorchDispatchMode``: every operator's outputs pass through it, and
a storage it has not seen before is an allocation of ``storage.nbytes()`` bytes (a view shares its
base's storage, so it is counted once); a ``weakref.finalize`` on the storage frees those bytes
when the last tensor or autograd node holding it dies. That is the tensors' own accounting, not
an allocator's: no caching-allocator rounding (CUDA rounds blocks up to 512 B and keeps freed
blocks), no CUDA context, no cuDNN / cuBLAS workspaces. It counts what a caching allocator's
``memory_allocated()`` would count, to within that rounding.

Because nothing in it reads tensor data, it runs unchanged under ``FakeTensorMode``: a model
built with fake parameters (:func:`fake_copy`) runs a step of any size with no memory behind
the tensors, and the tracker reports the bytes the same step would hold for real (the test
suite checks the two agree exactly on a small model). Data-dependent operators (``.item()``, a
boolean mask's ``nonzero``) have no value under that mode: with ``real_without_fake_inputs``
those computed from real inputs alone run for real; for the rest (the Hungarian matching of
predictions) the caller supplies stand-ins of the right shapes (``bench/bench_memory.py`` does).

Bytes are attributed to stages: :meth:`MemoryTracker.stage` is a context manager, and
:meth:`MemoryTracker.stage_modules` names a stage after each module through forward hooks (the
backward of a module runs in whatever stage the caller set, usually ``backward``). And to kinds:
storages tagged ``param``, ``grad`` (:meth:`MemoryTracker.track_grads` tags each gradient as
autograd accumulates it) or ``optimizer`` (:meth:`MemoryTracker.tag`); everything else is
``activation`` (saved tensors, temporaries, outputs), whose own peak the report gives.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field

import torch
from torch import nn
from torch._subclasses.fake_tensor import FakeTensor, unset_fake_temporarily
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves, tree_map

KINDS = ("param", "grad", "optimizer", "activation")


@dataclass(frozen=True)
class StageMemory:
    """One stage's figures, bytes.

    Attributes:
        stage: its name.
        live_end_bytes: every live storage when the stage last ended.
        peak_bytes: the most live bytes (all kinds) while it ran.
        activation_peak_bytes: the most ``activation`` bytes while it ran.
        allocated_bytes: what it allocated in all (freed or not). With real tensors this includes
            the temporaries a CPU kernel makes through other operators (an ``index_select``
            backward's ``new_zeros``), which a fake (meta) kernel does not make; the live and peak
            figures are the same both ways.
    """

    stage: str
    live_end_bytes: int
    peak_bytes: int
    activation_peak_bytes: int
    allocated_bytes: int


@dataclass(frozen=True)
class MemoryReport:
    """A tracker's summary, bytes.

    Attributes:
        stages: per stage, in the order the stages first ran.
        peak_bytes: the most live bytes over the whole run.
        peak_stage: the stage that was running at that peak.
        activation_peak_bytes: the most ``activation`` bytes over the run.
        live_bytes: by kind, live at the end.
    """

    stages: tuple[StageMemory, ...]
    peak_bytes: int
    peak_stage: str
    activation_peak_bytes: int
    live_bytes: Mapping[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {
            "peak_bytes": self.peak_bytes, "peak_stage": self.peak_stage,
            "activation_peak_bytes": self.activation_peak_bytes, "live_bytes": dict(self.live_bytes),
            "stages": [s.__dict__ for s in self.stages],
        }


class _StageStats:
    __slots__ = ("activation_peak", "allocated", "live_end", "peak")

    def __init__(self) -> None:
        self.live_end = self.peak = self.activation_peak = self.allocated = 0


def _storage(t: torch.Tensor) -> torch.UntypedStorage | None:
    try:
        return t.untyped_storage()
    except (NotImplementedError, RuntimeError):  # a tensor subclass without a storage (sparse, nested)
        return None


class MemoryTracker(TorchDispatchMode):
    """Counts the live bytes of tensor storages; see the module docstring.

    Usage::

        tracker = MemoryTracker()
        tracker.track(model.parameters(), "param")
        with tracker, tracker.stage_modules({"backbone": model.backbone}):
            loss = model(x).sum()
            with tracker.stage("backward"):
                loss.backward()
        print(tracker.report())

    Tensors that existed before the tracker started count only once :meth:`track` registers them.

    Args:
        real_without_fake_inputs: under a ``FakeTensorMode``, run an operator whose tensor inputs
            are all real (or that has none: a factory) for real, so that what is computed from
            real data alone (the GT's masks and counts, the camera geometry) keeps its values and
            a data-dependent step on it (``.item()``, a boolean index) works; its bytes count as
            any other's. Off: every operator goes to the mode below.
    """

    def __init__(self, real_without_fake_inputs: bool = False) -> None:
        super().__init__()
        self.real_without_fake_inputs = bool(real_without_fake_inputs)
        self._bytes: dict[int, int] = {}  # id of a live storage -> its bytes
        self._kind: dict[int, str] = {}
        self._live = dict.fromkeys(KINDS, 0)
        self.live_bytes = 0
        self.peak_bytes = 0
        self.peak_stage = ""
        self.activation_peak_bytes = 0
        self._stages: dict[str, _StageStats] = {}
        self._stack: list[str] = []
        self._enter_stage("other")

    # ------------------------------------------------------------------ accounting
    def _add(self, storage: torch.UntypedStorage, kind: str) -> None:
        key = id(storage)
        if key in self._bytes:
            return
        nbytes = int(storage.nbytes())
        self._bytes[key], self._kind[key] = nbytes, kind
        weakref.finalize(storage, self._free, key)
        self._live[kind] += nbytes
        self.live_bytes += nbytes
        self._current.allocated += nbytes
        self._update_peaks()

    def _free(self, key: int) -> None:
        nbytes = self._bytes.pop(key, None)
        if nbytes is None:
            return
        self._live[self._kind.pop(key)] -= nbytes
        self.live_bytes -= nbytes

    def _update_peaks(self) -> None:
        if self.live_bytes > self.peak_bytes:
            self.peak_bytes, self.peak_stage = self.live_bytes, self._stack[-1]
        act = self._live["activation"]
        self.activation_peak_bytes = max(self.activation_peak_bytes, act)
        for name in set(self._stack):  # an outer stage's peak includes its inner stages'
            stats = self._stages[name]
            stats.peak = max(stats.peak, self.live_bytes)
            stats.activation_peak = max(stats.activation_peak, act)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if self.real_without_fake_inputs and not any(
            isinstance(t, FakeTensor) for t in tree_leaves((args, kwargs))
        ):
            with unset_fake_temporarily():
                out = func(*args, **kwargs)
        else:
            out = func(*args, **kwargs)
        for t in tree_leaves(out):
            if isinstance(t, torch.Tensor):
                storage = _storage(t)
                if storage is not None:
                    self._add(storage, "activation")
        return out

    def track(self, tensors: Iterable[torch.Tensor], kind: str) -> None:
        """Count ``tensors`` (made before the tracker, or to be re-labelled) as ``kind`` (one of
        :data:`KINDS`)."""
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        for t in tensors:
            storage = _storage(t)
            if storage is None:
                continue
            key = id(storage)
            if key in self._bytes:
                old = self._kind[key]
                self._live[old] -= self._bytes[key]
                self._live[kind] += self._bytes[key]
                self._kind[key] = kind
            else:
                self._add(storage, kind)
        self._update_peaks()

    tag = track

    def track_grads(self, params: Iterable[nn.Parameter]) -> list:
        """Tag each parameter's gradient ``grad`` as autograd accumulates it; returns the hook handles."""
        return [p.register_post_accumulate_grad_hook(lambda p: self.track([p.grad], "grad"))
                for p in params if p.requires_grad]

    def reset_peaks(self) -> None:
        """Start the peaks and the stage figures afresh from what is live now (after a warm-up step)."""
        self.peak_bytes, self.peak_stage = self.live_bytes, self._stack[-1]
        self.activation_peak_bytes = self._live["activation"]
        self._stages = {name: _StageStats() for name in self._stack}
        self._update_peaks()

    def bytes_of(self, kind: str) -> int:
        """Live bytes of ``kind`` now."""
        return self._live[kind]

    # ------------------------------------------------------------------ stages
    @property
    def _current(self) -> _StageStats:
        return self._stages[self._stack[-1]]

    def _enter_stage(self, name: str) -> None:
        self._stack.append(name)
        stats = self._stages.setdefault(name, _StageStats())
        stats.peak = max(stats.peak, self.live_bytes)
        stats.activation_peak = max(stats.activation_peak, self._live["activation"])

    def _exit_stage(self) -> None:
        self._current.live_end = self.live_bytes
        self._stack.pop()

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Attribute what happens inside to stage ``name``. Stages nest: allocations count to the
        innermost, peaks to every stage open at the time."""
        self._enter_stage(name)
        try:
            yield
        finally:
            self._exit_stage()

    @contextlib.contextmanager
    def stage_modules(self, modules: Mapping[str, nn.Module | None]) -> Iterator[None]:
        """Name a stage after each module: its forward runs in that stage (forward hooks)."""
        handles = []
        for name, module in modules.items():
            if module is None:
                continue
            handles.append(module.register_forward_pre_hook(lambda *_, n=name: self._enter_stage(n)))
            handles.append(module.register_forward_hook(lambda *_: self._exit_stage(), always_call=True))
        try:
            yield
        finally:
            for h in handles:
                h.remove()

    def report(self) -> MemoryReport:
        """The figures so far (the ``other`` stage holds what ran outside any named stage)."""
        self._stages[self._stack[0]].live_end = self.live_bytes
        stages = tuple(
            StageMemory(name, s.live_end, s.peak, s.activation_peak, s.allocated)
            for name, s in self._stages.items() if s.allocated or name != "other"
        )
        return MemoryReport(stages, self.peak_bytes, self.peak_stage, self.activation_peak_bytes, dict(self._live))


# CUDA's autocast lists (ATen/autocast_mode.h: AT_FORALL_FP32, AT_FORALL_FP32_SET_OPT_DTYPE,
# AT_FORALL_PROMOTE and the lower-precision ops the CPU list lacks), registered for the CPU while
# cuda_autocast_policy is on: CPU autocast casts grid_sampler to fp32 and leaves the norms, softmax,
# exp / log / pow, the reductions and the losses in fp16, CUDA the other way round.
_CUDA_FP32_OPS = (
    "acos", "asin", "cosh", "erfinv", "exp", "expm1", "log", "log10", "log2", "log1p", "reciprocal", "rsqrt",
    "sinh", "tan", "pow.Tensor_Scalar", "pow.Tensor_Tensor", "pow.Scalar", "softplus", "layer_norm",
    "native_layer_norm", "rms_norm", "group_norm", "frobenius_norm.dim", "nuclear_norm", "nuclear_norm.dim",
    "cosine_similarity", "poisson_nll_loss", "cosine_embedding_loss", "nll_loss", "nll_loss2d",
    "hinge_embedding_loss", "kl_div", "l1_loss", "smooth_l1_loss", "huber_loss", "mse_loss", "margin_ranking_loss",
    "multilabel_margin_loss", "soft_margin_loss", "triplet_margin_loss", "multi_margin_loss",
    "binary_cross_entropy_with_logits", "dist", "pdist", "cdist", "renorm", "logsumexp", "upsample_nearest1d",
    "upsample_nearest2d", "upsample_nearest3d", "upsample_linear1d", "upsample_bilinear2d", "upsample_trilinear3d",
    "upsample_bicubic2d",
)
_CUDA_FP32_DTYPE_OPS = (  # fp32 through their dtype argument, as CUDA's set_opt_dtype: no fp32 copy of the input
    "prod", "prod.dim_int", "softmax.int", "log_softmax.int", "cumprod", "cumsum", "linalg_vector_norm",
    "linalg_matrix_norm", "sum", "sum.dim_IntList",
)
_CUDA_PROMOTE_OPS = ("addcdiv", "addcmul", "atan2", "bilinear", "cross", "dot", "vdot", "grid_sampler", "index_put",
                     "tensordot", "scatter_add")
_CUDA_LOWER_OPS = ("_convolution", "convolution", "addmv", "addr", "einsum", "mv", "chain_matmul", "linalg_multi_dot")


def _autocast_kernel(op, policy: str):
    dtype_index = next((i for i, a in enumerate(op._schema.arguments) if a.name == "dtype"), None)

    def kernel(*args, **kwargs):
        tensors = [t for t in tree_leaves((args, kwargs)) if isinstance(t, torch.Tensor) and t.is_floating_point()]
        if policy == "fp32_dtype":
            given = "dtype" in kwargs or (dtype_index is not None and len(args) > dtype_index)
            if not given and tensors and tensors[0].dtype != torch.float32:
                kwargs = {**kwargs, "dtype": torch.float32}
            target = None
        elif policy == "fp32":
            target = torch.float32
        elif policy == "lower":
            target = torch.get_autocast_dtype("cpu")
        else:  # promote: the widest floating input
            target = max((t.dtype for t in tensors), key=lambda d: torch.finfo(d).bits, default=None)

        def cast(t):
            if isinstance(t, torch.Tensor) and t.is_floating_point() and target is not None and t.dtype != target:
                return t.to(target)
            return t

        args, kwargs = tree_map(cast, (args, kwargs))
        with torch._C._ExcludeDispatchKeyGuard(torch._C.DispatchKeySet(torch._C.DispatchKey.AutocastCPU)):
            return op(*args, **kwargs)

    return kernel


@contextlib.contextmanager
def cuda_autocast_policy(enabled: bool = True) -> Iterator[None]:
    """Inside, CPU autocast casts as CUDA autocast does for the ops that matter here (CUDA's fp32,
    promote and lower-precision lists where the CPU lists differ), so that an fp16 autocast step on
    the CPU (under fake tensors) holds the tensors of the dtypes a GPU step would. The casts CUDA's
    weight cache would keep are made per call here (those ops take no parameters in PIP)."""
    if not enabled:
        yield
        return
    import warnings

    lib = torch.library.Library("aten", "IMPL")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "overriding a previously registered kernel"
            for names, policy in ((_CUDA_FP32_OPS, "fp32"), (_CUDA_FP32_DTYPE_OPS, "fp32_dtype"),
                                  (_CUDA_PROMOTE_OPS, "promote"), (_CUDA_LOWER_OPS, "lower")):
                for name in names:
                    packet, _, overload = name.partition(".")
                    op = getattr(getattr(torch.ops.aten, packet), overload or "default")
                    lib.impl(name, _autocast_kernel(op, policy), "AutocastCPU")
        yield
    finally:
        lib._destroy()


def fake_copy(module: nn.Module, mode) -> nn.Module:
    """``module`` with every parameter and buffer replaced, in place, by a fake tensor of ``mode``
    (a ``FakeTensorMode``) of the same shape, dtype and ``requires_grad``; returns it."""
    with torch.no_grad():
        for sub in module.modules():
            for name, p in list(sub._parameters.items()):
                if p is not None:
                    sub._parameters[name] = nn.Parameter(mode.from_tensor(p), requires_grad=p.requires_grad)
            for name, b in list(sub._buffers.items()):
                if b is not None:
                    sub._buffers[name] = mode.from_tensor(b)
    return module


__all__ = ["KINDS", "MemoryReport", "MemoryTracker", "StageMemory", "cuda_autocast_policy", "fake_copy"]
