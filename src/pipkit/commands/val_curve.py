"""``pipkit val-curve run=RUN_DIR``: a training run's validation curve, one Markdown row per validation.

``run`` is a run directory of ``pipkit train`` (searched for ``csv/version_*/metrics.csv``, the newest
is read) or a ``metrics.csv`` itself. Each row is one validation: its step and epoch, the
``val/<key>`` values of ``keys``, and the mean training loss of that epoch (``train/loss_epoch``) where
the epoch has ended. A key the run never logged is a one-line error that lists the keys it did log.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from omegaconf import DictConfig

from pipkit.errors import ConfigError, PipkitError


def find_metrics_csv(path: Path) -> Path:
    """``path`` itself when it is a file, else the newest ``csv/version_*/metrics.csv`` under it."""
    if path.is_file():
        return path
    if not path.is_dir():
        raise PipkitError(f"run={path}: no such run directory or metrics.csv")
    found = sorted(path.glob("**/csv/version_*/metrics.csv"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise PipkitError(f"run={path}: no csv/version_*/metrics.csv under it (was it trained with logger=csv?)")
    return found[-1]


def _number(text: str | None) -> float | None:
    return float(text) if text not in (None, "") else None


def val_rows(rows: list[dict[str, str]], keys: list[str]) -> list[dict[str, float | None]]:
    """One dict per row of ``rows`` (a metrics.csv) that holds a validation: ``step``, ``epoch``, each key of
    ``keys`` (its ``val/<key>``) and the epoch's ``train_loss`` (None where that epoch has not ended).
    A key the run never logged raises PipkitError naming the keys it did log."""
    logged = sorted({k[len("val/"):] for row in rows for k, v in row.items() if k.startswith("val/") and v})
    missing = [k for k in keys if k not in logged]
    if missing:
        raise PipkitError(f"keys: the run logged no val/{missing[0]}; it logged: {', '.join(logged) or 'no validation'}")
    train_loss = {row["epoch"]: _number(row.get("train/loss_epoch")) for row in rows if row.get("train/loss_epoch")}
    out = []
    for row in rows:
        if not any(row.get(f"val/{k}") for k in keys):
            continue
        entry: dict[str, float | None] = {"step": _number(row["step"]), "epoch": _number(row["epoch"])}
        entry.update({k: _number(row.get(f"val/{k}")) for k in keys})
        entry["train_loss"] = train_loss.get(row["epoch"])
        out.append(entry)
    return out


def markdown(table: list[dict[str, float | None]], keys: list[str]) -> str:
    """:func:`val_rows` as a Markdown table (``-`` for a missing or NaN value)."""
    columns = ["step", "epoch", *keys, "train_loss"]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for entry in table:
        cells = []
        for c in columns:
            v = entry[c]
            cells.append("-" if v is None or math.isnan(v) else f"{v:.0f}" if c in ("step", "epoch") else f"{v:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def val_curve(cfg: DictConfig) -> None:
    """``pipkit val-curve run=DIR [keys=[det_mAP,minADE]]``: see the module docstring."""
    keys = [str(k) for k in cfg["keys"] or []]  # cfg.keys is DictConfig.keys()
    if not keys:
        raise ConfigError("keys must name at least one val/<key> column, e.g. keys=[det_mAP,minADE]")
    path = find_metrics_csv(Path(str(cfg.run)).expanduser())
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    table = val_rows(rows, keys)
    print(f"{path}: {len(table)} validations")
    print(markdown(table, keys))
