"""Which samples of a split the pictures show.

At a scene's first key frames the history is padding: the loader repeats the earliest real
frame (``meta["history_valid"]`` is False there). A model that reads motion from its history
(the demo's cost-volume velocity, the track to the previous frame's detections) has no motion
input on those samples, so they show it at its worst. On the default synthetic world the val
split's first 4 samples (``first``) are all of that kind (the first 4 key frames of one scene,
with the demo's 3 frames 1 s apart), while 216 of its 240 samples have a full history.

``spread`` (the default) takes the samples whose history is all real, evenly spaced over the
split, so the pictures span its scenes; where fewer than asked have a full history, the others
fill up in split order.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from pipkit.validation import check_choice


def first_samples(complete_history: Sequence[bool], num: int) -> list[int]:
    """The first ``num`` indices of the split, whatever their history."""
    return list(range(min(max(int(num), 0), len(complete_history))))


def spread_samples(complete_history: Sequence[bool], num: int) -> list[int]:
    """``num`` sample indices (ascending, distinct): those with ``complete_history[i]`` evenly spaced
    over them (the first and the last of them included), then, if too few, the others in order.

    Args:
        complete_history: ``[N]`` per sample of the split, whether every history frame is real.
        num: how many to pick (at most N are).
    """
    num = min(max(int(num), 0), len(complete_history))
    if num == 0:
        return []
    full = [i for i, ok in enumerate(complete_history) if ok]
    if len(full) < num:
        rest = [i for i, ok in enumerate(complete_history) if not ok]
        return sorted(full + rest[: num - len(full)])
    # floor(x + 0.5): positions at least 1 apart round to distinct integers
    positions = np.floor(np.linspace(0, len(full) - 1, num) + 0.5).astype(int)
    return [full[p] for p in positions]


PICTURE_SAMPLES: dict[str, Callable[[Sequence[bool], int], list[int]]] = {
    "first": first_samples,
    "spread": spread_samples,
}
"""``picture_samples`` option -> the rule that picks the pictured sample indices."""


def picture_samples(rule: str, complete_history: Sequence[bool], num: int) -> list[int]:
    """The indices that ``rule`` (a key of :data:`PICTURE_SAMPLES`) picks; an unknown rule is a
    ValueError naming the options."""
    check_choice("picture_samples", rule, PICTURE_SAMPLES)
    return PICTURE_SAMPLES[rule](complete_history, num)


__all__ = ["PICTURE_SAMPLES", "first_samples", "picture_samples", "spread_samples"]
