"""What logging the training losses costs a step: Lightning's ``log`` per key, and the demo model's
training step with pipkit's logging against the same terms through Lightning's own
``log(on_step=True, on_epoch=True)``; two tables.

    python bench/bench_logging.py                 # 3 rounds of 40 demo steps each way, interleaved
    python bench/bench_logging.py --rounds 5 --steps 60

Part 1 times a one-layer model whose ``training_step`` logs 0 or N keys (1,000 steps each), so the
difference is Lightning's own cost per key. Part 2 runs ``trainer.fit`` on the demo config's module
over real synthetic-world batches (loaded once, before timing) with ``log_every_n_steps=10`` as the
demo has, the two ways in turn within each round so that a drifting machine hits both; a step's time
is the mean gap between consecutive ``on_train_batch_end`` calls after the first 5 steps.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import lightning as L
import torch
from lightning.pytorch.loggers import CSVLogger
from torch.utils.data import DataLoader, TensorDataset

from pipkit.bench import report_table
from pipkit.commands.build import build_datamodule, build_module
from pipkit.config import compose
from pipkit.training.module import PIPModule


class _KeyLogger(L.LightningModule):
    def __init__(self, num_keys: int) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(4, 1)
        self.num_keys = num_keys

    def training_step(self, batch, batch_idx):
        loss = self.layer(batch[0]).mean()
        if self.num_keys:
            self.log_dict({f"loss/k{j}": loss.detach() * j for j in range(self.num_keys)}, batch_size=2,
                          on_step=True, on_epoch=True)
        return loss

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.0)


class _LoggedByLightning(PIPModule):
    """Every training term through Lightning's own ``log(on_step=True, on_epoch=True)``."""

    def on_train_batch_end(self, outputs, batch, batch_idx) -> None:
        logged = {**outputs["losses"], "train/loss": outputs["losses"]["loss/total"]}
        self.log_dict(logged, batch_size=len(batch), on_step=True, on_epoch=True)

    def on_train_epoch_end(self) -> None:
        pass


class _StepClock(L.Callback):
    def __init__(self) -> None:
        self.ends: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.ends.append(time.perf_counter())


def _fit(module: L.LightningModule, loader, steps: int, log_every_n_steps: int, root: str) -> float:
    """Mean seconds a step over the steps after the first 5."""
    clock = _StepClock()
    trainer = L.Trainer(max_steps=steps, logger=CSVLogger(root), log_every_n_steps=log_every_n_steps,
                        callbacks=[clock], enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", num_sanity_val_steps=0, limit_val_batches=0)
    trainer.fit(module, train_dataloaders=loader)
    gaps = [b - a for a, b in zip(clock.ends[5:], clock.ends[6:], strict=False)]
    return statistics.fmean(gaps)


def per_key_cost(num_keys: int, root: str) -> None:
    loader = DataLoader(TensorDataset(torch.randn(2000, 4)), batch_size=2)
    ms = {n: 1e3 * _fit(_KeyLogger(n), loader, 1000, 10, root) for n in (0, num_keys)}
    report_table("a one-layer model logging N keys a step (1,000 steps)",
                 [{"keys_logged_a_step": n, "ms_a_step": value} for n, value in ms.items()],
                 note=f"Lightning's log: {(ms[num_keys] - ms[0]) / num_keys:.3f} ms a key")


def demo_steps(rounds: int, steps: int, overrides: list[str], root: str) -> None:
    cfg = compose("train", ["experiment=demo", "data.num_workers=0", *overrides])
    dm = build_datamodule(cfg)
    dm.setup("fit")
    loader = iter(dm.train_dataloader())
    batches = [next(loader) for _ in range(steps)]
    hparams = dict(build_module(cfg).hparams)
    ms: dict[str, list[float]] = {"pipkit (PIPModule)": [], "Lightning on_step+on_epoch": []}
    for r in range(rounds):
        for name, cls in (("pipkit (PIPModule)", PIPModule), ("Lightning on_step+on_epoch", _LoggedByLightning)):
            torch.manual_seed(0)
            module = cls(**hparams)
            ms[name].append(1e3 * _fit(module, DataLoader(batches, batch_size=None), steps,
                                       int(cfg.trainer.log_every_n_steps), f"{root}/{r}"))
    keys = len(module.criterion(module.model(batches[0]), batches[0]))
    rows = [{"logging": name, "ms_a_step_each_round": [round(v, 1) for v in values],
             "median_ms": statistics.median(values)} for name, values in ms.items()]
    report_table(f"demo config, {keys} loss keys, threads {torch.get_num_threads()}, {rounds} rounds x {steps} steps",
                 rows, {"median_ms": ".0f"})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--keys", type=int, default=25, help="keys logged a step in part 1")
    parser.add_argument("--override", action="append", default=[], help="extra config override (repeatable)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as root:
        per_key_cost(args.keys, root)
        demo_steps(args.rounds, args.steps, args.override, root)


if __name__ == "__main__":
    main()
