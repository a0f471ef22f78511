"""The Motion Interactor of PIP: agent x mode motion queries that attend to the online map.

    agent_queries (B, N_A, C) + K mode queries (orthogonal init)
      -> motion queries (B, N_A, K, C) -> self-attention over the N_A * K tokens, FFN  [q_sa]
    map_pts (B, N_I, N_P, 2), map_point_feats -> map encoder, ONCE -> (B, N_I, C)     [v]
    agent-wise normalization: map points relative to each agent, (B, N_A, N_I, N_P, 2)
    closest point of every instance to every agent -> distance -> map filter -> mask (B, N_A, N_I)
    interaction PE: MLP(closest point) added to the keys -> (B, N_A, N_I, C)          [k]
      (added after the key projection, an equivalent parametrization; see _MapCrossAttention)
    cross-attention of each agent's K queries to its kept instances (B * N_A groups) [q_ca]
    -> motion_queries = concat(q_sa, q_ca) (B, N_A, K, 2C)

Ablation switches (the paper's tables): ``agent_wise_normalization`` off uses ego-frame
points for the PE; ``interaction_pe`` off adds no PE; ``motion_map_interaction`` off makes
``q_ca`` zeros and ignores every map input (the mask returned is then all False).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from pipkit.bases import MapEncoder, MapFilter


@dataclass
class InteractorOutput:
    """What :class:`MotionInteractor` returns; also readable as ``out["motion_queries"]``.

    Attributes:
        motion_queries: ``(B, N_A, K, 2C)`` concat(self-attention output, cross-attention output).
        attn: ``(B, N_A, K, N_I)`` cross-attention weights averaged over heads, zero where masked.
        mask: ``(B, N_A, N_I)`` bool, the instances each agent attended to (filter AND validity).
    """

    motion_queries: torch.Tensor
    attn: torch.Tensor
    mask: torch.Tensor

    def __getitem__(self, key: str) -> torch.Tensor:
        if key not in ("motion_queries", "attn", "mask"):
            raise KeyError(key)
        return getattr(self, key)

    def keys(self) -> tuple[str, ...]:
        return ("motion_queries", "attn", "mask")


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim restricted to ``mask``; a row with nothing kept is all zeros.

    Args:
        logits: ``(..., N)``.
        mask: bool, broadcastable to ``logits``; True = may attend.

    Returns:
        ``(..., N)``, rows sum to 1 (or 0 where the row is fully masked); never NaN.
    """
    fill = torch.finfo(logits.dtype).min
    weights = logits.masked_fill(~mask, fill).softmax(dim=-1)
    return weights * mask.to(weights.dtype)


class _MapCrossAttention(nn.Module):
    """Multi-head attention of each agent's K queries to the map instances, B * N_A groups at once.

    Keys and values come from the agent-independent map features ``(B, N_I, C)``; the
    per-agent positional encoding ``key_pe (B, N_A, N_I, C)`` is added to the projected keys.
    ``k_proj(v + pe) = k_proj(v) + W_k pe`` and the PE's last layer is linear, so adding it after
    the projection is the same family of functions as adding it to the keys before, without a
    (B, N_A, N_I, C) x (C, C) projection.
    """

    def __init__(self, embed_dims: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        if embed_dims % num_heads != 0:
            raise ValueError(f"embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.q_proj = nn.Linear(embed_dims, embed_dims)
        self.k_proj = nn.Linear(embed_dims, embed_dims)
        self.v_proj = nn.Linear(embed_dims, embed_dims)
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        self.attn_drop = nn.Dropout(dropout)

    def forward(
        self, query: torch.Tensor, value: torch.Tensor, mask: torch.Tensor, key_pe: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """query (B, N_A, K, C), value (B, N_I, C), mask (B, N_A, N_I), key_pe (B, N_A, N_I, C) or None
        -> out (B, N_A, K, C), weights averaged over heads (B, N_A, K, N_I)."""
        b, n_a, k, c = query.shape
        n_i, h = value.shape[1], self.num_heads
        d = c // h
        q = self.q_proj(query).view(b, n_a, k, h, d).permute(0, 1, 3, 2, 4)  # (B, N_A, H, K, d)
        key = self.k_proj(value)[:, None]  # (B, 1, N_I, C)
        if key_pe is not None:
            key = key + key_pe  # (B, N_A, N_I, C)
        kk = key.view(b, key.shape[1], n_i, h, d).permute(0, 1, 3, 4, 2)  # (B, N_A | 1, H, d, N_I)
        v = self.v_proj(value).view(b, 1, n_i, h, d).permute(0, 1, 3, 2, 4)  # (B, 1, H, N_I, d)
        logits = torch.matmul(q, kk) / math.sqrt(d)  # (B, N_A, H, K, N_I)
        weights = masked_softmax(logits, mask[:, :, None, None, :])
        out = torch.matmul(self.attn_drop(weights), v)  # (B, N_A, H, K, d)
        out = self.out_proj(out.permute(0, 1, 3, 2, 4).reshape(b, n_a, k, c))
        return out, weights.mean(dim=2)


class MotionInteractor(nn.Module):
    """PIP's Motion Interactor (see the module docstring).

    Args:
        embed_dims: C of agent queries, map point features and motion queries.
        num_modes: K learnable mode queries.
        num_heads: heads of the self- and cross-attention.
        map_encoder: a registered :class:`~pipkit.bases.MapEncoder` mapping
            ``(B, N_I, N_P, 2), (B, N_I, N_P, C) -> (B, N_I, C)``.
        map_filter: a registered :class:`~pipkit.bases.MapFilter`.
        agent_wise_normalization: PE input in agent-centric coordinates (p_M - p_A); off: ego frame.
        interaction_pe: add MLP(closest point) to the keys.
        motion_map_interaction: off -> the cross-attention half of the output is zeros.
        dropout: dropout of attention weights and FFN.
    """

    def __init__(
        self,
        embed_dims: int,
        num_modes: int,
        num_heads: int,
        map_encoder: MapEncoder,
        map_filter: MapFilter,
        agent_wise_normalization: bool = True,
        interaction_pe: bool = True,
        motion_map_interaction: bool = True,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        c = int(embed_dims)
        self.embed_dims, self.num_modes = c, int(num_modes)
        self.agent_wise_normalization = bool(agent_wise_normalization)
        self.interaction_pe = bool(interaction_pe)
        self.motion_map_interaction = bool(motion_map_interaction)
        self.map_encoder, self.map_filter = map_encoder, map_filter
        self.mode_queries = nn.Parameter(torch.empty(self.num_modes, c))
        nn.init.orthogonal_(self.mode_queries)
        self.self_attn = nn.MultiheadAttention(c, num_heads, dropout=dropout, batch_first=True)
        self.norm_sa = nn.LayerNorm(c)
        self.ffn = nn.Sequential(
            nn.Linear(c, 2 * c), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(2 * c, c), nn.Dropout(dropout)
        )
        self.norm_ffn = nn.LayerNorm(c)
        self.pe = nn.Sequential(nn.Linear(2, c), nn.LayerNorm(c), nn.ReLU(inplace=True), nn.Linear(c, c))
        self.cross_attn = _MapCrossAttention(c, num_heads, dropout)
        self.norm_ca = nn.LayerNorm(c)

    def forward(
        self,
        agent_queries: torch.Tensor,
        agent_xy: torch.Tensor,
        map_pts: torch.Tensor,
        map_point_feats: torch.Tensor,
        map_scores: torch.Tensor,
        map_valid: torch.Tensor | None = None,
    ) -> InteractorOutput:
        """Interact agents with the map.

        Args:
            agent_queries: ``(B, N_A, C)`` the det head's last-layer queries.
            agent_xy: ``(B, N_A, 2)`` predicted agent centres, ego frame, metres.
            map_pts: ``(B, N_I, N_P, 2)`` ego frame, metres.
            map_point_feats: ``(B, N_I, N_P, C)``.
            map_scores: ``(B, N_I)`` max class probability of each instance.
            map_valid: ``(B, N_I)`` bool, False for padded instances; None = all valid.

        Returns:
            :class:`InteractorOutput` (``motion_queries (B, N_A, K, 2C)``, ``attn (B, N_A, K, N_I)``,
            ``mask (B, N_A, N_I)``).
        """
        b, n_a, c = agent_queries.shape
        if c != self.embed_dims:
            raise ValueError(f"agent_queries have {c} channels, the interactor expects {self.embed_dims}")
        q_sa = self._self_interact(agent_queries)  # (B, N_A, K, C)
        n_i = map_pts.shape[1]
        if not self.motion_map_interaction:
            attn = q_sa.new_zeros(b, n_a, self.num_modes, n_i)
            mask = torch.zeros(b, n_a, n_i, dtype=torch.bool, device=q_sa.device)
            return InteractorOutput(torch.cat([q_sa, torch.zeros_like(q_sa)], dim=-1), attn, mask)
        closest_xy, closest_dist = self._closest_points(agent_xy, map_pts)
        if map_valid is not None:
            valid = map_valid.to(torch.bool)[:, None, :]  # (B, 1, N_I)
            closest_dist = closest_dist.masked_fill(~valid, float("inf"))
        mask = self.map_filter(map_scores, closest_dist).to(torch.bool)
        if map_valid is not None:
            mask = mask & valid
        values = self.map_encoder(map_pts, map_point_feats)  # (B, N_I, C), once: independent of the agent
        key_pe = self.pe(closest_xy) if self.interaction_pe else None  # (B, N_A, N_I, C)
        q_ca, attn = self.cross_attn(q_sa, values, mask, key_pe)
        has_key = mask.any(dim=-1)[:, :, None, None].to(q_ca.dtype)  # (B, N_A, 1, 1)
        q_ca = self.norm_ca(q_ca) * has_key  # an agent with no instance gets exact zeros
        return InteractorOutput(torch.cat([q_sa, q_ca], dim=-1), attn, mask)

    def _self_interact(self, agent_queries: torch.Tensor) -> torch.Tensor:
        """(B, N_A, C) -> motion queries after self-attention over all N_A * K tokens and FFN (B, N_A, K, C)."""
        b, n_a, c = agent_queries.shape
        q = agent_queries[:, :, None, :] + self.mode_queries[None, None]  # (B, N_A, K, C)
        tokens = q.reshape(b, n_a * self.num_modes, c)
        sa, _ = self.self_attn(tokens, tokens, tokens, need_weights=False)
        tokens = self.norm_sa(tokens + sa)
        tokens = self.norm_ffn(tokens + self.ffn(tokens))
        return tokens.view(b, n_a, self.num_modes, c)

    def _closest_points(self, agent_xy: torch.Tensor, map_pts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Closest point of every instance to every agent.

        Args:
            agent_xy: ``(B, N_A, 2)``; map_pts: ``(B, N_I, N_P, 2)``.

        Returns:
            ``closest_xy (B, N_A, N_I, 2)`` (agent-centric p_M - p_A with agent-wise
            normalization, else ego frame) and ``closest_dist_m (B, N_A, N_I)``.
        """
        rel = map_pts[:, None] - agent_xy[:, :, None, None, :]  # (B, N_A, N_I, N_P, 2)
        dist = rel.detach().norm(dim=-1)  # (B, N_A, N_I, N_P); only the (boolean) filter uses it
        closest_dist, idx = dist.min(dim=-1)
        src = rel if self.agent_wise_normalization else map_pts[:, None].expand_as(rel)
        gather_idx = idx[..., None, None].expand(*idx.shape, 1, 2)
        closest_xy = src.gather(-2, gather_idx).squeeze(-2)
        return closest_xy, closest_dist
