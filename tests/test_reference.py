"""docs/components.md is what pipkit.reference writes from the registry and conf/, and that writer reads
config files as intended."""

from __future__ import annotations

from pathlib import Path

from pipkit import registry
from pipkit.reference import components_page, config_keys

ROOT = Path(__file__).resolve().parents[1]


def test_components_page_is_up_to_date() -> None:
    page = (ROOT / "docs" / "components.md").read_text()
    assert page == components_page(), "docs/components.md is stale: python -m pipkit.reference > docs/components.md"


def test_every_builtin_entry_has_a_section() -> None:
    page = components_page()
    for entry in registry.entries():
        if entry.distribution is None:
            assert f"### `{entry.name}`" in page, f"{entry.kind} '{entry.name}' is missing from docs/components.md"


def test_config_keys_dots_nested_keys_and_takes_inline_or_preceding_comments(tmp_path: Path) -> None:
    path = tmp_path / "x.yaml"
    path.write_text(
        "# the file's description\n"
        "defaults:\n  - base\n  - _self_\n\n"
        "name: thing\n"
        "width_m: 2.0   # the width, m\n"
        "# the window\n# in cells\n"
        "window:\n"
        "  size: 5      # cells\n"
        "  mode: 'a#b'\n"
    )
    keys = {k.path: (k.default, k.comment) for k in config_keys(path)}
    assert keys == {
        "name": ("thing", ""),
        "width_m": ("2.0", "the width, m"),
        "window": ("", "the window in cells"),
        "window.size": ("5", "cells"),
        "window.mode": ("'a#b'", ""),
    }
