"""Which val samples the pictures show: full-history samples, spread over the split (pipkit.viz.selection),
and the validation-pictures callback's choice among the val batches."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from pipkit.data.types import Sample, collate_samples
from pipkit.models.postprocess import Predictions
from pipkit.training.callbacks import ValidationPictures
from pipkit.viz.selection import first_samples, picture_samples, spread_samples

F, T = False, True


@pytest.mark.parametrize(
    ("complete", "num", "expected"),
    [
        ([T] * 10, 4, [0, 3, 6, 9]),  # linspace(0, 9, 4) = 0, 3, 6, 9
        ([F, F, F, F] + [T] * 36, 4, [4, 16, 27, 39]),  # the demo's val start: 0, 11.67, 23.33, 35 of the 36
        ([T] * 5, 4, [0, 1, 3, 4]),  # 0, 1.33, 2.67, 4
        ([T] * 6, 3, [0, 3, 5]),  # 0, 2.5, 5: a half rounds up
        ([F, T, F, T, F], 4, [0, 1, 2, 3]),  # two full histories, then the first padded ones fill up
        ([T, T, T], 1, [0]),
        ([T, T, T], 5, [0, 1, 2]),  # no more than the split holds
        ([T, T], 0, []),
        ([], 3, []),
    ],
    ids=["all-full", "padded-start", "thirds", "half-rounds-up", "too-few-full", "one", "more-than-split", "none",
         "empty-split"],
)
def test_spread_takes_full_histories_evenly(complete: list[bool], num: int, expected: list[int]) -> None:
    assert spread_samples(complete, num) == expected


def test_first_is_the_split_start_and_an_unknown_rule_is_named() -> None:
    assert first_samples([F, F, T, T], 3) == [0, 1, 2]
    assert picture_samples("first", [T, T], 1) == [0]
    with pytest.raises(ValueError, match="picture_samples must be one of first, spread, got 'best'"):
        picture_samples("best", [T], 1)


def _sample(token: str, history_valid: list[bool]) -> Sample:
    return Sample(
        imgs=torch.zeros(len(history_valid), 1, 3, 4, 4), img_from_ego=torch.eye(4).expand(len(history_valid), 1, 4, 4),
        ego_from_past=torch.eye(4).expand(len(history_valid), 4, 4), gt_boxes=torch.zeros(0, 9),
        gt_labels=torch.zeros(0, dtype=torch.long), gt_future=torch.zeros(0, 12, 2),
        gt_future_valid=torch.zeros(0, 12, dtype=torch.bool), gt_map_pts=torch.zeros(0, 20, 2),
        gt_map_labels=torch.zeros(0, dtype=torch.long),
        meta={"sample_token": token, "history_valid": history_valid},
    )


def _prediction(token: str) -> Predictions:
    return Predictions(boxes=torch.zeros(0, 9), scores=torch.zeros(0), labels=torch.zeros(0, dtype=torch.long),
                       trajs=torch.zeros(0, 6, 12, 2), mode_scores=torch.zeros(0, 6), map_pts=torch.zeros(0, 10, 2),
                       map_scores=torch.zeros(0), map_labels=torch.zeros(0, dtype=torch.long),
                       query_index=torch.zeros(0, dtype=torch.long), meta={"sample_token": token})


def _drawn_tokens(callback: ValidationPictures, histories: list[list[bool]], batch_size: int = 2) -> list[str]:
    """The tokens of the pictures ``callback`` logs over one validation epoch of these samples."""
    logged: list[list[str]] = []
    trainer = SimpleNamespace(sanity_checking=False, global_rank=0, global_step=7, loggers=[])
    callback.on_validation_epoch_start(trainer, None)
    samples = [_sample(f"s{i}", h) for i, h in enumerate(histories)]
    for b in range(0, len(samples), batch_size):
        chunk = samples[b:b + batch_size]
        callback.on_validation_batch_end(trainer, None, [_prediction(s.meta["sample_token"]) for s in chunk],
                                         collate_samples(chunk), b // batch_size)
    callback.on_validation_epoch_end(trainer, None)
    for png in sorted((callback.out_dir / "val_pictures" / "step_000007").glob("*.png")):
        logged.append(png.stem.split("_", 1)[1])
    return logged


PADDED, FULL = [F, F, T], [T, T, T]


def test_the_callback_skips_padded_histories_and_strides(tmp_path) -> None:
    """Samples 0-1 pad their history: with stride 2 the pictures are the 1st and 3rd full ones (s2, s4)."""
    histories = [PADDED, PADDED, FULL, FULL, FULL, FULL, FULL]
    callback = ValidationPictures(num_samples=2, out_dir=str(tmp_path / "a"), stride=2)
    assert _drawn_tokens(callback, histories) == ["s2", "s4"]
    callback = ValidationPictures(num_samples=2, out_dir=str(tmp_path / "b"), complete_history=False)
    assert _drawn_tokens(callback, histories) == ["s0", "s1"]


def test_padded_histories_fill_up_when_too_few_are_full(tmp_path) -> None:
    callback = ValidationPictures(num_samples=3, out_dir=str(tmp_path), stride=1)
    assert _drawn_tokens(callback, [PADDED, FULL, PADDED, PADDED]) == ["s1", "s0", "s2"]


def test_a_bad_stride_is_named() -> None:
    with pytest.raises(ValueError, match="stride must be an integer >= 1, got 0"):
        ValidationPictures(stride=0)
