"""What each CLI command does with its composed config (see :mod:`pipkit.cli`)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pipkit.errors import ConfigError, PipkitError


def _container(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def build_datamodule(cfg: DictConfig):
    """The PIPDataModule described by ``cfg.data`` (caches under ``cfg.paths.cache_dir``)."""
    from pipkit.data.datamodule import PIPDataModule

    data = _container(cfg.data)
    return PIPDataModule(
        dataset=data["name"],
        root=data.get("root"),
        version=data["version"],
        num_history_frames=data["num_history_frames"],
        num_future_steps=data["num_future_steps"],
        map_range_m=data["map_range_m"],
        map_num_points=data["map_num_points"],
        cache_dir=str(cfg.paths.cache_dir),
        image_size=data["image_size"],
        batch_size=data["batch_size"],
        num_workers=data["num_workers"],
        photometric_aug=data["photometric_aug"],
        synthetic=data.get("synthetic"),
    )


def synth(cfg: DictConfig) -> None:
    """``pipkit synth``: write a synthetic world to ``root`` (default: data=synthetic's cache dir)."""
    from rich.console import Console
    from rich.table import Table

    from pipkit.data.synth import SynthConfig, generate

    params = dict(_container(cfg.data.synthetic) or {})
    params["seed"] = cfg.seed
    synth_cfg = SynthConfig.from_dict(params)
    root = Path(cfg.root).expanduser() if cfg.root else Path(cfg.paths.cache_dir).expanduser() / (
        f"synth-{synth_cfg.cache_key()}"
    )
    console = Console(stderr=True)
    start = time.perf_counter()
    with _progress(console, "synth: scenes") as advance:
        summary = generate(synth_cfg, root, overwrite=bool(cfg.overwrite), workers=cfg.workers, progress=advance)
    table = Table(title=f"synthetic world at {root}")
    table.add_column("what")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        table.add_row(str(key), _short(value))
    table.add_row("wall time (s)", f"{time.perf_counter() - start:.1f}")
    Console().print(table)


def prepare(cfg: DictConfig) -> None:
    """``pipkit prepare``: build (or reuse) the index cache; the last line is one JSON object."""
    dm = build_datamodule(cfg)
    if cfg.force:
        dm.force_rebuild = True
    dm.prepare_data()
    print(json.dumps(dm.prepare_stats, sort_keys=False))


def viz(cfg: DictConfig) -> None:
    """``pipkit viz sample``: the GT picture of one sample as a PNG."""
    from pipkit.viz.gt import render_sample_gt, write_png

    dm = build_datamodule(cfg)
    dm.setup()
    if cfg.split not in dm.datasets:
        dm.datasets[cfg.split] = dm._dataset(cfg.split, False)
    dataset = dm.datasets[cfg.split]
    item = _sample_position(dataset, cfg)
    sample = dataset[item]
    out = Path(cfg.out) if cfg.out else Path("viz") / f"{cfg.what}_{sample.meta['sample_token']}.png"
    path = write_png(out, render_sample_gt(sample))
    print(path)


def _sample_position(dataset, cfg: DictConfig) -> int:
    if cfg.token:
        tokens = [rec["sample_token"] for rec in dataset.records]
        if cfg.token not in tokens:
            raise PipkitError(f"token={cfg.token}: no such sample in split '{cfg.split}'")
        return tokens.index(cfg.token)
    if not 0 <= int(cfg.index) < len(dataset):
        raise ConfigError(f"index={cfg.index} is out of range: split '{cfg.split}' has {len(dataset)} samples")
    return int(cfg.index)


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.2f}"
    if isinstance(value, dict):
        return ", ".join(f"{k}={v}" for k, v in value.items())
    return str(value)


class _progress:
    """A rich progress bar whose ``advance(done, total)`` callback suits generate()/build_index()."""

    def __init__(self, console, label: str) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(
            TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console, transient=True
        )
        self.task = None

    def __enter__(self):
        self.progress.start()

        def advance(done: int, total: int) -> None:
            if self.task is None:
                self.task = self.progress.add_task("", total=total)
            self.progress.update(self.task, completed=done, total=total)

        return advance

    def __exit__(self, *exc) -> None:
        self.progress.stop()
