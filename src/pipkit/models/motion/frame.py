"""Agent frames for motion: x along the way an agent moves (or faces), y to its left.

A trajectory decoder that predicts in the agent frame (``traj_decoder.agent_frame=true``) sees
every agent as driving along +x, so "go on at this speed", "turn left" and "stop" are the same
offsets whichever way the agent heads on the ego's map, and its mode scores choose among those
rather than among directions (MTR, Wayformer and MultiPath normalize agents the same way).

The frame's yaw is the direction of the agent's velocity where it moves at least
``min_speed_mps`` (a standing agent's velocity has no direction), else its box yaw. The GT side
(:func:`pipkit.losses.anchors.endpoint_displacements` with ``frame="agent"``) uses the same rule
on the GT velocity and yaw; the model uses its own detached predictions.
"""

from __future__ import annotations

import torch

FRAMES = ("ego", "agent")
"""The axes motion offsets and endpoint anchors may be in: the ego's, or each agent's (this module)."""


def agent_frame_yaw(velocity_mps: torch.Tensor, yaw_rad: torch.Tensor, min_speed_mps: float) -> torch.Tensor:
    """``(...)`` yaw (rad, ego frame) of each agent's frame.

    Args:
        velocity_mps: ``(..., 2)`` ego-frame (vx, vy).
        yaw_rad: ``(...)`` box yaw, used where the speed is below ``min_speed_mps``.
        min_speed_mps: the speed from which the velocity's direction is the frame's x axis.
    """
    moving = velocity_mps.norm(dim=-1) >= float(min_speed_mps)
    return torch.where(moving, torch.atan2(velocity_mps[..., 1], velocity_mps[..., 0]), yaw_rad)


def rotate_xy(xy: torch.Tensor, yaw_rad: torch.Tensor) -> torch.Tensor:
    """Vectors ``(..., 2)`` rotated by ``yaw_rad``, whose shape is a prefix of ``xy``'s leading dims
    (missing trailing dims broadcast): an agent-frame vector -> ego frame with the agent's yaw,
    ego -> agent frame with minus it."""
    while yaw_rad.dim() < xy.dim() - 1:
        yaw_rad = yaw_rad.unsqueeze(-1)
    cos, sin = yaw_rad.cos().to(xy.dtype), yaw_rad.sin().to(xy.dtype)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


__all__ = ["FRAMES", "agent_frame_yaw", "rotate_xy"]
