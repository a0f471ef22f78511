"""Every `pipkit ...` command line in README.md and the docs/ reference pages composes its config.

A command line is a ``pipkit <command> ...`` inside backticks or on its own line of a code block.
Its optional parts (``[...]``) are taken in, the first of each ``a|b`` choice, and placeholders
(``PATH``, ``DIR``, ``N``, ``<time>``) get a value of the right kind; then the overrides go
through the CLI's own check (:func:`pipkit.config.validate_overrides`: the config composed with the
group options, then every key and value type checked against it). So a
renamed key, a removed option or a group option that no longer exists fails here, with the file
and the line. The journal (docs/experiments.md) records commands as they were run on the code of
their day, so it is not checked.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from pipkit import cli, config, registry

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "experiments.md")]

_SPAN = re.compile(r"`(pipkit [^`]+)`")
_FENCE_LINE = re.compile(r"^\s*(pipkit .+?)\s*(#.*)?$")
_NUMERIC = {"N", "K", "A"}
"""Placeholders that stand for a number; every other upper-case word stands for a path or a name."""


def _fenced_commands(text: str) -> list[str]:
    found, in_fence, joined = [], False, ""
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
            continue
        if not in_fence:
            continue
        if joined:
            line = joined + " " + line.strip()
            joined = ""
        if line.rstrip().endswith("\\"):
            joined = line.rstrip()[:-1].strip()
            continue
        match = _FENCE_LINE.match(line)
        if match:
            found.append(match.group(1))
    return found


def command_lines() -> list[tuple[str, str]]:
    """``(where, command)`` for every pipkit command line of the checked pages."""
    lines = []
    for page in PAGES:
        text = page.read_text()
        for command in [*_SPAN.findall(text), *_fenced_commands(text)]:
            if "<command>" in command:  # the generic form of the usage line
                continue
            lines.append((f"{page.relative_to(ROOT)}: {command}", command))
    return sorted(set(lines))


def _expand(command: str) -> list[str]:
    """The words of a documented command line with its optional parts, choices and placeholders filled in."""
    text = command.replace("\\|", "|")
    text = re.sub(r"\[([^\[\]]*(?:\[[^\[\]]*\][^\[\]]*)*)\]", lambda m: _optional(m.group(1)), text)
    words = []
    for word in shlex.split(text):
        key, sep, value = word.partition("=")
        if not sep and "|" in word:  # a positional choice: `viz pred|attention`
            word = word.split("|")[0]
        if sep and "|" in value and not value.startswith("["):
            value = value.split("|")[0]
        value = re.sub(r"<[^>]+>", "x", value)
        if sep and value in _NUMERIC:
            value = "1"
        if value == "..." or "<" in key:  # `experiment=...`, `head.<rule>=VALUE`: a form, not a value
            continue
        words.append(f"{key}={value}" if sep else word)
    return words


def _optional(inner: str) -> str:
    """An optional ``[...]`` part taken in: a list value (``indices=[0,1,2]``) stays, ``[a | b]`` is ``a``,
    ``[overrides]`` is nothing."""
    if "=" not in inner:
        return ""
    if re.fullmatch(r"[\w.,\-]*", inner):  # the list of a value, e.g. indices=[0,1,2]
        return f"[{inner}]"
    return inner.split("|")[0].strip()


PLUGIN_CONF = ROOT / "plugins" / "pipkit-lane-decoder" / "src" / "pipkit_lane_decoder" / "conf"
"""The example plugin's configs, which docs/plugins.md uses (the plugin need not be installed to compose)."""


def checked_invocations() -> dict[tuple[str, tuple[str, ...]], list[str]]:
    """``(config name, overrides)`` -> the places that document it; commands without a config
    (``list``, ``report``) and a bare command name in running text are checked for the name alone."""
    invocations: dict[tuple[str, tuple[str, ...]], list[str]] = {}
    for where, command in command_lines():
        words = _expand(command)
        name, argv = words[1], words[2:]
        assert name in cli.COMMANDS, f"{where}: no command '{name}'; commands: {', '.join(cli.COMMANDS)}"
        spec = cli.COMMANDS[name]
        if spec.config_name is None or not argv:
            continue
        if spec.argv_hook is not None:
            argv = spec.argv_hook(argv)
        overrides = tuple(w for w in argv if "=" in w and not w.startswith("-"))
        invocations.setdefault((spec.config_name, overrides), []).append(where)
    return invocations


INVOCATIONS = checked_invocations()


@pytest.mark.parametrize(("config_name", "overrides"), list(INVOCATIONS), ids=[v[0] for v in INVOCATIONS.values()])
def test_documented_command_composes(config_name: str, overrides: tuple[str, ...]) -> None:
    searchpath = config.searchpath_override([*registry.config_dirs(), PLUGIN_CONF])
    try:
        config.validate_overrides(config_name, [*overrides, *searchpath])
    except Exception as exc:
        pytest.fail(f"{'; '.join(INVOCATIONS[config_name, overrides])}: {exc}")


def test_the_checked_pages_hold_commands() -> None:
    """The extraction finds the README's train, eval and multirun lines, so an empty parse cannot pass."""
    commands = {c for _, c in command_lines()}
    assert any(c.startswith("pipkit train -m experiment=ablation_interaction") for c in commands)
    assert any(c.startswith("pipkit eval") for c in commands)
    assert len(commands) >= 20


def test_a_removed_key_is_caught() -> None:
    """The check this file relies on refuses a key that does not exist."""
    with pytest.raises(Exception, match="no_such_key"):
        config.validate_overrides("train", _expand("pipkit train experiment=demo model.no_such_key=1")[2:])
