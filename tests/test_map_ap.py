"""MapAP / map_ap: MapTR's chamfer-distance map AP. Hand-computed cases, a brute-force reference
(shapely resampling, every pair buffered, loops), histogram vs exact, bad input, pickling and a
real 2-process gloo DDP run."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.distance import cdist
from shapely.geometry import LineString

from helpers.ddp import metric_on_two_ranks
from pipkit.errors import DataError
from pipkit.metrics.functional.map_ap import map_ap, pair_chamfer, resample_polylines
from pipkit.metrics.map_ap import MapAP

THRESHOLDS = (0.5, 1.0, 1.5)
NAMES = ("divider", "ped_crossing", "boundary")


def hline(y: float, x0: float = 0.0, x1: float = 10.0, n: int = 11) -> np.ndarray:
    """A straight polyline along x at height y, ``(n, 2)``."""
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1)


RING = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 10.0], [0.0, 10.0], [0.0, 0.0]])  # closed ped crossing


def P(lines: list, scores: list, labels: list) -> dict:
    return {"pts": [np.asarray(x, float) for x in lines], "scores": scores, "labels": labels}


def G(lines: list, labels: list) -> dict:
    return {"pts": [np.asarray(x, float) for x in lines], "labels": labels}


def ap_table(out: dict) -> np.ndarray:
    """``(T, C)`` from the result dict."""
    return np.array([[out[f"map_AP_{n}@{t}"] for n in NAMES] for t in THRESHOLDS])


def both(preds: list, targets: list, **kw) -> tuple[dict, dict]:
    """The exact functional result and the Metric's (histogram) result."""
    m = MapAP(**kw)
    m.update(preds, targets)
    return map_ap(preds, targets, **kw), m.compute()


# (preds, targets, expected AP of the divider class at 0.5 / 1.0 / 1.5 m)
CASES = {
    "identical": ([P([hline(0)], [0.9], [0])], [G([hline(0)], [0])], (1, 1, 1)),
    # a 1 m perpendicular shift: every nearest point is exactly 1 m away; MapTR's match is <= thr
    "shift-1m": ([P([hline(1.0)], [0.9], [0])], [G([hline(0)], [0])], (0, 1, 1)),
    "shift-1.01m": ([P([hline(1.01)], [0.9], [0])], [G([hline(0)], [0])], (0, 0, 1)),
    "reversed-order": ([P([hline(0)[::-1]], [0.9], [0])], [G([hline(0)], [0])], (1, 1, 1)),
    # 2 GT, 1 found: recall 0.5 at precision 1 -> area 0.5
    "missing-gt": ([P([hline(0)], [0.9], [0])], [G([hline(0), hline(5)], [0, 0])], (0.5, 0.5, 0.5)),
    # FP ranked first: (rec 0, prec 0), then (rec 1, prec 0.5) -> envelope 0.5 over recall [0, 1]
    "fp-above-tp": ([P([hline(20), hline(0)], [0.9, 0.8], [0, 0])], [G([hline(0)], [0])], (0.5, 0.5, 0.5)),
    # duplicate below the TP: recall 1 reached at precision 1 -> 1
    "duplicate-below-tp": ([P([hline(0), hline(0.1)], [0.9, 0.8], [0, 0])], [G([hline(0)], [0])], (1, 1, 1)),
    # the second prediction's closest GT (0.3 m) is taken; MapTR does not fall back to the other
    # GT 0.5 m away: an FP, so recall stays 0.5 -> 0.5
    "best-gt-taken-no-fallback": (
        [P([hline(0), hline(0.3)], [0.9, 0.8], [0, 0])], [G([hline(0), hline(0.8)], [0, 0])], (0.5, 0.5, 0.5)),
    "wrong-class": ([P([hline(0)], [0.9], [2])], [G([hline(0)], [0])], (0, 0, 0)),
    "no-predictions": ([P([], [], [])], [G([hline(0)], [0])], (0, 0, 0)),
    # 1 m pieces end to end, 0.6 m apart: chamfer 1.1 m, but MapTR only scores pairs whose 2 m
    # flat-cap buffers intersect, and these do not -> never a match
    "disjoint-buffers": ([P([hline(0, 1.6, 2.6)], [0.9], [0])], [G([hline(0, 0.0, 1.0)], [0])], (0, 0, 0)),
    # a prediction of exactly 100 points is used as is (not resampled): 99 bunched at the start
    # and the last at the far end are not the line they span (chamfer ~2.4 m)
    "100-points-used-as-is": (
        [P([np.r_[hline(0, 0.0, 0.5, 99), [[20.0, 0.0]]]], [0.9], [0])], [G([hline(0, 0.0, 20.0)], [0])], (0, 0, 0)),
    "99-points-resampled": (
        [P([np.r_[hline(0, 0.0, 0.5, 98), [[20.0, 0.0]]]], [0.9], [0])], [G([hline(0, 0.0, 20.0)], [0])], (1, 1, 1)),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_hand_computed_divider_ap(case: str) -> None:
    """Exact and histogram AP of the divider class equal the hand-computed values."""
    preds, targets, want = CASES[case]
    for out in both(preds, targets):
        np.testing.assert_allclose(ap_table(out)[:, 0], want, atol=1e-12)
        assert out["map_AP_divider"] == pytest.approx(np.mean(want))


def test_class_without_gt_is_zero_and_counts_in_the_mean() -> None:
    """MapTR's convention: a class with no GT anywhere has AP 0 and is averaged into map_mAP."""
    for out in both([P([hline(0)], [0.9], [0])], [G([hline(0)], [0])]):
        assert out["map_AP_divider"] == 1.0
        assert out["map_AP_ped_crossing"] == 0.0 and out["map_AP_boundary"] == 0.0
        assert out["map_mAP"] == pytest.approx(1 / 3)


def test_absent_classes_skip() -> None:
    """absent_classes="skip": a class without GT is NaN and left out of map_mAP (eval_map's own mean)."""
    for out in both([P([hline(0)], [0.9], [0])], [G([hline(0)], [0])], absent_classes="skip"):
        assert out["map_AP_divider"] == 1.0 and out["map_mAP"] == 1.0
        assert np.isnan(out["map_AP_boundary"]) and np.isnan(out["map_AP_ped_crossing@0.5"])
    with pytest.raises(ValueError, match="absent_classes"):
        MapAP(absent_classes="nan")


def test_every_class_and_ring() -> None:
    """A closed ped crossing predicted from another start vertex and reversed still matches (order-free)."""
    shifted_ring = np.r_[RING[2:-1], RING[:3]][::-1]
    preds = [P([hline(0), shifted_ring, hline(3)], [0.9, 0.8, 0.7], [0, 1, 2])]
    targets = [G([hline(0), RING, hline(3)], [0, 1, 2])]
    for out in both(preds, targets):
        assert out["map_mAP"] == 1.0


def test_buffer_check_off_scores_disjoint_pairs() -> None:
    """buffer_check=False scores every same-class pair: the 1.1 m end-to-end pair matches at 1.5 m."""
    preds, targets, _ = CASES["disjoint-buffers"]
    for out in both(preds, targets, buffer_check=False):
        np.testing.assert_allclose(ap_table(out)[:, 0], (0, 0, 1))


def test_resampling_is_shapely_interpolate() -> None:
    """resample_polylines equals shapely's LineString.interpolate at linspace(0, length, n)."""
    rng = np.random.default_rng(0)
    pts = np.cumsum(rng.normal(size=(12, 7, 2)), axis=1)
    pts[3, 2] = pts[3, 1]  # a zero-length segment
    ref = []
    for line in pts:
        ls = LineString(line)
        ref.append([ls.interpolate(d).coords[0] for d in np.linspace(0, ls.length, 100)])
    np.testing.assert_allclose(resample_polylines(pts, 100), np.array(ref), rtol=0, atol=1e-12)


def test_chamfer_matches_scipy_euclidean() -> None:
    """pair_chamfer gives MapTR's numbers: (mean of row minima + mean of column minima) / 2 of cdist."""
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(5, 100, 2)) * 10, rng.normal(size=(5, 100, 2)) * 10
    cd, _, _ = pair_chamfer(a, b)
    for k in range(5):
        d = cdist(a[k], b[k], "euclidean")
        assert cd[k] == pytest.approx((d.min(-1).mean() + d.min(-2).mean()) / 2, abs=1e-12)


# ---------------------------------------------------------------- random worlds


def random_world(rng: np.random.Generator, num_samples: int) -> tuple[list, list]:
    """Samples with 0-7 GT lines (ped crossings closed) and 0-11 predictions: noisy, partial, reversed,
    relabelled copies of GT, some given with exactly 100 points, plus junk; scores uniform."""
    preds, targets = [], []
    for _ in range(num_samples):
        g = int(rng.integers(0, 8))
        gl = rng.integers(0, 3, g)
        gts = []
        for j in range(g):
            n = int(rng.integers(2, 12))
            d = np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
            pts = rng.uniform(-20, 20, 2) + rng.uniform(0.3, 30) * np.linspace(0, 1, n)[:, None] * d
            pts = pts + rng.normal(size=(n, 2)) * 0.3
            gts.append(np.vstack([pts, pts[:1]]) if gl[j] == 1 else pts)
        q = int(rng.integers(0, 12))
        pl, lines = rng.integers(0, 3, q), []
        for i in range(q):
            if g and rng.uniform() < 0.7:
                j = int(rng.integers(g))
                pl[i] = gl[j] if rng.uniform() < 0.8 else pl[i]
                src = gts[j][::-1] if rng.uniform() < 0.5 else gts[j]
                noise = rng.normal(size=src.shape) * rng.choice([0.1, 0.4, 1.0])
                line = src + noise + rng.normal(size=2) * rng.choice([0.0, 0.5, 1.2])
                line = line[: max(2, len(line) // 2)] if rng.uniform() < 0.3 else line
            else:
                line = rng.uniform(-20, 20, (int(rng.integers(2, 8)), 2))
            lines.append(resample_polylines(line[None], 100)[0] if rng.uniform() < 0.2 else line)
        preds.append({"pts": lines, "scores": rng.uniform(size=q), "labels": pl})
        targets.append({"pts": gts, "labels": gl})
    return preds, targets


def reference_map_ap(preds: list, targets: list, buffer_check: bool = True) -> np.ndarray:
    """A slow, literal reading of MapTR's protocol: shapely resampling and buffers for every pair,
    scipy chamfer, per-sample greedy loop, VOC area AP with an explicit envelope loop. (T, C)."""

    def resample(line: np.ndarray) -> np.ndarray:
        ls = LineString(line)
        return np.array([ls.interpolate(d).coords[0] for d in np.linspace(0, ls.length, 100)])

    records: dict[int, list] = {c: [] for c in range(3)}
    num_gt = np.zeros(3)
    for p, g in zip(preds, targets, strict=True):
        for c in range(3):
            pi = [i for i, lab in enumerate(p["labels"]) if lab == c and len(p["pts"][i]) >= 2]
            plines = [p["pts"][i] if len(p["pts"][i]) == 100 else resample(p["pts"][i]) for i in pi]
            glines = [resample(x) for x, lab in zip(g["pts"], g["labels"], strict=True) if lab == c]
            num_gt[c] += len(glines)
            score = np.full((len(plines), len(glines)), -100.0)
            for a, pa in enumerate(plines):
                for b, gb in enumerate(glines):
                    buf_a, buf_b = (LineString(x).buffer(2.0, cap_style="flat", join_style="mitre") for x in (pa, gb))
                    if buffer_check and not buf_a.intersects(buf_b):
                        continue
                    d = cdist(pa, gb)
                    score[a, b] = -(d.min(-1).mean() + d.min(-2).mean()) / 2
            sc = np.asarray(p["scores"], float)[pi]
            tp = np.zeros((3, len(pi)))
            for t, thr in enumerate(THRESHOLDS):
                covered = np.zeros(len(glines), bool)
                for i in np.argsort(-sc, kind="stable"):
                    if len(glines) and score[i].max() >= -thr and not covered[score[i].argmax()]:
                        covered[score[i].argmax()] = True
                        tp[t, i] = 1
            records[c] += [(sc[k], tp[:, k]) for k in range(len(pi))]
    ap = np.zeros((3, 3))
    for c in range(3):
        s = np.array([r[0] for r in records[c]])
        tp = np.array([r[1] for r in records[c]]).reshape(-1, 3).T
        order = np.argsort(-s, kind="stable")
        for t in range(3):
            tpc, fpc = np.cumsum(tp[t, order]), np.cumsum(1 - tp[t, order])
            eps = np.finfo(np.float32).eps
            mrec = np.r_[0, tpc / max(num_gt[c], eps), 1]
            mpre = np.r_[0, tpc / np.maximum(tpc + fpc, eps), 0]
            for i in range(len(mpre) - 1, 0, -1):
                mpre[i - 1] = max(mpre[i - 1], mpre[i])
            idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
            ap[t, c] = np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1])
    return ap


@pytest.mark.parametrize("buffer_check", [True, False], ids=["buffer-check", "no-buffer-check"])
def test_matches_brute_force_reference(buffer_check: bool) -> None:
    """The pruned, vectorized map_ap equals the brute-force reading of MapTR on random worlds."""
    for seed in range(2):
        preds, targets = random_world(np.random.default_rng(seed), 12)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # shapely on degenerate random lines
            want = reference_map_ap(preds, targets, buffer_check)
        got = ap_table(map_ap(preds, targets, buffer_check=buffer_check))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_histogram_matches_exact_on_random_data() -> None:
    """MapAP's score histogram (4096 bins) reproduces the exact sort-based AP within 1e-3 everywhere."""
    preds, targets = random_world(np.random.default_rng(7), 400)
    exact = map_ap(preds, targets)
    m = MapAP()
    for s in range(0, 400, 16):
        m.update(preds[s:s + 16], targets[s:s + 16])
    hist = m.compute()
    assert exact.keys() == hist.keys()
    assert 0.05 < exact["map_mAP"] < 0.95
    assert max(abs(exact[k] - hist[k]) for k in exact) < 1e-3


def test_input_types_agree() -> None:
    """Torch tensors, numpy arrays and nested lists give the same result; (Q, N, 2) arrays too."""
    preds, targets = random_world(np.random.default_rng(3), 10)
    want = map_ap(preds, targets)
    as_torch = [{k: ([torch.as_tensor(x) for x in v] if k == "pts" else torch.as_tensor(v)) for k, v in d.items()}
                for d in preds]
    as_lists = [{k: ([np.asarray(x).tolist() for x in v] if k == "pts" else np.asarray(v).tolist())
                 for k, v in d.items()} for d in targets]
    assert map_ap(as_torch, as_lists) == want
    stacked = [{"pts": torch.as_tensor(np.stack([hline(y, n=20) for y in (0, 5, 10)])), "scores": torch.rand(3),
                "labels": torch.tensor([0, 1, 2])}]
    gt = [{"pts": torch.as_tensor(np.stack([hline(0, n=7), hline(5, n=7)])), "labels": torch.tensor([0, 1])}]
    out = map_ap(stacked, gt)
    assert out["map_AP_divider"] == out["map_AP_ped_crossing"] == 1.0 and out["map_AP_boundary"] == 0.0


BAD = {
    "missing-scores": ({"pts": [hline(0)], "labels": [0]}, G([hline(0)], [0]), r'preds\[1\]: missing key "scores"'),
    "missing-target-pts": (P([hline(0)], [0.5], [0]), {"labels": [0]}, r'targets\[1\]: missing key "pts"'),
    "scores-length": (P([hline(0)], [0.5, 0.4], [0]), G([hline(0)], [0]),
                      r'preds\[1\]\["scores"\]: expected shape \(1,\)'),
    "pts-last-dim": ({"pts": np.zeros((2, 5, 3)), "scores": [0.1, 0.2], "labels": [0, 0]}, G([hline(0)], [0]),
                     r'preds\[1\]\["pts"\]: expected shape \(K, N, 2\)'),
    "gt-labels-length": (P([hline(0)], [0.5], [0]), G([hline(0)], [0, 1]), r'targets\[1\]\["labels"\]: expected'),
    "label-out-of-range": (P([hline(0)], [0.5], [3]), G([hline(0)], [0]), r'preds\[1\]\["labels"\]: labels must'),
    "logit-scores": (P([hline(0)], [2.5], [0]), G([hline(0)], [0]), r'preds\[1\]\["scores"\]: scores must'),
    "nan-points": (P([hline(np.nan)], [0.5], [0]), G([hline(0)], [0]), r'preds\[1\]\["pts"\]: contains NaN'),
    "one-point-gt": (P([hline(0)], [0.5], [0]), G([[[0.0, 0.0]]], [0]), r'targets\[1\]\["pts"\]\[0\]: a GT polyline'),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_raises_data_error(case: str) -> None:
    """A missing key, a shape mismatch or a bad value raises DataError naming the sample and field."""
    pred, target, match = BAD[case]
    good_p, good_t = P([hline(0)], [0.5], [0]), G([hline(0)], [0])
    with pytest.raises(DataError, match=match):
        map_ap([good_p, pred], [good_t, target])
    with pytest.raises(DataError, match=match):
        MapAP().update([good_p, pred], [good_t, target])


def test_pickle_clone_reset() -> None:
    """The metric pickles and clones with its state; reset empties it; state is small and sum-reduced."""
    preds, targets = random_world(np.random.default_rng(4), 20)
    m = MapAP()
    m.update(preds, targets)
    want = m.compute()
    assert pickle.loads(pickle.dumps(m)).compute() == want
    c = m.clone()
    c.update(*random_world(np.random.default_rng(6), 20))
    assert m.compute() == want and c.compute() != want
    assert int(c.pred_hist.sum()) > int(m.pred_hist.sum())
    m.reset()
    assert int(m.pred_hist.sum()) == 0 and int(m.gt_count.sum()) == 0
    assert all(m._reductions[k] is not None for k in ("tp_hist", "pred_hist", "gt_count"))


# ---------------------------------------------------------------- DDP


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_ddp_two_gloo_processes_equal_single_process() -> None:
    """2 real gloo ranks with 5 / 2 samples, then 7 / 0 (an empty rank that never updates), give the
    single-process result exactly."""
    preds, targets = random_world(np.random.default_rng(5), 7)
    single = MapAP()
    single.update(preds, targets)
    want = single.compute()
    b = [(preds[i:j], targets[i:j]) for i, j in ((0, 3), (3, 5), (5, 7))]
    shards = [[b[:2], b[2:]], [b, []]]
    assert metric_on_two_ranks("pipkit.metrics.map_ap.MapAP", shards) == [want, want]
