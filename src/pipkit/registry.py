"""The component registry: kinds, ``register`` / ``build`` / ``list``, entry-point plugins.

Every swappable part of pipkit is an *entry* of a *kind*. The kinds are declared once, in
:data:`KINDS`, each with the base class that built objects are checked against (its
docstring is the kind's contract, see :mod:`pipkit.bases`).

Built-in entries live in the modules of :data:`BUILTIN_MODULES`, imported on the first
lookup. Outside packages add entries through the ``pipkit.plugins`` entry-point group: the
entry point names a :class:`Plugin` (or a callable taking the :class:`Registry`), which
registers its components explicitly and may name a Hydra config directory that the CLI
adds to Hydra's search path. Plugins load lazily on the first lookup; a plugin that fails
to load is a :class:`PluginWarning`, never a crash; ``PIPKIT_DISABLE_PLUGIN_AUTOLOAD=1``
turns autoloading off.

Example::

    from pipkit.registry import register
    from pipkit.bases import TrajDecoder

    @register("traj_decoder", "my_decoder", aliases=("mine",))
    class MyDecoder(TrajDecoder): ...

    decoder = build("traj_decoder", {"name": "my_decoder", "hidden_dim": 256})
"""

from __future__ import annotations

import contextlib
import difflib
import importlib
import inspect
import os
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, TypeVar

from pipkit.errors import ComponentValueError, ConfigError, PipkitError, RegistryError

ENTRY_POINT_GROUP = "pipkit.plugins"
DISABLE_AUTOLOAD_ENV = "PIPKIT_DISABLE_PLUGIN_AUTOLOAD"


@dataclass(frozen=True)
class Kind:
    """A kind of component: its name, the base class built objects must be, its contract.

    The base class is named, not imported, so that commands which build nothing (``pipkit
    synth``, ``--help``) do not pay for importing torch.
    """

    name: str
    base_name: str

    @property
    def base(self) -> type:
        return getattr(importlib.import_module("pipkit.bases"), self.base_name)

    @property
    def contract(self) -> str:
        return inspect.cleandoc(self.base.__doc__ or "")


KINDS: dict[str, Kind] = {
    name: Kind(name, base)
    for name, base in (
        ("backbone", "Backbone"),
        ("bev_encoder", "BEVEncoder"),
        ("det_head", "DetHead"),
        ("det_query_init", "DetQueryInit"),
        ("det_velocity", "DetVelocity"),
        ("map_head", "MapHead"),
        ("map_encoder", "MapEncoder"),
        ("map_filter", "MapFilter"),
        ("traj_decoder", "TrajDecoder"),
        ("dataset", "DatasetBase"),
    )
}
"""The one place where kinds are declared."""

BUILTIN_MODULES: tuple[str, ...] = (
    "pipkit.data.dataset",
    "pipkit.models.backbones",
    "pipkit.models.bev.bevformer",
    "pipkit.models.bev.lss",
    "pipkit.models.bev.ipm",
    "pipkit.models.heads",
    "pipkit.models.heads.map_decoupled",
    "pipkit.models.heads.map_instance",
    "pipkit.models.motion.vectornet",
    "pipkit.models.motion.filters",
    "pipkit.models.motion.decoders.regression",
    "pipkit.models.motion.decoders.goal",
    "pipkit.models.motion.decoders.heatmap",
)
"""Modules whose ``@register`` decorators define the built-in entries."""


@dataclass(frozen=True)
class Entry:
    """One registered component."""

    kind: str
    name: str
    factory: Callable[..., Any]
    aliases: tuple[str, ...] = ()
    module: str = ""
    distribution: str | None = None
    """The plugin distribution that registered it; None for built-ins."""

    @property
    def source(self) -> str:
        return "builtin" if self.distribution is None else f"plugin ({self.distribution})"


@dataclass(frozen=True)
class Plugin:
    """What a ``pipkit.plugins`` entry point names.

    Attributes:
        register: called once with the :class:`Registry`; adds the plugin's components.
        config_dir: a directory of Hydra config groups (e.g. holding
            ``model/traj_decoder/<name>.yaml``) added to Hydra's search path.
    """

    register: Callable[[Registry], None]
    config_dir: str | Path | None = None


class PluginWarning(UserWarning):
    """A plugin could not be loaded; pipkit goes on without it."""


def _warn_plugin(label: str, exc: BaseException) -> None:
    warnings.warn(f"{label} failed to load and is skipped: {type(exc).__name__}: {exc}", PluginWarning,
                  stacklevel=4)


def _plugin_config_dir(config_dir: str | Path | None) -> Path | None:
    """A plugin's config dir, resolved; not a directory -> FileNotFoundError (the plugin is skipped)."""
    if config_dir is None:
        return None
    path = Path(config_dir)
    if not path.is_dir():
        raise FileNotFoundError(f"config_dir {path} is not a directory")
    return path.resolve()


T = TypeVar("T")


@dataclass
class Registry:
    """Entries per kind, with aliases; see the module docstring."""

    builtin_modules: tuple[str, ...] = BUILTIN_MODULES
    entry_point_group: str = ENTRY_POINT_GROUP
    _entries: dict[str, dict[str, Entry]] = field(default_factory=lambda: {k: {} for k in KINDS})
    _aliases: dict[str, dict[str, str]] = field(default_factory=lambda: {k: {} for k in KINDS})
    _config_dirs: list[Path] = field(default_factory=list)
    _loading_distribution: str | None = None
    _builtins_loaded: bool = False
    _plugins_loaded: bool = False
    _pending: list[tuple[str, str, Callable[[Registry], Any], Path | None]] = field(default_factory=list)

    # ----------------------------------------------------------------- registering
    def register(
        self, kind: str, name: str, aliases: tuple[str, ...] | list[str] = (), override: bool = False
    ) -> Callable[[T], T]:
        """Decorator registering a class (or factory) as ``name`` of ``kind``."""

        def decorator(factory: T) -> T:
            self.add(kind, name, factory, aliases=aliases, override=override)
            return factory

        return decorator

    def add(
        self,
        kind: str,
        name: str,
        factory: Callable[..., Any],
        aliases: tuple[str, ...] | list[str] = (),
        override: bool = False,
    ) -> Entry:
        """Register ``factory`` as ``name`` of ``kind``; a taken name raises unless ``override``."""
        self._check_kind(kind)
        entry = Entry(
            kind=kind,
            name=name,
            factory=factory,
            aliases=tuple(aliases),
            module=getattr(factory, "__module__", "") or "",
            distribution=self._loading_distribution,
        )
        for label in (name, *entry.aliases):
            owner = self._owner(kind, label)
            if owner is not None and owner.distribution is not None and entry.distribution is None:
                # a built-in imported after a plugin took its name: the built-in wins, the plugin's entry goes
                self._remove(owner)
                _warn_plugin(f"pipkit plugin {owner.distribution}'s {kind} '{owner.name}'",
                             RegistryError(f"'{label}' is a built-in name"))
                continue
            if owner is not None and not (override and owner.name == name):
                if override:
                    raise RegistryError(
                        f"{kind} alias '{label}' belongs to '{owner.name}' ({owner.module}); "
                        f"override=True replaces only the entry of the same name"
                    )
                raise RegistryError(
                    f"{kind} '{label}' is already registered by {owner.module} ({owner.source}); "
                    f"{entry.module} tried to register it again (pass override=True to replace it on purpose)"
                )
        old = self._entries[kind].pop(name, None)
        if old is not None:
            for alias in old.aliases:
                self._aliases[kind].pop(alias, None)
        self._entries[kind][name] = entry
        for alias in entry.aliases:
            self._aliases[kind][alias] = name
        return entry

    def _remove(self, entry: Entry) -> None:
        self._entries[entry.kind].pop(entry.name, None)
        for alias in entry.aliases:
            self._aliases[entry.kind].pop(alias, None)

    # ------------------------------------------------------------------- looking up
    def get(self, kind: str, name: str) -> Entry:
        """The entry called ``name`` (or an alias of it); unknown -> RegistryError with suggestions."""
        self._check_kind(kind)
        self.ensure_loaded()
        entry = self._owner(kind, name)
        if entry is not None:
            return entry
        known = sorted(self._entries[kind]) + sorted(self._aliases[kind])
        available = ", ".join(sorted(self._entries[kind])) or "(none)"
        close = difflib.get_close_matches(str(name), known, n=3, cutoff=0.5)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise RegistryError(f"unknown {kind} '{name}'; available: {available}{hint}")

    def names(self, kind: str) -> list[str]:
        """Sorted entry names of ``kind`` (aliases excluded)."""
        self._check_kind(kind)
        self.ensure_loaded()
        return sorted(self._entries[kind])

    def entries(self, kind: str | None = None) -> list[Entry]:
        """All entries, or those of one kind, sorted by kind then name."""
        self.ensure_loaded()
        kinds = [kind] if kind is not None else list(KINDS)
        for k in kinds:
            self._check_kind(k)
        return [self._entries[k][n] for k in kinds for n in sorted(self._entries[k])]

    def build(self, kind: str, cfg: Mapping[str, Any] | Any, **extra: Any) -> Any:
        """Build the entry named by ``cfg["name"]`` with the rest of ``cfg`` (and ``extra``) as arguments.

        ``cfg`` may be a dict or an OmegaConf node. Unknown arguments are a ConfigError naming
        them; the built object must be an instance of the kind's base class.
        """
        params = _to_dict(cfg)
        if "name" not in params:
            raise ConfigError(f"{kind} config needs a 'name' (one of: {', '.join(self.names(kind))})")
        name = params.pop("name")
        entry = self.get(kind, name)
        params.update(extra)
        _check_arguments(entry, params)
        try:
            obj = entry.factory(**params)
        except PipkitError:
            raise
        except ValueError as exc:  # a constructor's check of a config value: one line, no traceback
            raise ComponentValueError(f"{kind} '{name}': {exc}") from exc
        base = KINDS[kind].base
        if not isinstance(obj, base):
            raise RegistryError(
                f"{kind} '{name}' ({entry.module}) built a {type(obj).__qualname__}, "
                f"which is not a {base.__module__}.{base.__qualname__}"
            )
        return obj

    # ---------------------------------------------------------------------- loading
    def ensure_loaded(self) -> None:
        """Import the built-in modules, then (unless disabled) register the plugins, once each.

        Built-ins always register first, so a plugin that reuses a built-in name is the one
        skipped (with a PluginWarning), whatever order the lookups come in.
        """
        if not self._builtins_loaded:
            self._builtins_loaded = True
            for module in self.builtin_modules:
                importlib.import_module(module)
        self._discover_plugins()
        while self._pending:
            self._register_plugin(*self._pending.pop(0))

    def _discover_plugins(self) -> None:
        """Load the entry points once (unless disabled): record config dirs, queue registrations."""
        if self._plugins_loaded:
            return
        self._plugins_loaded = True
        if os.environ.get(DISABLE_AUTOLOAD_ENV, "") in ("1", "true", "True", "yes"):
            return
        self.load_plugins()

    def load_plugins(self) -> list[str]:
        """Load every ``pipkit.plugins`` entry point; returns the names that loaded.

        A :class:`Plugin`'s ``config_dir`` is recorded now and its ``register`` runs on the
        first lookup (after the built-ins); a bare callable registers now.
        """
        loaded = []
        for ep in entry_points(group=self.entry_point_group):
            dist = getattr(ep, "dist", None)
            dist_name = dist.metadata["Name"] if dist is not None else ep.name
            label = f"pipkit plugin '{ep.name}' ({dist_name}, {ep.value})"
            try:
                obj = ep.load()
                if isinstance(obj, Plugin):
                    config_dir = _plugin_config_dir(obj.config_dir)
                    if self._builtins_loaded:
                        self._register_plugin(label, dist_name, obj.register, config_dir)
                    else:
                        self._pending.append((label, dist_name, obj.register, config_dir))
                elif callable(obj):
                    self._register_plugin(label, dist_name, obj, None, returns_config_dir=True)
                else:
                    raise TypeError(f"entry point must name a pipkit.registry.Plugin or a callable, got {type(obj)}")
            except Exception as exc:  # a broken plugin must never take pipkit down
                _warn_plugin(label, exc)
                continue
            loaded.append(ep.name)
        return loaded

    def _register_plugin(
        self,
        label: str,
        dist_name: str,
        register: Callable[[Registry], Any],
        config_dir: Path | None,
        returns_config_dir: bool = False,
    ) -> bool:
        """Run one plugin's registration atomically: on any error none of its entries (nor its
        config dir) stay, and a PluginWarning says why. A bare-callable plugin returns its config dir."""
        entries = {k: dict(v) for k, v in self._entries.items()}
        aliases = {k: dict(v) for k, v in self._aliases.items()}
        try:
            with self._as_distribution(dist_name):
                returned = register(self)
            if returns_config_dir:
                config_dir = _plugin_config_dir(returned)
        except Exception as exc:
            self._entries, self._aliases = entries, aliases
            self._config_dirs = [d for d in self._config_dirs if d != config_dir]
            _warn_plugin(label, exc)
            return False
        if config_dir is not None and config_dir not in self._config_dirs:
            self._config_dirs.append(config_dir)
        return True

    def config_dirs(self) -> list[Path]:
        """Hydra config directories named by the plugins (loads the entry points, imports no built-in)."""
        self._discover_plugins()
        pending = [d for *_, d in self._pending if d is not None]
        return list(dict.fromkeys([*self._config_dirs, *pending]))

    @contextlib.contextmanager
    def _as_distribution(self, dist_name: str) -> Iterator[None]:
        previous, self._loading_distribution = self._loading_distribution, dist_name
        try:
            yield
        finally:
            self._loading_distribution = previous

    def _owner(self, kind: str, label: str) -> Entry | None:
        name = label if label in self._entries[kind] else self._aliases[kind].get(label)
        return self._entries[kind].get(name) if name is not None else None

    @staticmethod
    def _check_kind(kind: str) -> None:
        if kind not in KINDS:
            close = difflib.get_close_matches(str(kind), list(KINDS), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise RegistryError(f"unknown registry kind '{kind}'; kinds: {', '.join(KINDS)}{hint}")


def _to_dict(cfg: Mapping[str, Any] | Any) -> dict[str, Any]:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return dict(OmegaConf.to_container(cfg, resolve=True))  # type: ignore[arg-type]
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    if isinstance(cfg, str):
        return {"name": cfg}
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"component config must be a mapping with a 'name', got {type(cfg).__name__}")
    return dict(cfg)


def _check_arguments(entry: Entry, params: dict[str, Any]) -> None:
    try:
        signature = inspect.signature(entry.factory)
    except (TypeError, ValueError):  # builtins without a signature: let the call decide
        return
    try:
        signature.bind(**params)
    except TypeError as exc:
        accepted = [p for p in signature.parameters if p not in ("self", "args", "kwargs")]
        raise ConfigError(
            f"{entry.kind} '{entry.name}': {exc} (accepted arguments: {', '.join(accepted) or 'none'})"
        ) from None


__all__ = [
    "KINDS", "Kind", "Entry", "Plugin", "PluginWarning", "Registry", "REGISTRY",
    "register", "build", "get", "names", "entries", "config_dirs",
]

REGISTRY = Registry()
"""The process-wide registry used by :func:`register`, :func:`build` and the CLI."""

register = REGISTRY.register
build = REGISTRY.build
get = REGISTRY.get
names = REGISTRY.names
entries = REGISTRY.entries
config_dirs = REGISTRY.config_dirs
