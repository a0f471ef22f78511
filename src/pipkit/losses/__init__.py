"""Losses: sigmoid focal loss, Hungarian matching (boxes; permutation-equivalent polylines), and
the per-task detection / map losses (:mod:`pipkit.losses.det_map`)."""
