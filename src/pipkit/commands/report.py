"""``pipkit report DIR`` (tabulate a ``pipkit train -m`` directory) and ``pipkit list [KIND]`` (the registry):
the two commands that take positional words and no Hydra config."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from pipkit.errors import PipkitError


def report(argv: Sequence[str]) -> None:
    """``pipkit report DIR``: the ablation table of a multirun directory, printed and written beside it."""
    from pipkit.metrics.report import write_ablation_report

    if len(argv) != 1 or argv[0].startswith("-"):
        raise PipkitError("usage: pipkit report DIR (a multirun directory of `pipkit train -m`)")
    path, table = write_ablation_report(argv[0])
    sys.stdout.write(table)
    sys.stdout.write(f"\nreport -> {path}\n")


def list_registry(argv: Sequence[str]) -> None:
    """``pipkit list [KIND]``: every registered component (or one kind's) with its module and source."""
    from rich.console import Console
    from rich.table import Table

    from pipkit import registry

    if len(argv) > 1 or any(a.startswith("-") for a in argv):
        raise PipkitError(f"usage: pipkit list [KIND]; kinds: {', '.join(registry.KINDS)}")
    kind = argv[0] if argv else None
    entries = registry.entries(kind)
    table = Table(title=f"pipkit registry{f' ({kind})' if kind else ''}")
    for column in ("kind", "name", "aliases", "module", "source"):
        table.add_column(column)
    for e in entries:
        table.add_row(e.kind, e.name, ", ".join(e.aliases), e.module, e.source)
    Console(width=160).print(table)
