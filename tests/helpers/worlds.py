"""Cheap private copies of a generated nuScenes-format world for tests that damage files."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def linked_copy(src: Path, dst: Path) -> Path:
    """A copy of the tree ``src`` at ``dst`` whose files are symlinks to the originals.

    Replace a link (``dst/rel``) with a real file before changing it, so the shared
    original stays intact: see :func:`own_file`.
    """
    shutil.copytree(src, dst, copy_function=os.symlink)
    return dst


def own_file(root: Path, rel: str | Path) -> Path:
    """Turn the symlink ``root/rel`` into a real copy of its target; returns the path."""
    path = root / rel
    target = path.resolve()
    path.unlink()
    shutil.copyfile(target, path)
    return path
