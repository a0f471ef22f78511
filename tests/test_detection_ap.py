"""DetectionAP / detection_ap: the nuScenes centre-distance mAP in the loop. Hand-computed cases,
agreement with the real nuscenes-devkit (accumulate + calc_ap on synthetic EvalBoxes), bad input,
pickling and a real 2-process gloo DDP run."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.utils import center_distance
from nuscenes.eval.detection.algo import accumulate, calc_ap
from nuscenes.eval.detection.config import config_factory
from nuscenes.eval.detection.data_classes import DetectionBox

from helpers.ddp import metric_on_two_ranks
from pipkit.data.classes import DET_CLASSES
from pipkit.errors import DataError
from pipkit.metrics.detection import DetectionAP
from pipkit.metrics.functional.det_ap import NUSCENES_CLASS_RANGE_M, detection_ap

CAR = 0
THRESHOLDS = (0.5, 1.0, 2.0, 4.0)


def P(xy: list, scores: list, labels: list) -> dict:
    return {"boxes": np.asarray(xy, float).reshape(-1, 2), "scores": scores, "labels": labels}


def G(xy: list, labels: list) -> dict:
    return {"boxes": np.asarray(xy, float).reshape(-1, 2), "labels": labels}



def both(preds: list, targets: list, **kw) -> tuple[dict, dict]:
    """The exact functional result and the Metric's (histogram) result."""
    m = DetectionAP(**kw)
    m.update(preds, targets)
    return detection_ap(preds, targets, **kw), m.compute()


def ap_of(prec_at_recall: np.ndarray) -> float:
    """calc_ap by hand: recall points 11..100, precision minus 0.1 clipped at 0, over 0.9."""
    return float(np.mean(np.maximum(prec_at_recall[11:] - 0.1, 0))) / 0.9


R = np.linspace(0, 1, 101)
# (preds, targets, expected car AP at 0.5 / 1 / 2 / 4 m)
CASES = {
    "perfect": ([P([[10, 0]], [0.9], [CAR])], [G([[10, 0]], [CAR])], (1, 1, 1, 1)),
    "all-fp": ([P([[30, 0], [0, 20]], [0.9, 0.8], [CAR, CAR])], [G([[10, 0]], [CAR])], (0, 0, 0, 0)),
    "shift-1.5m": ([P([[11.5, 0]], [0.9], [CAR])], [G([[10, 0]], [CAR])], (0, 0, 1, 1)),
    # the devkit matches on distance < threshold: exactly 2 m is a miss at 2 m
    "shift-2m-strict": ([P([[12, 0]], [0.9], [CAR])], [G([[10, 0]], [CAR])], (0, 0, 0, 1)),
    "wrong-class": ([P([[10, 0]], [0.9], [1])], [G([[10, 0]], [CAR])], (0, 0, 0, 0)),
    # 1 of 2 found: precision 1 up to recall 0.5, 0 beyond -> 40 of the 90 points at 0.9 / 0.9
    "missing-gt": ([P([[10, 0]], [0.9], [CAR])], [G([[10, 0], [20, 0]], [CAR, CAR])], (4 / 9,) * 4),
    # FP then TP: (rec 0, prec 0) -> (rec 1, prec 0.5), linearly interpolated: prec(r) = r / 2
    "fp-above-tp": ([P([[30, 0], [10, 0]], [0.9, 0.8], [CAR, CAR])], [G([[10, 0]], [CAR])], (ap_of(R / 2),) * 4),
    # TP then duplicate FP: np.interp at recall 1 takes the last point (prec 0.5), not the first
    "duplicate-below-tp": ([P([[10, 0], [10, 0.1]], [0.9, 0.8], [CAR, CAR])], [G([[10, 0]], [CAR])],
                           (ap_of(np.r_[np.ones(100), 0.5]),) * 4),
    # the second prediction falls back to the other, unmatched GT 1 m away (unlike MapTR): an FP
    # at 0.5 and 1 m (strict), a TP at 2 and 4 m
    "fallback-to-next-gt": (
        [P([[10, 0], [10, 0.5]], [0.9, 0.8], [CAR, CAR])], [G([[10, 0], [10, 1.5]], [CAR, CAR])],
        (ap_of(np.r_[np.ones(50), 0.5, np.zeros(50)]),) * 2 + (1, 1)),
    "no-predictions": ([P([], [], [])], [G([[10, 0]], [CAR])], (0, 0, 0, 0)),
    # class range: car 50 m (strict) on GT and predictions alike
    "car-at-49.9m-kept": ([P([[49.9, 0]], [0.9], [CAR])], [G([[49.9, 0]], [CAR])], (1, 1, 1, 1)),
    "car-at-50m-dropped": ([P([[0, 50]], [0.9], [CAR])], [G([[0, 50]], [CAR])], (0, 0, 0, 0)),
    "pred-out-of-range": ([P([[50.2, 0]], [0.9], [CAR])], [G([[49.8, 0]], [CAR])], (0, 0, 0, 0)),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_hand_computed_car_ap(case: str) -> None:
    """Exact and histogram car AP (and the mAP's share) equal the hand-computed values."""
    preds, targets, want = CASES[case]
    for out in both(preds, targets):
        assert out["det_AP_car"] == pytest.approx(np.mean(want), abs=1e-12)
        for t, thr in enumerate(THRESHOLDS):
            assert out[f"det_mAP@{thr}"] == pytest.approx(want[t] / 10, abs=1e-12)
        assert out["det_mAP"] == pytest.approx(np.mean(want) / 10, abs=1e-12)


def test_absent_classes_skip() -> None:
    """absent_classes="skip": classes without GT are NaN and left out of the means."""
    preds, targets, _ = CASES["shift-1.5m"]
    for out in both(preds, targets, absent_classes="skip"):
        assert out["det_AP_car"] == pytest.approx(0.5) and out["det_mAP"] == pytest.approx(0.5)
        assert out["det_mAP@2.0"] == pytest.approx(1.0) and np.isnan(out["det_AP_bus"])
    with pytest.raises(ValueError, match="absent_classes"):
        DetectionAP(absent_classes="nan")


def test_class_range_per_class() -> None:
    """Pedestrians count under 40 m, cones under 30 m (the devkit's defaults); unlimited ranges keep all."""
    assert NUSCENES_CLASS_RANGE_M == config_factory("detection_cvpr_2019").class_range
    ped, cone = DET_CLASSES.index("pedestrian"), DET_CLASSES.index("traffic_cone")
    gt = [G([[39.0, 0], [0, 41.0], [29.0, 0], [0, -31.0]], [ped, ped, cone, cone])]
    preds = [P([[39.0, 0], [29.0, 0]], [0.9, 0.7], [ped, cone])]  # only the in-range ones are found
    for out in both(preds, gt):
        assert out["det_AP_pedestrian"] == pytest.approx(1.0) and out["det_AP_traffic_cone"] == pytest.approx(1.0)
    for out in both(preds, gt, class_range_m={n: None for n in DET_CLASSES}):
        assert out["det_AP_pedestrian"] == pytest.approx(4 / 9) and out["det_AP_traffic_cone"] == pytest.approx(4 / 9)
    with pytest.raises(ValueError, match="no range"):
        DetectionAP(class_range_m={"car": 50.0})


def test_box_cap_keeps_the_best_500() -> None:
    """More than 500 boxes in a sample: the 500 best-ranked are kept, as if the rest were never sent."""
    gxy = np.stack(np.meshgrid(np.arange(-24.0, 26.0, 2.0), np.arange(-19.0, 21.0, 2.0)), -1).reshape(-1, 2)  # 500
    fp = np.c_[np.linspace(-10, 10, 100), np.full(100, 45.0)]
    xy = np.r_[gxy[:450], fp, gxy[450:]]  # 450 TP, 100 FP, 50 TP, in falling score order
    scores = np.linspace(0.95, 0.05, 600)
    preds, targets = [P(xy, scores, [CAR] * 600)], [G(gxy, [CAR] * 500)]
    capped = detection_ap(preds, targets)
    assert capped == detection_ap([P(xy[:500], scores[:500], [CAR] * 500)], targets)
    assert capped["det_AP_car"] < detection_ap(preds, targets, max_boxes_per_sample=600)["det_AP_car"]
    m = DetectionAP()
    m.update(preds, targets)
    assert m.compute()["det_AP_car"] == pytest.approx(capped["det_AP_car"], abs=1e-12)


# ---------------------------------------------------------------- the real devkit


def random_world(rng: np.random.Generator, num_samples: int, score_decimals: int | None = None) -> tuple[list, list]:
    """Samples with 0-29 GT boxes anywhere within +-60 m (some out of range) and 0-49 predictions:
    most a noisy copy of a GT (noise 0.1-3 m, 90 % the right class), the rest anywhere; continuous
    scores in (0, 1), higher for closer copies."""
    preds, targets = [], []
    for _ in range(num_samples):
        g = int(rng.integers(0, 30))
        gxy, gl = rng.uniform(-60, 60, (g, 2)), rng.integers(0, 10, g)
        p = int(rng.integers(0, 50))
        noise = rng.choice([0.1, 0.3, 0.8, 1.5, 3.0], p)
        src = rng.integers(0, max(g, 1), p)
        near = (rng.uniform(size=p) < 0.8) & (g > 0)
        pxy = np.where(near[:, None], gxy[src] if g else 0.0, rng.uniform(-60, 60, (p, 2)))
        pxy = pxy + rng.normal(size=(p, 2)) * noise[:, None]
        pl = np.where(near & (rng.uniform(size=p) < 0.9), gl[src] if g else 0, rng.integers(0, 10, p))
        sc = 1 / (1 + np.exp(-(np.where(near, 2.0 - noise, -1.0) + rng.normal(size=p))))
        if score_decimals is not None:
            sc = np.round(sc, score_decimals)
        preds.append({"boxes": np.c_[pxy, rng.normal(size=(p, 7))], "scores": sc, "labels": pl})
        targets.append({"boxes": np.c_[gxy, rng.normal(size=(g, 7))], "labels": gl})
    return preds, targets


def devkit_aps(preds: list, targets: list) -> np.ndarray:
    """The devkit's AP (T, C): EvalBoxes of DetectionBox, filter_eval_boxes's distance rule (the function
    itself needs a NuScenes db for its bike-rack step), then accumulate + calc_ap per class and threshold."""
    cfg = config_factory("detection_cvpr_2019")
    gt_boxes, pred_boxes = EvalBoxes(), EvalBoxes()

    def box(token: str, xy: np.ndarray, label: int, score: float | None) -> DetectionBox:
        t = (float(xy[0]), float(xy[1]), 1.0)
        kw = dict(detection_score=float(score)) if score is not None else dict(num_pts=3)
        return DetectionBox(sample_token=token, translation=t, size=(2.0, 4.0, 1.5), rotation=(1.0, 0.0, 0.0, 0.0),
                            ego_translation=t, detection_name=DET_CLASSES[int(label)], **kw)

    for s, (p, g) in enumerate(zip(preds, targets, strict=True)):
        tok = f"sample{s}"
        gb = [box(tok, xy, lab, None) for xy, lab in zip(g["boxes"], g["labels"], strict=True)]
        pb = [box(tok, xy, lab, sc) for xy, lab, sc in zip(p["boxes"], p["labels"], p["scores"], strict=True)]
        gt_boxes.add_boxes(tok, [b for b in gb if b.ego_dist < cfg.class_range[b.detection_name]])
        pred_boxes.add_boxes(tok, [b for b in pb if b.ego_dist < cfg.class_range[b.detection_name]])
    aps = np.zeros((len(cfg.dist_ths), len(DET_CLASSES)))
    for c, name in enumerate(DET_CLASSES):
        for t, thr in enumerate(cfg.dist_ths):
            md = accumulate(gt_boxes, pred_boxes, name, center_distance, thr)
            aps[t, c] = calc_ap(md, cfg.min_recall, cfg.min_precision)
    return aps


HIST_TOLERANCE_MAP = 1e-3
HIST_TOLERANCE_CLASS = 3e-3
"""Histogram (4096 score bins) vs devkit. Predictions sharing a score bin are ranked as ties (the
curve has one point per non-empty bin), which moves a class's AP most when the class has few
predictions: on these 40 samples (~100 predictions per class) the measured differences are
<= 1.1e-4 for det_mAP and <= 1.1e-3 per class; on 200 samples <= 5e-5 and <= 3.4e-4."""


@pytest.mark.parametrize("seed", [0, 1], ids=["seed0", "seed1"])
def test_agrees_with_the_devkit(seed: int) -> None:
    """40 synthetic samples: the exact version equals the devkit's accumulate + calc_ap to float
    rounding for every class; DetectionAP (histograms) within HIST_TOLERANCE_*."""
    preds, targets = random_world(np.random.default_rng(seed), 40)
    ref = devkit_aps(preds, targets)
    assert 0.1 < ref.mean() < 0.9
    exact = detection_ap(preds, targets)
    m = DetectionAP()
    for s in range(0, 40, 8):
        m.update(preds[s:s + 8], targets[s:s + 8])
    hist = m.compute()
    for out, tol_map, tol_class in ((exact, 1e-12, 1e-12), (hist, HIST_TOLERANCE_MAP, HIST_TOLERANCE_CLASS)):
        assert out["det_mAP"] == pytest.approx(ref.mean(), abs=tol_map)
        for c, name in enumerate(DET_CLASSES):
            assert out[f"det_AP_{name}"] == pytest.approx(ref[:, c].mean(), abs=tol_class)


def test_agrees_with_the_devkit_on_score_ties() -> None:
    """Scores rounded to 0.1 (many ties): the exact version still equals the devkit (same tie order)."""
    preds, targets = random_world(np.random.default_rng(2), 40, score_decimals=1)
    ref = devkit_aps(preds, targets)
    exact = detection_ap(preds, targets)
    for c, name in enumerate(DET_CLASSES):
        assert exact[f"det_AP_{name}"] == pytest.approx(ref[:, c].mean(), abs=1e-12)


def test_input_types_agree() -> None:
    """Torch tensors, numpy arrays and nested lists give the same result."""
    preds, targets = random_world(np.random.default_rng(3), 10)
    want = detection_ap(preds, targets)
    as_torch = [{k: torch.as_tensor(v) for k, v in d.items()} for d in preds]
    as_lists = [{k: np.asarray(v).tolist() for k, v in d.items()} for d in targets]
    assert detection_ap(as_torch, as_lists) == want


BAD = {
    "missing-scores": ({"boxes": [[1.0, 2.0]], "labels": [0]}, G([[1, 2]], [0]), r'preds\[1\]: missing key "scores"'),
    "missing-target-labels": (P([[1, 2]], [0.5], [0]), {"boxes": [[1.0, 2.0]]}, r'targets\[1\]: missing key "labels"'),
    "scores-length": (P([[1, 2]], [0.5, 0.4], [0]), G([[1, 2]], [0]),
                      r'preds\[1\]\["scores"\]: expected shape \(1,\)'),
    "boxes-one-column": ({"boxes": [[1.0]], "scores": [0.5], "labels": [0]}, G([[1, 2]], [0]),
                         r'preds\[1\]\["boxes"\]: expected shape \(N, >=2\)'),
    "label-out-of-range": (P([[1, 2]], [0.5], [10]), G([[1, 2]], [0]), r'preds\[1\]\["labels"\]: labels must'),
    "logit-scores": (P([[1, 2]], [-3.0], [0]), G([[1, 2]], [0]), r'preds\[1\]\["scores"\]: scores must'),
    "nan-box": (P([[np.nan, 2]], [0.5], [0]), G([[1, 2]], [0]), r'preds\[1\]\["boxes"\]: contains NaN'),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_raises_data_error(case: str) -> None:
    """A missing key, a shape mismatch or a bad value raises DataError naming the sample and field."""
    pred, target, match = BAD[case]
    good_p, good_t = P([[1, 2]], [0.5], [0]), G([[1, 2]], [0])
    with pytest.raises(DataError, match=match):
        detection_ap([good_p, pred], [good_t, target])
    with pytest.raises(DataError, match=match):
        DetectionAP().update([good_p, pred], [good_t, target])


def test_pickle_clone_reset() -> None:
    """The metric pickles and clones with its state; reset empties it."""
    preds, targets = random_world(np.random.default_rng(4), 20)
    m = DetectionAP()
    m.update(preds, targets)
    want = m.compute()
    assert pickle.loads(pickle.dumps(m)).compute() == want
    c = m.clone()
    c.update(*random_world(np.random.default_rng(6), 20))
    assert m.compute() == want and c.compute() != want
    m.reset()
    assert int(m.pred_hist.sum()) == 0 and int(m.gt_count.sum()) == 0


# ---------------------------------------------------------------- DDP


@pytest.mark.slow  # end-to-end duplicate of a fast-tier path; `make test-full` runs it
def test_ddp_two_gloo_processes_equal_single_process() -> None:
    """2 real gloo ranks with 6 / 3 samples, then 9 / 0 (an empty rank that never updates), give the
    single-process result exactly."""
    preds, targets = random_world(np.random.default_rng(5), 9)
    single = DetectionAP()
    single.update(preds, targets)
    want = single.compute()
    b = [(preds[i:j], targets[i:j]) for i, j in ((0, 4), (4, 6), (6, 9))]
    shards = [[b[:2], b[2:]], [b, []]]
    assert metric_on_two_ranks("pipkit.metrics.detection.DetectionAP", shards) == [want, want]
