"""Shared pieces of the ranking metrics (map AP, detection AP): input checks and score histograms.

Both APs rank every prediction of a class across the whole dataset by score. To let that ranking
cross DDP ranks with a fixed-size, sum-reduced state, a ``Metric`` keeps, per class, a histogram
of prediction scores over ``num_bins`` equal bins of [0, 1] (``pred_hist (C, B)``) and, per
threshold, the histogram of the true positives among them (``tp_hist (T, C, B)``).
:func:`curve_from_histogram` turns those into the cumulative TP / FP counts of the ranked list,
with one point per non-empty bin, highest scores first. That is the exact curve of the
score-sorted list, except that predictions sharing a bin are treated as tied: only the curve
point at the end of each bin exists. The exact (sort-based) functional versions rank the
individual records instead (:func:`curve_from_records`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from pipkit.errors import DataError
from pipkit.validation import check_choice

ABSENT_CLASS_MODES: tuple[str, ...] = ("zero", "skip")
"""What a class without any GT gets: ``"zero"``, AP 0 counted in the means (MapTR's reported
mAP, the nuScenes devkit); ``"skip"``, AP NaN and left out of the means."""

SCORE_ATOL = 1e-6
"""Scores within this of [0, 1] are clipped into it; further outside is a :class:`DataError`."""


def to_numpy(value: Any, dtype: type, where: str) -> np.ndarray:
    """A tensor / array / nested list as a numpy array of ``dtype``; a DataError naming ``where``."""
    if isinstance(value, torch.Tensor):
        value = value.detach()
        if value.dtype in (torch.bfloat16, torch.float16):
            value = value.float()
        value = value.cpu().numpy()
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: cannot be read as a {np.dtype(dtype).name} array ({exc})") from None


def get_key(sample: Any, key: str, where: str) -> Any:
    """``sample[key]``; a DataError if ``sample`` is not a mapping or lacks ``key``."""
    if not isinstance(sample, Mapping):
        raise DataError(f"{where}: expected a dict, got {type(sample).__name__}")
    if key not in sample:
        raise DataError(f'{where}: missing key "{key}"')
    return sample[key]


def vector_field(sample: Mapping[str, Any], key: str, where: str, dtype: type, length: int | None) -> np.ndarray:
    """``sample[key]`` as a 1-D array of ``dtype`` (and ``length`` if given)."""
    loc = f'{where}["{key}"]'
    arr = to_numpy(get_key(sample, key, where), dtype, loc)
    if arr.size == 0:
        arr = arr.reshape(0)
    if arr.ndim != 1 or (length is not None and arr.shape[0] != length):
        want = "(N,)" if length is None else f"({length},)"
        raise DataError(f"{loc}: expected shape {want}, got {tuple(arr.shape)}")
    return arr


def check_labels(labels: np.ndarray, num_classes: int, where: str) -> np.ndarray:
    """``labels`` as int64, each in ``[0, num_classes)``; a DataError otherwise."""
    if labels.size and (np.any(labels != np.round(labels)) or labels.min() < 0 or labels.max() >= num_classes):
        raise DataError(f"{where}: labels must be integers in [0, {num_classes}), got {labels.min()}..{labels.max()}")
    return labels.astype(np.int64)


def check_scores(scores: np.ndarray, where: str) -> np.ndarray:
    """``scores`` (N,) in [0, 1] (clipped within :data:`SCORE_ATOL`); a DataError otherwise."""
    if scores.size and (
        not np.all(np.isfinite(scores)) or scores.min() < -SCORE_ATOL or scores.max() > 1.0 + SCORE_ATOL
    ):
        raise DataError(f"{where}: scores must be finite and in [0, 1] (probabilities, not logits)")
    return np.clip(scores, 0.0, 1.0)


def check_finite(arr: np.ndarray, where: str) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{where}: contains NaN or infinite coordinates")
    return arr


def as_batch(preds: Any, targets: Any, name: str) -> tuple[Sequence[Any], Sequence[Any]]:
    """``preds`` / ``targets`` as equally long sequences of per-sample dicts (a single dict: one sample)."""
    if isinstance(preds, Mapping):
        preds = [preds]
    if isinstance(targets, Mapping):
        targets = [targets]
    if not isinstance(preds, Sequence) or not isinstance(targets, Sequence):
        raise DataError(f"{name}: preds and targets must be lists of per-sample dicts")
    if len(preds) != len(targets):
        raise DataError(f"{name}: {len(preds)} preds but {len(targets)} targets")
    return preds, targets


def score_bins(scores: np.ndarray, num_bins: int) -> np.ndarray:
    """The histogram bin of each score in [0, 1]: ``floor(score * B)``, 1.0 in the top bin. (N,) int64."""
    return np.minimum((scores * num_bins).astype(np.int64), num_bins - 1)


def histogram_update(
    labels: np.ndarray, scores: np.ndarray, tp: np.ndarray, num_classes: int, num_bins: int
) -> tuple[np.ndarray, np.ndarray]:
    """Bin a set of prediction records.

    Args:
        labels: ``(N,)`` int class of each prediction.
        scores: ``(N,)`` score in [0, 1].
        tp: ``(T, N)`` bool, true positive at each threshold.

    Returns:
        ``pred_hist (C, B)`` and ``tp_hist (T, C, B)`` int64 counts.
    """
    flat = labels * num_bins + score_bins(scores, num_bins)
    size = num_classes * num_bins
    pred_hist = np.bincount(flat, minlength=size).reshape(num_classes, num_bins)
    tp_hist = np.stack([np.bincount(flat, weights=row, minlength=size) for row in tp.astype(np.float64)])
    return pred_hist, np.rint(tp_hist).astype(np.int64).reshape(len(tp), num_classes, num_bins)


def curve_from_histogram(tp_hist: np.ndarray, pred_hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative TP and FP counts of the ranked list, from one class's histograms.

    Args:
        tp_hist: ``(T, B)`` TP count per score bin at each threshold.
        pred_hist: ``(B,)`` prediction count per score bin.

    Returns:
        ``tp_cum, fp_cum`` ``(T, K)`` float64, one column per non-empty bin, highest bin first.
    """
    keep = pred_hist[::-1] > 0
    tp = tp_hist[:, ::-1][:, keep].astype(np.float64)
    fp = pred_hist[::-1][keep].astype(np.float64)[None, :] - tp
    return np.cumsum(tp, axis=1), np.cumsum(fp, axis=1)


def curve_from_records(tp: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative TP and FP counts of the records ``tp (T, N)`` bool ranked by ``order (N,)``. (T, N) each."""
    ranked = tp[:, order].astype(np.float64)
    return np.cumsum(ranked, axis=1), np.cumsum(1.0 - ranked, axis=1)


def check_absent_mode(mode: str) -> str:
    return check_choice("absent_classes", mode, ABSENT_CLASS_MODES)


def mark_absent(ap: np.ndarray, num_gt: np.ndarray, mode: str) -> np.ndarray:
    """``ap (T, C)`` with the columns of classes without GT set to NaN under ``mode == "skip"``."""
    if check_absent_mode(mode) == "skip":
        ap = ap.copy()
        ap[:, np.asarray(num_gt) == 0] = np.nan
    return ap


def nan_mean(values: np.ndarray) -> float:
    """The mean of the non-NaN entries; NaN if there are none."""
    kept = np.asarray(values, dtype=np.float64)
    kept = kept[~np.isnan(kept)]
    return float(kept.mean()) if kept.size else math.nan


def add_counts(state: torch.Tensor, counts: np.ndarray) -> None:
    """``state += counts`` in place, touching only the non-zero entries (a batch fills few bins, and a
    dense add of a large state would wake torch's thread pool for nothing)."""
    nz = np.nonzero(counts)
    if nz[0].size:
        index = tuple(torch.from_numpy(ix).to(state.device) for ix in nz)
        state.index_put_(index, torch.from_numpy(counts[nz]).to(state.device, state.dtype), accumulate=True)
