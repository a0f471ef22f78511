"""Measurement tools that run beside a model (memory accounting of a training step)."""

from pipkit.profiling.memory import MemoryReport, MemoryTracker, StageMemory, cuda_autocast_policy, fake_copy

__all__ = ["MemoryReport", "MemoryTracker", "StageMemory", "cuda_autocast_policy", "fake_copy"]
