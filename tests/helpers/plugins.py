"""A tiny installed-style distribution with a pipkit.plugins entry point, for plugin tests."""

from __future__ import annotations

import textwrap
from pathlib import Path

GOOD_PLUGIN = '''
from pathlib import Path
from pipkit.bases import TrajDecoder
from pipkit.registry import Plugin

class TinyDecoder(TrajDecoder):
    def __init__(self, width: int = 4):
        super().__init__()
        self.width = width

def _register(registry):
    registry.add("traj_decoder", "tiny_plugin_decoder", TinyDecoder, aliases=("tpd",))

PLUGIN = Plugin(register=_register, config_dir=Path(__file__).parent / "conf")
'''

BROKEN_PLUGIN = '''
raise ImportError("this plugin needs a package that is not installed")
'''


def write_distribution(site: Path, dist: str, module: str, source: str, ep_value: str) -> None:
    """Write a real (unzipped, installed-style) distribution with a pipkit.plugins entry point."""
    pkg = site / module
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent(source))
    (pkg / "conf" / "model" / "traj_decoder").mkdir(parents=True)
    (pkg / "conf" / "model" / "traj_decoder" / "tiny_plugin_decoder.yaml").write_text(
        "name: tiny_plugin_decoder\nwidth: 4\n"
    )
    info = site / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[pipkit.plugins]\n{dist} = {ep_value}\n")
    (info / "RECORD").write_text("")


