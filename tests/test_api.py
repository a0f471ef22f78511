"""docs/api.md's examples run as written, in order, on the tiny synthetic world (`pipkit.api`)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from helpers.checkpoints import TINY_NETWORK, write_checkpoint

API_MD = Path(__file__).resolve().parents[1] / "docs" / "api.md"
DOC_CKPT = "outputs/train/RUN/checkpoints/last.ckpt"
"""The checkpoint path the page's examples load (relative to the working directory)."""


def python_blocks(text: str) -> list[str]:
    """The ```python fenced blocks of a Markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_the_page_has_an_example_for_each_of_the_four_things() -> None:
    """Building a model, running it on a Batch, scoring and loading a checkpoint each have an example."""
    code = "\n".join(python_blocks(API_MD.read_text()))
    for call in ("build_model(", "predict(", "score(", "metrics_for(", "load_checkpoint("):
        assert call in code, call


def test_the_examples_run_on_the_tiny_world(tmp_path: Path, tiny_synth_root: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Every block runs in one namespace, in order. Its `compose` reads the tiny world (data=nuscenes at the
    session's root) and builds the tiny network after the page's own overrides; the page's checkpoint path
    holds an untrained checkpoint of that network. The printed model is a PIP with the tiny network's modes,
    its predictions come one per sample, and the scores hold the metrics the page names."""
    import pipkit.api
    from pipkit.config import compose

    tiny = ["data=nuscenes", f"data.root={tiny_synth_root}", *TINY_NETWORK]
    monkeypatch.setenv("PIPKIT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(pipkit.api, "compose", lambda name, overrides=(): compose(name, [*overrides, *tiny]))
    write_checkpoint(tmp_path / DOC_CKPT, tiny)
    blocks = python_blocks(API_MD.read_text())
    assert len(blocks) == 4
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(API_MD), "exec"), namespace)  # noqa: S102 - the page's own examples
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("PIP 3 (2, ")  # the tiny network's 3 modes, batch 2
    assert "'minADE'" in out[2] and "'det_mAP'" in out[2] and "'map_mAP'" in out[2]
    assert namespace["ckpt"].postprocess["max_agents"] == 100
    assert len(namespace["predictions"]) == 2
