"""Small helpers of the command modules: config nodes as plain containers, the Hydra job's overrides."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf


def container(node: Any) -> Any:
    """An OmegaConf node as plain (resolved) dicts and lists; anything else as it is."""
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig | ListConfig) else node


def plain(value: Any) -> Any:
    """OmegaConf nodes and tuples as plain lists and dicts, for comparing a config value with a saved one."""
    value = container(value)
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def task_overrides() -> list[str]:
    """The command line's overrides of the running Hydra job ([] outside one)."""
    from hydra.core.hydra_config import HydraConfig

    return [str(o) for o in HydraConfig.get().overrides.task] if HydraConfig.initialized() else []


def original_cwd() -> str | None:
    """The directory the command was started in (None outside a Hydra job)."""
    from hydra.core.hydra_config import HydraConfig

    return str(HydraConfig.get().runtime.cwd) if HydraConfig.initialized() else None


def write_json_atomic(path: Path, payload: Any) -> Path:
    """``payload`` as indented JSON at ``path`` through a temporary file, so a reader never sees half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1, allow_nan=True) + "\n")
    tmp.replace(path)
    return path
