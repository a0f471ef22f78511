"""Generate the default synthetic demo world into a temp dir and print a table.

    python bench/bench_synth.py [--workers N] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from pipkit.bench import report_table
from pipkit.data.synth import SynthConfig, generate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    parser.add_argument("--keep", type=Path, default=None, help="write here and keep it")
    args = parser.parse_args()
    cfg = SynthConfig()
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    root = args.keep or tmp / "nuscenes"
    try:
        t0 = time.perf_counter()
        summary = generate(cfg, root, workers=args.workers, overwrite=True)
        wall = time.perf_counter() - t0
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    workers = args.workers if args.workers is not None else min(os.cpu_count() or 1, summary["scenes"])
    rows = [
        ("scenes", summary["scenes"]), ("train scenes", summary["train_scenes"]), ("val scenes", summary["val_scenes"]),
        ("key frames", summary["samples"]),
        ("images", summary["images"]), ("image size", f"{cfg.image_width}x{cfg.image_height}"),
        ("lidar sweeps", summary["lidar_sweeps"]),
        ("annotations", summary["annotations"]),
        ("instances", summary["instances"]),
        ("seconds (wall)", round(wall, 1)),
        ("workers", workers),
        ("MB on disk", round(summary["bytes"] / 1e6, 1)),
    ]
    rows += [(f"annotations: {name}", n) for name, n in summary["annotations_per_class"].items()]
    report_table("pipkit synth (default config)", [{"what": name, "value": value} for name, value in rows])


if __name__ == "__main__":
    main()
