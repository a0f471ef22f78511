"""Trajectory decoders (``traj_decoder`` registry kind) and shared helpers."""

from pipkit.models.motion.decoders.regression import RegressionDecoder, cumulate

__all__ = ["RegressionDecoder", "cumulate"]
