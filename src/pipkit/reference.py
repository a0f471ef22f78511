"""docs/components.md, written from the registry and the config tree, so the page cannot drift.

Every built-in registry entry gets a section: its kind's contract, its docstring's first paragraph,
and, for each config file of the kind's group that builds it (``name: <entry>``), the table of
that file's keys with their defaults and their usage comments. A variant file that starts from
another one (``defaults: [base]``) lists only the keys it sets. Regenerate with

    python -m pipkit.reference > docs/components.md

and ``tests/test_reference.py`` fails whenever the page and the code disagree.
"""

from __future__ import annotations

import inspect
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pipkit import registry
from pipkit.config import config_root

CONFIG_GROUPS: dict[str, str] = {
    "backbone": "model/backbone",
    "bev_encoder": "model/bev_encoder",
    "det_head": "model/det_head",
    "map_head": "model/map_head",
    "map_encoder": "model/map_encoder",
    "map_filter": "model/map_filter",
    "traj_decoder": "model/traj_decoder",
    "dataset": "data",
}
"""The config group of each kind whose entries are chosen by a group option; a kind not named here
is configured inside another component's node and is documented by its constructor's arguments."""

_KEY = re.compile(r"^(?P<indent> *)(?P<key>[A-Za-z_][\w]*):(?P<rest>.*)$")


@dataclass(frozen=True)
class ConfigKey:
    """One key of a config file: its dotted path, its default as written and its usage comment."""

    path: str
    default: str
    comment: str


def config_keys(path: Path) -> list[ConfigKey]:
    """The keys of a YAML config file in order, nested ones dotted (``bev_rotation.max_deg``).

    A key's comment is its inline ``# ...`` or else the full-line comments right above it; the
    ``defaults`` list and the file's opening comment are not keys."""
    keys: list[ConfigKey] = []
    parents: list[tuple[int, str]] = []
    above: list[str] = []
    for line in path.read_text().splitlines():
        stripped = line.strip()
        if not stripped:
            above = []
            continue
        if stripped.startswith("#"):
            above.append(stripped.lstrip("#").strip())
            continue
        match = _KEY.match(line)
        if match is None:  # a list item of `defaults` or of a block value
            above = []
            continue
        indent, key = len(match["indent"]), match["key"]
        value, _, inline = _split_comment(match["rest"])
        parents = [(i, k) for i, k in parents if i < indent]
        dotted = ".".join([*(k for _, k in parents), key])
        parents.append((indent, key))
        comment = inline.strip() or " ".join(above)
        above = []
        if dotted == "defaults":
            continue
        keys.append(ConfigKey(dotted, value.strip(), comment))
    return keys


def _split_comment(rest: str) -> tuple[str, str, str]:
    """``value  # comment`` -> (value, '#', comment), ignoring a '#' inside quotes."""
    quote = ""
    for i, ch in enumerate(rest):
        if ch in "'\"":
            quote = "" if quote == ch else (quote or ch)
        elif ch == "#" and not quote and (i == 0 or rest[i - 1].isspace()):
            return rest[:i], "#", rest[i + 1:]
    return rest, "", ""


def _file_name_value(path: Path) -> str | None:
    for key in config_keys(path):
        if key.path == "name":
            return key.default.strip("'\"")
    return None


def _inherits(path: Path) -> list[str]:
    """The same-group files a config file lists in its ``defaults`` (``- bevformer``)."""
    names, in_defaults = [], False
    for line in path.read_text().splitlines():
        if line.startswith("defaults:"):
            in_defaults = True
            continue
        if in_defaults:
            item = re.match(r"^\s+-\s+([\w.]+)\s*$", line)
            if item is None:
                if line and not line.startswith(" "):
                    break
                continue
            if item[1] != "_self_":
                names.append(item[1])
    return names


def _files_of(kind: str, name: str) -> list[Path]:
    group = CONFIG_GROUPS.get(kind)
    if group is None:
        return []
    folder = config_root() / group
    return sorted(p for p in folder.glob("*.yaml") if _builds(p, folder) == name)


def _builds(path: Path, folder: Path) -> str | None:
    """The entry a config file builds: its own ``name`` or, failing that, that of a file it starts from."""
    own = _file_name_value(path)
    if own is not None:
        return own
    for parent in _inherits(path):
        candidate = folder / f"{parent}.yaml"
        if candidate.is_file():
            found = _builds(candidate, folder)
            if found is not None:
                return found
    return None


def _paragraph(doc: str | None) -> str:
    text = inspect.cleandoc(doc or "")
    return " ".join(text.split("\n\n")[0].split())


def _cell(text: str) -> str:
    return text.replace("|", "\\|") or " "


def _option_table(path: Path) -> Iterator[str]:
    keys = [k for k in config_keys(path) if k.path != "name"]
    if not keys:
        yield "(no keys of its own)"
        return
    yield "| key | default | meaning |"
    yield "|---|---|---|"
    for key in keys:
        yield f"| `{key.path}` | `{_cell(key.default)}` | {_cell(key.comment)} |"


def _signature_table(factory: object) -> Iterator[str]:
    params = [p for p in inspect.signature(factory).parameters.values() if p.name not in ("self", "args", "kwargs")]
    yield "| argument | default |"
    yield "|---|---|"
    for p in params:
        default = "required" if p.default is inspect.Parameter.empty else f"`{p.default!r}`"
        yield f"| `{p.name}` | {_cell(default)} |"


def _entry_section(entry: registry.Entry) -> Iterator[str]:
    aliases = f" (alias {', '.join(f'`{a}`' for a in entry.aliases)})" if entry.aliases else ""
    yield f"### `{entry.name}`{aliases}"
    yield ""
    yield f"`{entry.module}`. {_paragraph(entry.factory.__doc__)}"
    yield ""
    files = _files_of(entry.kind, entry.name)
    if not files:
        yield from _signature_table(entry.factory)
        yield ""
        return
    group = CONFIG_GROUPS[entry.kind]
    for path in files:
        parents = [p for p in _inherits(path) if (path.parent / f"{p}.yaml").is_file()]
        based = f", on `{'`, `'.join(parents)}`" if parents else ""
        if path.name.startswith("_"):  # not an option: the keys the group's options start from
            yield f"`conf/{group}/{path.name}`, the keys every `{group}=` option starts from:"
        else:
            yield f"`{group}={path.stem}` (`conf/{group}/{path.name}`{based}):"
        yield ""
        yield from _option_table(path)
        yield ""


def components_page() -> str:
    """The Markdown of docs/components.md."""
    lines = [
        "# Components",
        "",
        "Every built-in registry entry, by kind, with the options of each config file that builds it",
        "(`pipkit list` prints the same entries with installed plugins'). Written by",
        "`python -m pipkit.reference > docs/components.md`; a test keeps it in step with the code.",
        "",
    ]
    for kind in registry.KINDS:
        entries = [e for e in registry.entries(kind) if e.distribution is None]
        if not entries:
            continue
        lines += [f"## {kind}", "", _paragraph(registry.KINDS[kind].contract), ""]
        for entry in entries:
            lines += list(_entry_section(entry))
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    import sys

    sys.stdout.write(components_page())
