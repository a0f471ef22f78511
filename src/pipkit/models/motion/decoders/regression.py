"""The regression trajectory decoder: MLPs from each mode's query to offsets and a score.

Input: the Motion Interactor's ``motion_queries (B, N_A, K, 2 * embed_dims)`` (concat of its
self- and cross-attention halves). Output: ``traj (B, N_A, K, T_f, 2)`` per-step offsets in
metres along the ego-frame axes (step t is pos_t - pos_{t-1}, pos_{-1} the agent centre) and
``mode_logits (B, N_A, K)``. :func:`cumulate` turns offsets into absolute positions.

With ``agent_frame`` the MLP's offsets (and its velocity input) are in each agent's frame
(:mod:`pipkit.models.motion.frame`: x along its predicted velocity, or its box yaw when it
stands) and are rotated to the ego axes; the frame's yaw is returned as
``agent_frame_yaw_rad (B, N_A)``, which the anchor assignment of the motion loss reads with
``loss.motion.anchor_frame=agent``.
"""

from __future__ import annotations

import torch
from torch import nn

from pipkit.bases import TrajDecoder
from pipkit.models.motion.frame import agent_frame_yaw, rotate_xy
from pipkit.models.output import MotionContext, cumulate  # noqa: F401  (cumulate re-exported)
from pipkit.registry import register


def _mlp(in_dims: int, hidden_dims: int, out_dims: int, out_bias: bool = True) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dims, hidden_dims),
        nn.LayerNorm(hidden_dims),
        nn.ReLU(inplace=True),
        nn.Linear(hidden_dims, hidden_dims),
        nn.LayerNorm(hidden_dims),
        nn.ReLU(inplace=True),
        nn.Linear(hidden_dims, out_dims, bias=out_bias),
    )


VELOCITY_UNIT_MPS = 5.0
"""Scale of the velocity features of ``velocity_input``."""
ANCHOR_UNIT_M = 20.0
"""Scale of the anchor features of ``anchors_m``."""


@register("traj_decoder", "regression")
class RegressionDecoder(TrajDecoder):
    """Per-mode MLP regression of T_f offsets and a mode score.

    Args:
        embed_dims: C of the model; the input queries have ``2 * embed_dims`` channels
            (the interactor's concat of self- and cross-attention outputs).
        num_modes: K.
        num_future_steps: T_f.
        hidden_dims: width of both MLPs; None = ``2 * embed_dims``.
        offset_scale_m: the offsets are the MLP's output times this (metres per unit; 1.0:
            raw metres). Steps of a moving car are 3-8 m; under Adam an output started near 0
            moves about ``lr`` per step, so a larger unit reaches them in fewer steps.
        velocity_prior: add the constant-velocity step ``context.agent_velocity_mps * step_s``
            to every step of every mode, so the MLP regresses the residual from a
            constant-velocity path (off: the MLP's offsets alone, as PIP).
        step_s: time between future steps (2 Hz key frames: 0.5 s); used by ``velocity_prior``.
        velocity_input: both MLPs also read the agent's velocity (``context.agent_velocity_mps``
            as ``(vx, vy, speed) / 5 m/s``), so the offsets and the mode scores can depend on
            which way and how fast the det head saw the agent move (the motion queries come from
            the det queries, which need not carry it).
        agent_frame: the MLP's offsets and velocity features are in each agent's frame (x along
            its predicted velocity where it moves at ``frame_min_speed_mps`` or faster, else
            along its predicted box yaw), rotated to the ego axes after the MLP; needs
            ``context.agent_velocity_mps`` and ``context.agent_yaw_rad``. Off: ego axes (PIP).
        frame_min_speed_mps: the speed from which the velocity gives the agent frame.
        anchors_m: ``(K, 2)`` endpoint anchors, one per mode (the motion loss's
            ``loss.motion.anchors_m``, in the decoder's frame), or None. Given, both MLPs of mode
            k also read where its anchor lies from the constant-velocity endpoint (velocity ×
            the horizon; needs ``velocity_input``): ``(a_k - v T, |a_k - v T|) / 20 m``, so the
            score can rank the modes by how well each one's manoeuvre fits the perceived motion
            (MTR's intention queries carry their intention point likewise), rather than learn
            which learnt mode query means which direction.
    """

    def __init__(
        self,
        embed_dims: int,
        num_modes: int,
        num_future_steps: int,
        hidden_dims: int | None = None,
        offset_scale_m: float = 1.0,
        velocity_prior: bool = False,
        step_s: float = 0.5,
        velocity_input: bool = False,
        agent_frame: bool = False,
        frame_min_speed_mps: float = 1.0,
        anchors_m: list[list[float]] | None = None,
    ) -> None:
        super().__init__()
        self.in_dims = 2 * int(embed_dims)
        self.num_modes = int(num_modes)
        self.num_future_steps = int(num_future_steps)
        if not offset_scale_m > 0:
            raise ValueError(f"offset_scale_m must be positive, got {offset_scale_m}")
        self.offset_scale_m = float(offset_scale_m)
        if not step_s > 0:
            raise ValueError(f"step_s must be positive, got {step_s}")
        self.velocity_prior, self.step_s = bool(velocity_prior), float(step_s)
        self.velocity_input = bool(velocity_input)
        if not frame_min_speed_mps >= 0:
            raise ValueError(f"frame_min_speed_mps must be >= 0, got {frame_min_speed_mps}")
        self.agent_frame, self.frame_min_speed_mps = bool(agent_frame), float(frame_min_speed_mps)
        hidden = int(hidden_dims) if hidden_dims is not None else self.in_dims
        anchors = None
        if anchors_m is not None:
            try:
                anchors = torch.as_tensor(anchors_m, dtype=torch.float32)
            except (TypeError, ValueError, RuntimeError):
                anchors = torch.full((0,), float("nan"))
            if anchors.shape != (self.num_modes, 2) or not torch.isfinite(anchors).all():
                raise ValueError(f"anchors_m must be {self.num_modes} finite (x, y) pairs (one per mode), "
                                 f"got {anchors_m}")
            if not self.velocity_input:
                raise ValueError("anchors_m needs velocity_input=true (its features are relative to the "
                                 "constant-velocity endpoint)")
        self.register_buffer("anchors_m", anchors, persistent=False)
        mlp_in = self.in_dims + (3 if self.velocity_input else 0) + (3 if anchors is not None else 0)
        self.reg = _mlp(mlp_in, hidden, self.num_future_steps * 2)
        # no output bias: a bias shared by the K modes cancels in the softmax over modes
        self.cls = _mlp(mlp_in, hidden, 1, out_bias=False)

    def forward(self, motion_queries: torch.Tensor, context: MotionContext | None = None) -> dict[str, torch.Tensor]:
        """``motion_queries (B, N_A, K, 2C)`` -> ``traj (B, N_A, K, T_f, 2)``, ``mode_logits (B, N_A, K)``
        (and ``agent_frame_yaw_rad (B, N_A)`` with ``agent_frame``).

        ``context`` is used only for the agent's velocity and yaw (``velocity_prior``,
        ``velocity_input``, ``agent_frame``): the queries already carry the map through the
        interactor."""
        if motion_queries.dim() != 4 or motion_queries.shape[-1] != self.in_dims:
            raise ValueError(
                f"regression decoder expects (B, N_A, K, {self.in_dims}) = 2 * embed_dims channels, "
                f"got {tuple(motion_queries.shape)}"
            )
        if motion_queries.shape[2] != self.num_modes:
            raise ValueError(f"regression decoder built for {self.num_modes} modes, got {motion_queries.shape[2]}")
        velocity = None
        if self.velocity_prior or self.velocity_input or self.agent_frame:
            if context is None or context.agent_velocity_mps is None:
                raise ValueError("regression decoder with velocity_prior / velocity_input / agent_frame needs "
                                 "MotionContext.agent_velocity_mps")
            velocity = context.agent_velocity_mps.to(motion_queries)  # (B, N_A, 2)
        extras: dict[str, torch.Tensor] = {}
        if self.agent_frame:
            if context.agent_yaw_rad is None:
                raise ValueError("regression decoder with agent_frame needs MotionContext.agent_yaw_rad")
            yaw = agent_frame_yaw(velocity, context.agent_yaw_rad.to(velocity), self.frame_min_speed_mps)
            extras["agent_frame_yaw_rad"] = yaw
        x = motion_queries
        if self.velocity_input:
            v_in = rotate_xy(velocity, -yaw) if self.agent_frame else velocity
            feats = torch.cat([v_in, velocity.norm(dim=-1, keepdim=True)], dim=-1) / VELOCITY_UNIT_MPS
            x = torch.cat([x, feats[:, :, None].expand(-1, -1, x.shape[2], -1)], dim=-1)
            if self.anchors_m is not None:
                horizon_s = self.step_s * self.num_future_steps
                gap = self.anchors_m.to(v_in)[None, None] - (v_in * horizon_s)[:, :, None]  # (B, N_A, K, 2)
                x = torch.cat([x, torch.cat([gap, gap.norm(dim=-1, keepdim=True)], dim=-1) / ANCHOR_UNIT_M], dim=-1)
        traj = self.reg(x).unflatten(-1, (self.num_future_steps, 2)) * self.offset_scale_m
        if self.agent_frame:
            traj = rotate_xy(traj, yaw)
        if self.velocity_prior:
            traj = traj + (velocity * self.step_s)[:, :, None, None, :]
        return {"traj": traj, "mode_logits": self.cls(x).squeeze(-1), **extras}
