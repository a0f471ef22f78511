"""The data pipeline without Lightning: (synthetic world ->) index cache -> datasets -> DataLoaders.

``prepare_data`` (local rank 0 only under DDP) writes what is shared on disk: the
synthetic world when ``synthetic`` is given, then the index cache. ``setup`` (every rank)
only loads the index, whose path every rank derives from the same config and files.
:class:`PIPData` holds it all and imports no Lightning, so the tool commands (``pipkit
prepare``, ``pipkit viz``) start fast; :class:`pipkit.data.datamodule.PIPDataModule` is the
same class as a ``LightningDataModule``.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import torch
from torch.utils.data import DataLoader, Sampler, Subset

from pipkit import registry
from pipkit.config import default_cache_dir
from pipkit.data.bev_rotation import BevRotation
from pipkit.data.index import Index, IndexConfig, Progress, build_index, index_path, load_index
from pipkit.data.lidar_depth import check_lidar_depth
from pipkit.data.sampling import SceneSampler, TurnedSampling, WeightedDistributedSampler
from pipkit.data.types import collate_samples
from pipkit.errors import ConfigError, DataError

WORKER_START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
"""How DataLoader workers start: from a fork server (a clean interpreter that preloads the data modules
and forks each worker), never by forking the training process itself. A forked worker inherits the
parent's threads and hooks, among them W&B's: its import hooks publish telemetry when a worker first
imports a library W&B watches (the nuScenes map API brings scikit-learn), which ends in W&B's
``ForkedError`` inside the worker. A fork-server worker holds no W&B state, whatever it imports; the
cost is that the dataset is pickled to each worker once (the workers persist), so a plugin's dataset
class must live in an importable module, not in ``__main__`` or a notebook. Windows has no fork server
and spawns."""

WORKER_PRELOAD = ["pipkit.data.source", "pipkit.data.dataset"]
"""Imported once by the fork server, so that each worker starts as a fork of it instead of re-importing torch."""


def worker_context() -> multiprocessing.context.BaseContext:
    """The multiprocessing context of the DataLoader workers (:data:`WORKER_START_METHOD`)."""
    ctx = torch.multiprocessing.get_context(WORKER_START_METHOD)
    if WORKER_START_METHOD == "forkserver":
        ctx.set_forkserver_preload(WORKER_PRELOAD)
    return ctx


def _worker_init(worker_id: int) -> None:
    """One thread per DataLoader worker: the workers are the parallelism."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


class PIPData:
    """Train / val DataLoaders of Batches for the PIP model (Lightning's hooks, without Lightning).

    Args:
        dataset: registry name of the dataset (``nuscenes``), or a mapping with ``name`` and
            extra dataset arguments.
        root: nuScenes-format root; must be empty when ``synthetic`` is given.
        version, num_history_frames, history_stride, num_future_steps, map_range_m, map_num_points: the
            :class:`~pipkit.data.index.IndexConfig` fields.
        cache_dir: where index caches (and synthetic worlds) are written; None: :func:`~pipkit.config.default_cache_dir`.
        image_size: ``(H, W)`` of the network input images.
        batch_size, num_workers: DataLoader settings; workers persist when > 0.
        photometric_aug: colour jitter on the training split only.
        bev_rotation: turn training samples' ego frame by a yaw (``max_deg``, ``share``:
            :class:`~pipkit.data.bev_rotation.BevRotation`; None: off); training split only.
        turned_sampling: draw training frames on turned roads more often (``min_deg``, ``weight``:
            :class:`~pipkit.data.sampling.TurnedSampling`; None or weight 1: the usual shuffle).
        lidar_depth: every split's samples also hold ``gt_depth_uvd``, their LIDAR_TOP points' pixels and
            depths (:mod:`pipkit.data.lidar_depth`), for an encoder's depth supervision.
        synthetic: a ``SynthConfig`` mapping; the world is generated into
            ``cache_dir/synth-<key>`` on first use and used as the root.
        seed: base seed of the photometric jitter and of ``turned_sampling``'s draws.
        train_split, val_split: split names in the index.
        pin_memory: DataLoader ``pin_memory``.
        val_every_n: ``val_dataloader`` (the fit loop's validation) reads every n-th val sample
            from the first, so a bounded validation spans every scene instead of the first
            ones; :meth:`dataloader` (eval, predict) reads them all.
    """

    def __init__(
        self,
        dataset: str | Mapping[str, Any] = "nuscenes",
        root: str | None = None,
        version: str = "v1.0-trainval",
        num_history_frames: int = 3,
        history_stride: int = 1,
        num_future_steps: int = 12,
        map_range_m: Sequence[float] = (-30.0, 30.0, -15.0, 15.0),
        map_num_points: int = 20,
        cache_dir: str | None = None,
        image_size: Sequence[int] = (192, 352),
        batch_size: int = 1,
        num_workers: int = 0,
        photometric_aug: bool = False,
        bev_rotation: Mapping[str, float] | BevRotation | None = None,
        turned_sampling: Mapping[str, float] | TurnedSampling | None = None,
        lidar_depth: bool = False,
        synthetic: Mapping[str, Any] | None = None,
        seed: int = 0,
        train_split: str = "train",
        val_split: str = "val",
        pin_memory: bool = False,
        val_every_n: int = 1,
    ) -> None:
        super().__init__()
        if synthetic is None and not root:
            raise ConfigError("data.root is required (or data.synthetic for a generated world)")
        if synthetic is not None and root:
            raise ConfigError(
                f"data.root={root} would be ignored: data.synthetic generates the world it reads; for a "
                "nuScenes-format root write data=nuscenes data.root=..., for the generated world leave data.root null"
            )
        self.dataset_cfg = {"name": dataset} if isinstance(dataset, str) else dict(dataset)
        self.root = root
        self.version = version
        self.index_params = {
            "num_history_frames": num_history_frames,
            "history_stride": history_stride,
            "num_future_steps": num_future_steps,
            "map_range_m": tuple(map_range_m),
            "map_num_points": map_num_points,
        }
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
        self.image_size = tuple(int(v) for v in image_size)
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.photometric_aug = bool(photometric_aug)
        self.bev_rotation = BevRotation.from_config(bev_rotation)
        self.turned_sampling = TurnedSampling.from_config(turned_sampling)
        self.lidar_depth = check_lidar_depth(lidar_depth)
        self.synthetic = dict(synthetic) if synthetic is not None else None
        self.seed = int(seed)
        self.train_split, self.val_split = train_split, val_split
        self.pin_memory = bool(pin_memory)
        if not (isinstance(val_every_n, int) and not isinstance(val_every_n, bool) and val_every_n >= 1):
            raise ConfigError(f"data.val_every_n must be an integer >= 1, got {val_every_n}")
        self.val_every_n = val_every_n
        self.prepare_stats: dict[str, Any] | None = None
        self.force_rebuild = False
        """prepare_data rebuilds the index even if a valid cache exists (``pipkit prepare force=true``)."""
        self.progress: Progress | None = None
        """``progress(done, total)`` while prepare_data builds an index (the CLI sets it)."""
        self.index: Index | None = None
        self.datasets: dict[str, Any] = {}
        if self.batch_size < 1 or self.num_workers < 0:
            raise ConfigError(
                f"batch_size must be >= 1 and num_workers >= 0, got {batch_size}, {num_workers}"
            )

    # --------------------------------------------------------------- roots and index
    def _synth_config(self):
        from pipkit.data.synth import SynthConfig

        return SynthConfig.from_dict(self.synthetic)

    def synthetic_root(self) -> Path:
        """``cache_dir/synth-<SynthConfig.cache_key()>``."""
        return self._synth_config().cache_root(self.cache_dir)

    def _ensure_synthetic(self) -> Path:
        """Generate the synthetic world unless it is there already; returns its root.

        ``generate`` itself reuses a complete world of the same config and writes a new one
        into a hidden sibling that is renamed into place, so an interrupted run leaves
        nothing half-written.
        """
        from pipkit.data.synth import MARKER_NAME, generate

        root = self.synthetic_root()
        if not (root / MARKER_NAME).is_file():
            generate(self._synth_config(), root)
        return root

    def index_config(self, root: str | Path | None = None) -> IndexConfig:
        """The IndexConfig of this module (root: the synthetic root when synthetic)."""
        if root is None:
            root = self.synthetic_root() if self.synthetic is not None else self.root
        return IndexConfig(root=str(root), version=self.version, **self.index_params)

    def prepare_data(self) -> None:
        """Generate the synthetic world if asked, then build (or reuse) the index cache."""
        root = self._ensure_synthetic() if self.synthetic is not None else self.root
        _, self.prepare_stats = build_index(
            self.index_config(root), self.cache_dir, force=self.force_rebuild, progress=self.progress
        )

    def setup(self, stage: str | None = None) -> None:
        """Load the index (building it first if prepare_data was skipped) and the datasets."""
        path = index_path(self.index_config(), self.cache_dir)
        if not path.is_file():
            self.prepare_data()
            path = index_path(self.index_config(), self.cache_dir)  # the files may be new
        self.index = load_index(path)
        self.datasets = {
            self.train_split: self._dataset(self.train_split, self.photometric_aug, self.bev_rotation),
            self.val_split: self._dataset(self.val_split, False, None),
        }

    def _dataset(self, split: str, photometric_aug: bool, bev_rotation: BevRotation | None):
        if self.index is not None and split in self.index.splits and not self.index.splits[split]:
            skipped = self.index.stats.get("skipped", {}) if isinstance(self.index.stats, dict) else {}
            raise DataError(
                f"{self.index.root}: split '{split}' has no usable samples (skipped: {skipped or 'none'}); "
                "check the camera files and `pipkit prepare`'s counts"
            )
        return registry.build(
            "dataset",
            self.dataset_cfg,
            index=self.index,
            split=split,
            image_size=self.image_size,
            photometric_aug=photometric_aug,
            bev_rotation=bev_rotation,
            seed=self.seed,
            **({"lidar_depth": True} if self.lidar_depth else {}),
        )

    # ------------------------------------------------------------------ dataloaders
    def dataloader(
        self, split: str, shuffle: bool, every_n: int = 1, sampler: Sampler | None = None,
        batch_size: int | None = None,
    ) -> DataLoader:
        """A DataLoader of Batches over ``split`` (set up first), or over its samples 0, n, 2n, ...;
        ``sampler`` (over the whole split; then ``shuffle`` must be False) draws the items instead;
        ``batch_size`` None: ``data.batch_size``."""
        dataset = self._split_dataset(split)
        if every_n > 1:
            dataset = Subset(dataset, range(0, len(dataset), every_n))
        workers = self.num_workers
        return DataLoader(
            dataset,
            batch_size=self.batch_size if batch_size is None else int(batch_size),
            shuffle=shuffle,
            sampler=sampler,
            num_workers=workers,
            collate_fn=collate_samples,
            persistent_workers=workers > 0,
            worker_init_fn=_worker_init if workers > 0 else None,
            multiprocessing_context=worker_context() if workers > 0 else None,
            pin_memory=self.pin_memory,
        )

    def _split_dataset(self, split: str):
        if split not in self.datasets:
            if self.index is None:
                raise RuntimeError("call setup() before asking for a dataloader")
            self.datasets[split] = self._dataset(split, False, None)
        return self.datasets[split]

    def inference_dataloader(self, split: str, streaming: bool) -> DataLoader:
        """The loader of ``pipkit eval`` / ``predict``: this rank's whole scenes in time order
        (:class:`~pipkit.data.sampling.SceneSampler`; under DDP the trainer must keep it:
        ``use_distributed_sampler=False``), in batches of 1 when ``streaming`` (each frame then reads the
        previous one's BEV, see :class:`pipkit.training.streaming.StreamMemory`), else of ``data.batch_size``."""
        dataset = self._split_dataset(split)
        records = getattr(dataset, "records", None)
        if records is None or len(records) != len(dataset):
            records = self.index.split(split)
        if len(records) != len(dataset):
            raise DataError(f"split '{split}': the dataset holds {len(dataset)} items, its index {len(records)}")
        sampler = SceneSampler([r["scene_name"] for r in records], [r["timestamp_us"] for r in records])
        return self.dataloader(split, shuffle=False, sampler=sampler, batch_size=1 if streaming else None)

    def train_sampler(self) -> WeightedDistributedSampler | None:
        """The train split's weighted sampler when ``turned_sampling`` is on (set up first), else None.
        Built when asked, so under DDP it reads the process group's world size and rank."""
        if not self.turned_sampling.enabled:
            return None
        if self.index is None:
            raise RuntimeError("call setup() before asking for a sampler")
        weights = self.turned_sampling.frame_weights(self.index.split(self.train_split))
        return WeightedDistributedSampler(self.datasets[self.train_split], weights, seed=self.seed)

    def train_dataloader(self) -> DataLoader:
        sampler = self.train_sampler()
        return self.dataloader(self.train_split, shuffle=sampler is None, sampler=sampler)

    def val_dataloader(self) -> DataLoader:
        return self.dataloader(self.val_split, shuffle=False, every_n=self.val_every_n)
