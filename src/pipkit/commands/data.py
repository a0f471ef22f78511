"""``pipkit synth`` (write a synthetic world) and ``pipkit prepare`` (build the index cache of a dataset root)."""

from __future__ import annotations

import json
import time
from typing import Any

from omegaconf import DictConfig

from pipkit.commands.build import build_datamodule
from pipkit.commands.common import container
from pipkit.commands.preflight import check_output_path


def synth(cfg: DictConfig) -> None:
    """``pipkit synth``: write a synthetic world to ``root`` (default: data=synthetic's cache dir)."""
    from rich.console import Console
    from rich.table import Table

    from pipkit.data.synth import SynthConfig, generate

    params = dict(container(cfg.data.synthetic) or {})
    params["seed"] = cfg.seed
    synth_cfg = SynthConfig.from_dict(params)
    root = check_output_path(cfg.root, "root") if cfg.root else synth_cfg.cache_root(cfg.paths.cache_dir)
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
    dm = build_datamodule(cfg, lightning=False)
    if cfg.force:
        dm.force_rebuild = True
    dm.prepare_data()
    print(json.dumps(dm.prepare_stats, sort_keys=False))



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

