"""Registry: registration, duplicates, unknown names, type checks and entry-point plugins."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from torch import nn

from helpers.plugins import BROKEN_PLUGIN, GOOD_PLUGIN, write_distribution
from pipkit.bases import MapFilter, TrajDecoder
from pipkit.errors import ConfigError, RegistryError
from pipkit.registry import KINDS, Registry


def fresh() -> Registry:
    """A registry with no built-ins and no plugins, so tests see only what they add."""
    reg = Registry(builtin_modules=(), entry_point_group="pipkit.tests.none")
    return reg


class Dec(TrajDecoder):
    def __init__(self, hidden_dim: int = 8) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim


def test_every_kind_has_a_base_and_a_contract() -> None:
    """The eight kinds of DESIGN.md and the det head's two parts are declared, each with a base class and a
    contract text."""
    assert set(KINDS) == {
        "backbone", "bev_encoder", "det_head", "det_query_init", "det_velocity", "map_head", "map_encoder",
        "map_filter", "traj_decoder", "dataset",
    }
    for kind in KINDS.values():
        assert isinstance(kind.base, type)
        assert len(kind.contract) > 40, kind.name


def test_register_build_and_alias() -> None:
    """A registered class builds from a config mapping by name or alias, with its arguments."""
    reg = fresh()
    reg.register("traj_decoder", "dec", aliases=("d",))(Dec)
    built = reg.build("traj_decoder", {"name": "d", "hidden_dim": 16})
    assert isinstance(built, Dec) and built.hidden_dim == 16
    assert reg.names("traj_decoder") == ["dec"]


def test_duplicate_name_raises_and_names_both_modules() -> None:
    """Registering a taken name fails, naming the module that holds it and the one that tried."""
    reg = fresh()
    reg.add("traj_decoder", "dec", Dec)

    def other(**kw):  # defined here, so its module is this test module too
        return Dec()

    other.__module__ = "someplugin.decoders"
    with pytest.raises(RegistryError) as err:
        reg.add("traj_decoder", "dec", other)
    msg = str(err.value)
    assert "tests.test_registry" in msg or "test_registry" in msg
    assert "someplugin.decoders" in msg and "override=True" in msg


def test_duplicate_alias_raises() -> None:
    """An alias that collides with another entry's name is a duplicate too."""
    reg = fresh()
    reg.add("traj_decoder", "dec", Dec)
    with pytest.raises(RegistryError, match="'dec' is already registered"):
        reg.add("traj_decoder", "other", Dec, aliases=("dec",))


def test_override_replaces_on_purpose() -> None:
    """override=True replaces the entry of the same name and drops its old aliases."""
    reg = fresh()
    reg.add("traj_decoder", "dec", Dec, aliases=("old",))

    class Dec2(Dec):
        pass

    reg.add("traj_decoder", "dec", Dec2, override=True)
    assert reg.get("traj_decoder", "dec").factory is Dec2
    with pytest.raises(RegistryError):
        reg.get("traj_decoder", "old")


def test_unknown_name_lists_available_and_suggests() -> None:
    """An unknown name names the kind, lists the available names and suggests the nearest."""
    reg = fresh()
    reg.add("traj_decoder", "regression", Dec)
    reg.add("traj_decoder", "goal", Dec)
    with pytest.raises(RegistryError) as err:
        reg.get("traj_decoder", "regresion")
    msg = str(err.value)
    assert msg.startswith("unknown traj_decoder 'regresion'")
    assert "available: goal, regression" in msg
    assert "did you mean 'regression'" in msg


def test_unknown_kind() -> None:
    """A misspelled kind is an error that suggests the right kind."""
    with pytest.raises(RegistryError, match="did you mean 'traj_decoder'"):
        fresh().get("traj_decoders", "x")


def test_built_object_is_type_checked() -> None:
    """A factory that builds something that is not the kind's base class is rejected."""
    reg = fresh()
    reg.add("map_filter", "bad", lambda: nn.Identity())
    with pytest.raises(RegistryError, match="is not a pipkit.bases.MapFilter"):
        reg.build("map_filter", {"name": "bad"})

    class Good(MapFilter):
        pass

    reg.add("map_filter", "good", Good)
    assert isinstance(reg.build("map_filter", {"name": "good"}), Good)


def test_bad_arguments_name_the_argument() -> None:
    """An argument the component does not take is a ConfigError naming it and the accepted ones."""
    reg = fresh()
    reg.add("traj_decoder", "dec", Dec)
    with pytest.raises(ConfigError, match="hidden_dm") as err:
        reg.build("traj_decoder", {"name": "dec", "hidden_dm": 3})
    assert "hidden_dim" in str(err.value)
    with pytest.raises(ConfigError, match="needs a 'name'"):
        reg.build("traj_decoder", {"hidden_dim": 3})


def test_a_constructors_value_error_names_the_component() -> None:
    """A ValueError from a component's own check of a value becomes one ConfigError line prefixed with the
    kind and name (the CLI prints it without a traceback); it is still a ValueError; other errors pass as is."""

    class Picky(MapFilter):
        def __init__(self, tau: float = 0.5) -> None:
            super().__init__()
            if not 0 <= tau <= 1:
                raise ValueError(f"tau must be in [0, 1], got {tau}")
            if tau == 1:
                raise RuntimeError("a bug, not a config value")

    reg = fresh()
    reg.add("map_filter", "picky", Picky)
    with pytest.raises(ConfigError, match=r"^map_filter 'picky': tau must be in \[0, 1\], got 3$") as err:
        reg.build("map_filter", {"name": "picky", "tau": 3})
    assert isinstance(err.value, ValueError) and isinstance(err.value.__cause__, ValueError)
    with pytest.raises(RuntimeError, match="a bug"):
        reg.build("map_filter", {"name": "picky", "tau": 1})


def test_build_accepts_omegaconf_nodes() -> None:
    """Config nodes from Hydra (DictConfig) build the same as dicts."""
    from omegaconf import OmegaConf

    reg = fresh()
    reg.add("traj_decoder", "dec", Dec)
    built = reg.build("traj_decoder", OmegaConf.create({"name": "dec", "hidden_dim": 5}))
    assert built.hidden_dim == 5


# ----------------------------------------------------------------- entry-point plugins
def run_python(code: str, site: Path, **env: str) -> subprocess.CompletedProcess[str]:
    environ = dict(os.environ, PYTHONPATH=str(site), **env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environ, timeout=120)


PROBE = """
import warnings
warnings.simplefilter("always")
from pipkit.registry import Registry
reg = Registry(builtin_modules=())
entry = reg.get("traj_decoder", "tpd")
print("ENTRY", entry.name, entry.source, entry.module)
print("CONFIG", [str(p) for p in reg.config_dirs()])
"""


@pytest.fixture()
def plugin_site(tmp_path: Path) -> Path:
    site = tmp_path / "site"
    site.mkdir()
    write_distribution(site, "pipkit-tiny-plugin", "pipkit_tiny_plugin", GOOD_PLUGIN, "pipkit_tiny_plugin:PLUGIN")
    return site


def test_plugin_registers_through_entry_point(plugin_site: Path) -> None:
    """An installed distribution's pipkit.plugins entry point registers its decoder and config dir."""
    out = run_python(PROBE, plugin_site)
    assert out.returncode == 0, out.stderr
    assert "ENTRY tiny_plugin_decoder plugin (pipkit-tiny-plugin) pipkit_tiny_plugin" in out.stdout
    assert str(plugin_site / "pipkit_tiny_plugin" / "conf") in out.stdout


def test_broken_plugin_is_a_warning_not_a_crash(plugin_site: Path) -> None:
    """A plugin that fails to import gives a warning naming it; the good plugin still loads."""
    write_distribution(plugin_site, "pipkit-broken", "pipkit_broken", BROKEN_PLUGIN, "pipkit_broken:PLUGIN")
    out = run_python(PROBE, plugin_site)
    assert out.returncode == 0, out.stderr
    assert "PluginWarning" in out.stderr and "pipkit plugin 'pipkit-broken'" in out.stderr
    assert "ENTRY tiny_plugin_decoder" in out.stdout


def test_autoload_can_be_disabled(plugin_site: Path) -> None:
    """PIPKIT_DISABLE_PLUGIN_AUTOLOAD=1 keeps plugins out: the plugin's name is unknown."""
    out = run_python(PROBE, plugin_site, PIPKIT_DISABLE_PLUGIN_AUTOLOAD="1")
    assert out.returncode != 0
    assert "unknown traj_decoder 'tpd'" in out.stderr


SHADOWING_PLUGIN = '''
from pipkit.bases import TrajDecoder
from pipkit.registry import Plugin

class Shadow(TrajDecoder):
    pass

class Extra(TrajDecoder):
    pass

def _register(registry):
    registry.add("traj_decoder", "half_done", Extra)
    registry.add("traj_decoder", "regression", Shadow)   # a built-in's name: fails after half_done

PLUGIN = Plugin(register=_register)
'''

ORDER_PROBE = """
import warnings
warnings.simplefilter("always")
from pipkit import registry as reg  # the global registry, which the built-in modules fill
print("CONFIG", [str(p) for p in reg.config_dirs()])   # what every Hydra command does first
entry = reg.get("traj_decoder", "regression")
print("ENTRY", entry.source, entry.module)
print("HALF", "half_done" in reg.names("traj_decoder"))
"""


def test_a_plugin_reusing_a_builtin_name_is_skipped_whole(plugin_site: Path) -> None:
    """Built-ins register first even when the config dirs are asked for first: a plugin that reuses a
    built-in name is skipped with a warning, and nothing it registered before failing stays."""
    write_distribution(plugin_site, "pipkit-shadow", "pipkit_shadow", SHADOWING_PLUGIN, "pipkit_shadow:PLUGIN")
    out = run_python(ORDER_PROBE, plugin_site)
    assert out.returncode == 0, out.stderr
    assert "ENTRY builtin pipkit.models.motion.decoders.regression" in out.stdout
    assert "HALF False" in out.stdout
    assert "pipkit plugin 'pipkit-shadow'" in out.stderr and "already registered" in out.stderr


def test_plugin_config_dirs_with_commas_and_equals_compose(tmp_path: Path) -> None:
    """A plugin config dir whose path holds ',' and '=' still joins Hydra's search path as one entry."""
    from pipkit.config import compose

    conf = tmp_path / "odd,dir=x" / "conf" / "model" / "traj_decoder"
    conf.mkdir(parents=True)
    (conf / "regression_copy.yaml").write_text(
        "name: regression\nembed_dims: ${model.embed_dims}\nnum_modes: ${model.num_modes}\n"
        "num_future_steps: ${model.num_future_steps}\nhidden_dims: null\n"
    )
    cfg = compose("train", ["model/traj_decoder=regression_copy"], extra_dirs=[conf.parents[1]])
    assert cfg.model.traj_decoder.name == "regression"
