"""The ``pipkit`` command line.

``pipkit <command> [hydra overrides] [-m]``: every command that does work composes its
Hydra config (``conf/<command>.yaml``) with the overrides, validates them before anything
runs, and runs once, or once per combination with ``-m`` (multirun). ``pipkit list`` and
``pipkit --help`` need no config.

A user mistake prints one line, ``pipkit: error: <what, naming the file, key or option>``,
and exits with status 2.
"""

from __future__ import annotations

import difflib
import importlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pipkit.errors import PipkitError

EXIT_USER_ERROR = 2


@dataclass(frozen=True)
class Command:
    """A subcommand: its config name, the task run with the composed config, a summary."""

    config_name: str | None
    run: Callable
    summary: str
    argv_hook: Callable[[list[str]], list[str]] | None = None
    """Turns the command's own positional words into overrides (``viz sample`` -> ``what=sample``)."""


def _hydra_task(module: str, name: str) -> Callable:
    """The task ``pipkit.commands.<module>.<name>``, imported when it runs, so that `pipkit --help` and
    `pipkit list` stay fast and a mistake in the overrides is named before the heavy imports."""

    def task(cfg) -> None:
        getattr(importlib.import_module(f"pipkit.commands.{module}"), name)(cfg)

    task.__name__ = name
    task.__module__ = f"pipkit.commands.{module}"
    return task


def _positional(name: str) -> Callable:
    """The command ``pipkit.commands.report.<name>`` of a command without a config (its words as they are)."""

    def run(argv: Sequence[str]) -> None:
        getattr(importlib.import_module("pipkit.commands.report"), name)(argv)

    return run


COMMANDS: dict[str, Command] = {
    "train": Command("train", _hydra_task("train", "train"), "train a model: `pipkit train experiment=demo`"),
    "predict": Command("predict", _hydra_task("predict", "predict"), "write per-sample predictions: ckpt_path=PATH"),
    "eval": Command("eval", _hydra_task("evaluate", "evaluate"),
                    "score a split, write metrics.json + .md: ckpt_path=PATH"),
    "synth": Command("synth", _hydra_task("data", "synth"), "write a synthetic nuScenes-format world (root=DIR seed=N)"),
    "prepare": Command("prepare", _hydra_task("data", "prepare"), "read a nuScenes-format root once and cache its index"),
    "viz": Command(
        "viz", _hydra_task("viz", "viz"), "draw a sample's GT: `pipkit viz sample [split=val index=0]`; "
        "also pred|attention|modes ckpt_path=PATH, scene [format=mp4|gif]", lambda a: _viz_mode(a)
    ),
    "bench": Command("bench", _hydra_task("bench", "bench"),
                     "per-stage inference latency: `pipkit bench experiment=demo`"),
    "list": Command(None, _positional("list_registry"), "print the registry: `pipkit list [KIND]`"),
    "report": Command(None, _positional("report"), "tabulate a `pipkit train -m` directory: `pipkit report DIR`"),
    "anchors": Command("anchors", _hydra_task("anchors", "anchors"),
                       "endpoint anchors for loss.motion.assignment=anchor: [k=6 split=train symmetry=rot4]"),
    "diagnose-agents": Command("diagnose_agents", _hydra_task("diagnose_agents", "diagnose_agents"),
                               "what a checkpoint perceives of each agent: ckpt_path=PATH [samples=40]"),
    "diagnose-map": Command("diagnose_map", _hydra_task("diagnose_map", "diagnose_map"),
                            "a checkpoint's map against the GT: ckpt_path=PATH [turned_deg=20]"),
    "val-curve": Command("val_curve", _hydra_task("val_curve", "val_curve"),
                         "a run's validation curve from its metrics.csv: run=RUN_DIR [keys=[...]]"),
}

VIZ_MODES = ("sample", "pred", "attention", "modes", "scene")


def _usage() -> str:
    rows = "\n".join(f"  {name:<15} {cmd.summary}" for name, cmd in COMMANDS.items())
    return (
        "usage: pipkit <command> [key=value ...] [group=option ...] [-m]\n\n"
        f"commands:\n{rows}\n\n"
        "Hydra flags work after the command: --cfg job (print the config), -m (multirun), --help.\n"
        "Examples:\n"
        "  pipkit synth root=/tmp/world seed=3\n"
        "  pipkit prepare data=nuscenes data.root=/data/nuscenes data.version=v1.0-mini\n"
        "  pipkit list traj_decoder\n"
    )


def run_hydra_command(name: str, argv: Sequence[str]) -> None:
    """Validate ``argv``'s overrides for command ``name``, then run it through Hydra."""
    from hydra._internal.utils import _run_hydra, get_args_parser

    from pipkit import config, registry

    command = COMMANDS[name]
    argv = list(argv)
    if command.argv_hook is not None:
        argv = command.argv_hook(argv)
    extra = config.searchpath_override(registry.config_dirs())
    parser = get_args_parser()
    args = parser.parse_args(extra + argv)
    if args.multirun and (args.cfg or args.info):
        raise PipkitError("--cfg / --info print one composed config: drop -m (and give one value per sweep key)")
    if not (args.help or args.hydra_help or args.info or args.shell_completion):
        config.validate_overrides(command.config_name, args.overrides)
    args.config_name = None
    args.config_path = None
    _run_hydra(
        args=args,
        args_parser=parser,
        task_function=_guarded(command.run),
        config_path=str(config.config_root()),
        config_name=command.config_name,
    )


def _viz_mode(argv: list[str]) -> list[str]:
    if not argv or argv[0].startswith("-") or "=" in argv[0]:
        raise PipkitError(f"usage: pipkit viz <{'|'.join(VIZ_MODES)}> [overrides]")
    mode, rest = argv[0], argv[1:]
    if mode not in VIZ_MODES:
        raise PipkitError(f"unknown viz mode '{mode}'; available: {', '.join(VIZ_MODES)}")
    return [f"what={mode}", *rest]


def _guarded(task: Callable) -> Callable:
    """Wrap a Hydra task so a PipkitError inside it exits with one line, even in a multirun."""

    def guarded(cfg) -> None:
        from omegaconf.errors import InterpolationResolutionError

        try:
            _check_required(cfg)
            task(cfg)
        except PipkitError as exc:
            _fail(exc)
        except InterpolationResolutionError as exc:  # a resolver's own check of a value
            cause = _pipkit_cause(exc)
            if cause is None:
                raise
            _fail(cause)
        except OSError as exc:  # a path the task could not read or write: named in one line
            if exc.filename is None:
                raise
            _fail(PipkitError(f"{exc.filename}: {exc.strerror or exc}"))

    guarded.__name__ = task.__name__
    guarded.__module__ = task.__module__
    return guarded


def _pipkit_cause(exc: BaseException) -> PipkitError | None:
    """The PipkitError that ``exc`` was raised from (its ``__cause__`` / ``__context__`` chain), or None."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, PipkitError):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


def _check_required(cfg) -> None:
    """A required option (``???`` in conf/) left unset is a one-line error naming it."""
    from omegaconf import OmegaConf

    from pipkit.errors import ConfigError

    missing = sorted(k for k in OmegaConf.missing_keys(cfg) if not str(k).startswith("hydra."))
    if missing:
        raise ConfigError(f"required option {missing[0]} is not set: add {missing[0]}=...")


def _fail(exc: BaseException) -> None:
    message = _last_line(str(exc)) or type(exc).__name__
    sys.stderr.write(f"pipkit: error: {message}\n")
    sys.stderr.flush()
    raise SystemExit(EXIT_USER_ERROR)


def _last_line(message: str) -> str:
    """The user's message; DataLoader workers wrap it after a traceback, so take the last line."""
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    if len(lines) <= 1:
        return lines[0] if lines else ""
    last = lines[-1]
    prefix, sep, rest = last.partition(": ")
    return rest if sep and prefix.endswith("Error") else last


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``pipkit`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        sys.stdout.write(_usage())
        return
    if argv[0] == "--version":
        from pipkit import __version__

        sys.stdout.write(f"pipkit {__version__}\n")
        return
    name, rest = argv[0], argv[1:]
    try:
        if name not in COMMANDS:
            close = difflib.get_close_matches(name, list(COMMANDS), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise PipkitError(f"unknown command '{name}'; commands: {', '.join(COMMANDS)}{hint}")
        if COMMANDS[name].config_name is None:
            COMMANDS[name].run(rest)
        else:
            run_hydra_command(name, rest)
    except PipkitError as exc:
        _fail(exc)


if __name__ == "__main__":
    main()
