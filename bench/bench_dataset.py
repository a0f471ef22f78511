"""Time to read one training item, with and without the BEV rotation (``data.bev_rotation``), and
with the turned ego (``data.bev_rotation.warp_images``: the images warped as well).

    python bench/bench_dataset.py                 # experiment=demo's data, 40 items, max_deg 30
    python bench/bench_dataset.py --items 100 --max-deg 45

Reads the same train items in one process (images decoded and resized, GT from the index) with
``bev_rotation`` off, with every item turned (share 1.0), and with every item turned and its
images warped, and prints a table of the median and mean milliseconds per item: the second row's
difference is almost all the map vectorized again, the third's the warp.
Nothing is trained or written.
"""

from __future__ import annotations

import argparse
import statistics
import time

from pipkit.bench import report_table
from pipkit.commands.build import build_datamodule
from pipkit.config import compose
from pipkit.data.dataset import NuScenesDataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--items", type=int, default=40)
    parser.add_argument("--max-deg", type=float, default=30.0)
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    cfg = compose("train", ["experiment=demo", "data.num_workers=0", *args.override])
    dm = build_datamodule(cfg, lightning=False)
    dm.setup("fit")
    rows = []
    turned = {"max_deg": args.max_deg}
    for label, rotation in (("off", None), (f"max_deg {args.max_deg:g}, share 1", turned),
                            (f"max_deg {args.max_deg:g}, share 1, warp_images", {**turned, "warp_images": True})):
        ds = NuScenesDataset(dm.index, "train", image_size=tuple(cfg.data.image_size), bev_rotation=rotation)
        ds[0]  # loads the map files once
        step = max(1, len(ds) // args.items)
        times = []
        for i in range(0, step * args.items, step):
            start = time.perf_counter()
            ds[i % len(ds)]
            times.append(1e3 * (time.perf_counter() - start))
        rows.append({"bev_rotation": label, "items": len(times), "median_ms": statistics.median(times),
                     "mean_ms": statistics.fmean(times)})
    report_table("one train item read in one process (images and GT)", rows, {"median_ms": ".1f", "mean_ms": ".1f"})


if __name__ == "__main__":
    main()
