"""A training run's validation curve: one Markdown row per validation, read from its metrics.csv.

    python bench/val_curve.py RUN_DIR                  # the run directory of `pipkit train`
    python bench/val_curve.py RUN_DIR --keys det_mAP map_mAP minADE
    python bench/val_curve.py path/to/metrics.csv

RUN_DIR is searched for ``csv/version_*/metrics.csv`` (the newest version is read). Each row is one
validation: its step and epoch, the ``val/<key>`` values asked for, and the mean training loss of that
epoch (``train/loss_epoch``) where the epoch has ended. A key the run never logged is an error that
lists the keys it did log.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

from pipkit.errors import PipkitError

DEFAULT_KEYS = ("det_mAP", "map_mAP", "map_AP_divider", "map_AP_boundary", "map_AP_ped_crossing",
                "minADE", "minFDE", "EPA", "MR")


def find_metrics_csv(path: Path) -> Path:
    """``path`` itself when it is a file, else the newest ``csv/version_*/metrics.csv`` under it."""
    if path.is_file():
        return path
    if not path.is_dir():
        raise PipkitError(f"{path}: no such run directory or metrics.csv")
    found = sorted(path.glob("**/csv/version_*/metrics.csv"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise PipkitError(f"{path}: no csv/version_*/metrics.csv under it (was it trained with logger=csv?)")
    return found[-1]


def _number(text: str | None) -> float | None:
    return float(text) if text not in (None, "") else None


def val_rows(rows: list[dict[str, str]], keys: list[str]) -> list[dict[str, float | None]]:
    """One dict per row of ``rows`` that holds a validation: step, epoch, each ``val/<key>`` and the epoch's
    ``train/loss_epoch`` (None where that epoch has not ended). Unknown keys raise PipkitError."""
    logged = sorted({k[len("val/"):] for row in rows for k, v in row.items() if k.startswith("val/") and v})
    missing = [k for k in keys if k not in logged]
    if missing:
        raise PipkitError(f"the run logged no val/{missing[0]}; it logged: {', '.join(logged) or 'no validation'}")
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="run directory of `pipkit train`, or a metrics.csv")
    parser.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS), help="val/<key> columns")
    args = parser.parse_args()
    path = find_metrics_csv(args.run)
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    table = val_rows(rows, args.keys)
    columns = ["step", "epoch", *args.keys, "train_loss"]
    print(f"{path}: {len(table)} validations")
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for entry in table:
        cells = []
        for c in columns:
            v = entry[c]
            cells.append("-" if v is None or math.isnan(v) else f"{v:.0f}" if c in ("step", "epoch") else f"{v:.3f}")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    try:
        main()
    except PipkitError as exc:  # a wrong path or key: one line, no traceback
        raise SystemExit(f"val_curve: {exc}") from None
