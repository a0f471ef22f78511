"""pipkit: camera-only end-to-end perception and motion prediction (PIP)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("pipkit")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
