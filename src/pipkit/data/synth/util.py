"""Small deterministic helpers shared by the generator modules."""

from __future__ import annotations

import hashlib

import numpy as np


def make_token(*parts: object) -> str:
    """A 32-hex-digit token derived from ``parts`` (stable across runs and processes)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def rng_for(*parts: object) -> np.random.Generator:
    """A numpy Generator seeded from ``parts`` (independent of call order)."""
    seed = int.from_bytes(hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()[:8], "little")
    return np.random.default_rng(seed)


def rnd(value: float, ndigits: int = 5) -> float:
    """Round a float for JSON output (keeps the files small and readable)."""
    return round(float(value), ndigits)
