"""Drawing train frames by their road angle: frames on turned roads drawn more often.

A frame's road angle is the length-weighted mean angle of its GT dividers' segments to the
nearest ego axis (:func:`road_off_axis_deg`: 0 deg along x or y, 45 deg diagonal). Where the
world's streets are laid out on axes, as in the synthetic world, the frames past 20 deg are the
ones where the ego turns at a junction: 5 % of the default world's train frames and 18 % of its
val frames (``bench/road_angles.py``). :class:`TurnedSampling` (the ``data.turned_sampling``
node) gives these frames ``weight`` times the draw probability of the others; the epoch keeps its
length, drawn with replacement.

:class:`WeightedDistributedSampler` draws such an epoch the same way on every rank: each rank
draws the same ``total_size`` indices from one generator seeded by (``seed``, epoch) and keeps
every ``num_replicas``-th from its rank, so the ranks' shares are disjoint slices of one draw
whatever the world size. It is a ``DistributedSampler``, so Lightning leaves it in place under
DDP instead of wrapping it, and calls its ``set_epoch`` every epoch.

:class:`SceneSampler` is the inference loaders' (``pipkit eval`` / ``predict``): each rank gets whole
scenes, each in time order, so that streaming inference never starts a rank mid-scene without the
previous frame's BEV; the split is covered exactly once (no padding repeats, unlike
``DistributedSampler``), so the ranks' sample counts may differ.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler, Sampler

from pipkit.config import dataclass_from_node, is_finite_number
from pipkit.data.classes import MAP_CLASS_INDEX
from pipkit.errors import ConfigError


def road_off_axis_deg(map_pts: np.ndarray, map_labels: np.ndarray) -> float:
    """Length-weighted mean angle (deg, in [0, 45]) of the dividers' segments to the nearest ego
    axis, or NaN without a divider (or with only zero-length ones).

    Args:
        map_pts: ``(K_m, N_P, 2)`` GT map points in the ego frame (m).
        map_labels: ``(K_m,)`` map class indices (:data:`pipkit.data.classes.MAP_CLASS_INDEX`).
    """
    lines = np.asarray(map_pts)[np.asarray(map_labels) == MAP_CLASS_INDEX["divider"]]
    if len(lines) == 0:
        return float("nan")
    seg = np.diff(lines, axis=1).reshape(-1, 2)
    length_m = np.linalg.norm(seg, axis=1)
    if length_m.sum() <= 0:
        return float("nan")
    angle = np.mod(np.arctan2(seg[:, 1], seg[:, 0]), math.pi / 2)
    angle = np.minimum(angle, math.pi / 2 - angle)
    return math.degrees(float((angle * length_m).sum() / length_m.sum()))


@dataclass(frozen=True)
class TurnedSampling:
    """Train frames whose road angle is at least ``min_deg`` are drawn ``weight`` times as often
    as the others (``weight`` 1: off, the usual shuffle). A frame without a divider counts as
    not turned. A bad field is a ConfigError naming ``data.turned_sampling.<field>``."""

    min_deg: float = 20.0
    weight: float = 1.0

    def __post_init__(self) -> None:
        if not (is_finite_number(self.min_deg) and 0.0 <= self.min_deg <= 45.0):
            raise ConfigError(f"data.turned_sampling.min_deg must be a number in [0, 45], got {self.min_deg!r}")
        if not (is_finite_number(self.weight) and self.weight > 0.0):
            raise ConfigError(f"data.turned_sampling.weight must be a finite number > 0, got {self.weight!r}")
        object.__setattr__(self, "min_deg", float(self.min_deg))
        object.__setattr__(self, "weight", float(self.weight))

    @classmethod
    def from_config(cls, value: TurnedSampling | Mapping[str, Any] | None) -> TurnedSampling:
        """From a mapping of the fields (the ``data.turned_sampling`` node), an instance or None (off)."""
        return dataclass_from_node(cls, value, "data.turned_sampling")

    @property
    def enabled(self) -> bool:
        return self.weight != 1.0

    def frame_weights(self, records: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """``(len(records),)`` float64 draw weights of index records (``gt_map_pts``, ``gt_map_labels``):
        ``weight`` where the road angle is at least ``min_deg``, else 1."""
        deg = np.array([road_off_axis_deg(r["gt_map_pts"], r["gt_map_labels"]) for r in records], dtype=np.float64)
        turned = np.nan_to_num(deg, nan=-1.0) >= self.min_deg
        return np.where(turned, self.weight, 1.0)


def _world() -> tuple[int, int]:
    """(world size, rank) of the default process group, or (1, 0) without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), dist.get_rank()
    return 1, 0


class WeightedDistributedSampler(DistributedSampler):
    """Each epoch, ``len(weights)`` indices (rounded up to a multiple of the world size) drawn with
    replacement in proportion to ``weights``, split between the ranks.

    Args:
        dataset: the sized dataset the indices address (``len(dataset) == len(weights)``).
        weights: ``(N,)`` non-negative draw weights, not all zero.
        num_replicas, rank: the world size and this rank; None: from the default process group
            (1 and 0 without one).
        seed: the draw of epoch e is seeded by ``seed + e`` (``set_epoch``), the same on every rank.
    """

    def __init__(
        self,
        dataset: Any,
        weights: Sequence[float] | np.ndarray,
        num_replicas: int | None = None,
        rank: int | None = None,
        seed: int = 0,
    ) -> None:
        world, own = _world()
        super().__init__(dataset, num_replicas=world if num_replicas is None else num_replicas,
                         rank=own if rank is None else rank, shuffle=True, seed=seed, drop_last=False)
        self.weights = torch.as_tensor(np.asarray(weights, dtype=np.float64))
        if self.weights.shape != (len(dataset),):
            raise ValueError(f"weights has shape {tuple(self.weights.shape)}, the dataset {len(dataset)} items")
        if not bool(torch.isfinite(self.weights).all()) or bool((self.weights < 0).any()) or float(self.weights.sum()) <= 0:
            raise ValueError("weights must be finite, non-negative and not all zero")

    def __iter__(self) -> Iterator[int]:
        gen = torch.Generator()
        gen.manual_seed(self.seed + self.epoch)
        drawn = torch.multinomial(self.weights, self.total_size, replacement=True, generator=gen)
        return iter(drawn[self.rank:self.total_size:self.num_replicas].tolist())


class SceneSampler(Sampler[int]):
    """This rank's share of a split: whole scenes, each in time order.

    Scenes go to ranks largest first, each to the rank with the fewest samples so far (ties: the lowest
    rank), which balances the ranks' sample counts within one scene's length; a rank then walks its scenes
    in the order they first appear in the split, each scene's samples by timestamp. Every sample is given
    to exactly one rank; the counts may differ between ranks (the metrics' sum states add them up). With
    one process it is the whole split in scene and time order. Where the split has fewer scenes than there
    are ranks, the longest scenes are cut into time-contiguous halves until every rank gets a piece (a
    rank with no sample would leave the others waiting at the epoch's end): the first frame of a later
    piece then finds no state to stream from and recomputes its window.

    Args:
        scene_names: ``[N]`` each item's scene.
        timestamps_us: ``[N]`` each item's timestamp (µs), the order within a scene.
        num_replicas, rank: the world size and this rank; None: from the default process group (1 and 0
            without one).
    """

    def __init__(
        self,
        scene_names: Sequence[str],
        timestamps_us: Sequence[int],
        num_replicas: int | None = None,
        rank: int | None = None,
    ) -> None:
        if len(scene_names) != len(timestamps_us):
            raise ValueError(f"{len(scene_names)} scene names but {len(timestamps_us)} timestamps")
        scenes: dict[str, list[int]] = {}
        for i, name in enumerate(scene_names):
            scenes.setdefault(str(name), []).append(i)
        # the scenes' time-sorted indices, in order of first appearance: the walking order
        self.scenes = [sorted(idx, key=lambda j: (int(timestamps_us[j]), j)) for idx in scenes.values()]
        self._num_replicas, self._rank = num_replicas, rank
        if num_replicas is not None and rank is not None and not 0 <= int(rank) < int(num_replicas):
            raise ValueError(f"rank {rank} is not in [0, {num_replicas})")

    @property
    def num_replicas(self) -> int:
        """The world size: the one given, else the default process group's when read (the trainer starts
        the group after the loader is built, so it is read when the loader is iterated)."""
        return _world()[0] if self._num_replicas is None else int(self._num_replicas)

    @property
    def rank(self) -> int:
        return _world()[1] if self._rank is None else int(self._rank)

    @property
    def indices(self) -> list[int]:
        """This rank's items in walking order."""
        world, rank = self.num_replicas, self.rank
        if not 0 <= rank < world:
            raise ValueError(f"rank {rank} is not in [0, {world})")
        pieces = list(self.scenes)
        while 0 < len(pieces) < world and max(len(p) for p in pieces) > 1:
            k = max(range(len(pieces)), key=lambda n: (len(pieces[n]), -n))
            items = pieces.pop(k)
            pieces[k:k] = [items[: len(items) // 2], items[len(items) // 2:]]
        loads = [0] * world
        owner: dict[int, int] = {}
        for n in sorted(range(len(pieces)), key=lambda n: (-len(pieces[n]), n)):
            owner[n] = min(range(world), key=lambda r: (loads[r], r))
            loads[owner[n]] += len(pieces[n])
        return [i for n, items in enumerate(pieces) if owner[n] == rank for i in items]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


__all__ = ["SceneSampler", "TurnedSampling", "WeightedDistributedSampler", "road_off_axis_deg"]
