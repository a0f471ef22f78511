"""The Motion Interactor of PIP: agent x mode motion queries that attend to the online map.

    agent_queries (B, N_A, C) + K mode queries (orthogonal init)
      -> motion queries (B, N_A, K, C) -> self-attention over the N_A * K tokens, FFN  [q_sa]
    closest point of every instance to every agent -> distance -> map filter -> mask (B, N_A, N_I)
    interaction PE: MLP(closest point, agent-centric) added to the keys -> (B, N_A, N_I, C)  [k]
      (added after the key projection, an equivalent parametrization; see _MapCrossAttention)
    map encoder (VectorNet) -> keys / values                                           [v]
      predicted map: map_pts (B, N_I, N_P, 2) ego frame + map_point_feats, ONCE -> (B, N_I, C)
      HD map (map_source=gt): each agent's normalized map (B, N_A, N_I, N_P, 2), one call
        -> (B, N_A, N_I, C); the filtered-out elements are encoded too and masked in the attention
    cross-attention of each agent's K queries to its kept instances (B * N_A groups), add & norm,
      FFN, add & norm                                                                  [q_ca]
    -> motion_queries = concat(q_sa, q_ca) (B, N_A, K, 2C)

From the paper (PIP, arXiv 2212.02181, the Motion Interactor):

- "motion queries" = agent queries + mode queries; self-attention among the motion queries is the
  agent-agent interaction (:meth:`MotionInteractor._self_interact`).
- cross-attention from the motion queries to the map elements is the agent-map interaction; its
  keys / values are the VectorNet encodings of the (filtered, normalized) map plus an interaction
  positional encoding of the map elements relative to the agent, and
  ``Q^CA = FFN(CrossAttention(Q, K, V))`` (:meth:`MotionInteractor._map_interact`).
- the outputs of the self- and cross-attention are concatenated into the motion queries that the
  trajectory decoder decodes.
- agent-wise normalization: the map is transformed into each agent's coordinate frame (centred
  at its predicted position, rotated by its heading); agent-wise filtering keeps only the map
  elements within a range of each agent.
- the HD-map row (Table 2): the GT map goes through the same agent-wise normalization and
  filtering as the predicted map, then VectorNet.

Agent-wise normalization, exactly (``agent_wise_normalization``, ``model.agent_wise_normalization``;
p_M a map point, p_A / psi_A the agent's predicted centre / box yaw, detached; R(a) the rotation by a)::

    quantity                          path        switch on                       switch off
    --------------------------------  ----------  ------------------------------  ----------------------
    PE input (each instance's         predicted   p_M - p_A (ego axes)            p_M (ego frame)
      closest point to the agent)     HD map      p_M - p_A (ego axes)            p_M (ego frame)
    VectorNet input points            predicted   p_M, ego frame, once per map    the same (unchanged)
                                      HD map      R(-psi_A)(p_M - p_A), per agent p_M, ego frame, once per map
    filter distance |p_M - p_A|       both        agent-relative                  the same (the filter is
                                                                                  its own switch, map_filter)
    trajectory outputs and targets    both        per-step offsets, ego axes      the same
      (decoder, loss.motion)                      (step 0 from the agent centre)

So the switch changes exactly two things: the PE input on both paths and the VectorNet input on
the HD-map path. Why the rest stays:

- The predicted map's VectorNet input stays ego-frame (as before this change): its point features
  are the map queries', computed on the ego BEV, so agent-centric positions would not make the
  encoding agent-invariant, and it keeps one encoding per map instead of one per agent.
- The PE is translation-only on both paths (as on the predicted path before), so the two rows of
  Table 2 differ only in the map they read and in how VectorNet sees it.
- The trajectories are per-step offsets (step t = pos_t - pos_{t-1}, pos_{-1} = the agent's
  centre) in every row of Table 1: they are the decoders' output parametrization and the motion
  loss's target (:func:`pipkit.losses.motion.gt_offsets`), translation-relative by construction,
  not part of the map normalization the table ablates. Turning them into each agent's frame is a
  separate option: ``model.traj_decoder.agent_frame=true`` with ``loss.motion.anchor_frame=agent``
  (:mod:`pipkit.models.motion.frame`).

Ablation switches (the paper's tables): ``agent_wise_normalization`` as in the table;
``interaction_pe`` off adds no PE; ``motion_map_interaction`` off makes ``q_ca`` zeros and
ignores every map input (the mask returned is then all False).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from pipkit.bases import MapEncoder, MapFilter
from pipkit.errors import ConfigError
from pipkit.models.motion.frame import to_agent_frame
from pipkit.validation import check_choice

MAP_SOURCES = ("predicted", "gt")
"""What the interactor reads: the map head's instances, or the batch's GT (HD) map elements."""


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

    Keys and values come from the map features, agent-independent ``(B, N_I, C)`` (the predicted
    map) or per agent ``(B, N_A, N_I, C)`` (the normalized HD map); the per-agent positional
    encoding ``key_pe (B, N_A, N_I, C)`` is added to the projected keys.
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
        """query (B, N_A, K, C), value (B, N_I, C) or (B, N_A, N_I, C), mask (B, N_A, N_I),
        key_pe (B, N_A, N_I, C) or None -> out (B, N_A, K, C), weights averaged over heads (B, N_A, K, N_I)."""
        b, n_a, k, c = query.shape
        n_i, h = value.shape[-2], self.num_heads
        d = c // h
        q = self.q_proj(query).view(b, n_a, k, h, d).permute(0, 1, 3, 2, 4)  # (B, N_A, H, K, d)
        if value.dim() == 3:  # one encoding per map, shared by the agents
            key = self.k_proj(value)[:, None]  # (B, 1, N_I, C)
            v = self.v_proj(value).view(b, 1, n_i, h, d).permute(0, 1, 3, 2, 4)  # (B, 1, H, N_I, d)
        else:  # one encoding per agent
            key = self.k_proj(value)  # (B, N_A, N_I, C)
            v = self.v_proj(value).view(b, n_a, n_i, h, d).permute(0, 1, 3, 2, 4)  # (B, N_A, H, N_I, d)
        if key_pe is not None:
            key = key + key_pe  # (B, N_A, N_I, C)
        kk = key.view(b, key.shape[1], n_i, h, d).permute(0, 1, 3, 4, 2)  # (B, N_A | 1, H, d, N_I)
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
            ``(..., N_I, N_P, 2), (..., N_I, N_P, F) -> (..., N_I, C)``.
        map_filter: a registered :class:`~pipkit.bases.MapFilter`.
        agent_wise_normalization: the agent-centric quantities of the module docstring's table
            (PE input p_M - p_A; on the HD-map path also VectorNet's input R(-psi_A)(p_M - p_A));
            off: both in the ego frame.
        interaction_pe: add MLP(closest point) to the keys.
        motion_map_interaction: off -> the cross-attention half of the output is zeros.
        map_source: ``predicted`` (VectorNet once per map on the map head's ego-frame instances and
            point features) or ``gt`` (the HD-map row: VectorNet per agent on the normalized GT
            elements; needs ``agent_yaw_rad`` in :meth:`forward` with agent-wise normalization).
        dropout: dropout of attention weights and FFNs.

    Both FFNs (after the self-attention and after the cross-attention) are
    ``Linear(C, 2C) -> ReLU -> Dropout -> Linear(2C, C) -> Dropout`` with a post-norm residual,
    the width pipkit's other transformer layers use (BEVFormer's encoder layer, the heads'
    decoder layers: ``2 * embed_dims``).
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
        map_source: str = "predicted",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        check_choice("model.map_source", map_source, MAP_SOURCES, error=ConfigError)
        c = int(embed_dims)
        self.embed_dims, self.num_modes = c, int(num_modes)
        self.agent_wise_normalization = bool(agent_wise_normalization)
        self.interaction_pe = bool(interaction_pe)
        self.motion_map_interaction = bool(motion_map_interaction)
        self.map_source = map_source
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
        # Built after every other part, so a seeded model initializes those exactly as before the FFN.
        self.ffn_ca = nn.Sequential(
            nn.Linear(c, 2 * c), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(2 * c, c), nn.Dropout(dropout)
        )
        self.norm_ffn_ca = nn.LayerNorm(c)

    def forward(
        self,
        agent_queries: torch.Tensor,
        agent_xy: torch.Tensor,
        map_pts: torch.Tensor,
        map_point_feats: torch.Tensor,
        map_scores: torch.Tensor,
        map_valid: torch.Tensor | None = None,
        agent_yaw_rad: torch.Tensor | None = None,
    ) -> InteractorOutput:
        """Interact agents with the map.

        Args:
            agent_queries: ``(B, N_A, C)`` the det head's last-layer queries.
            agent_xy: ``(B, N_A, 2)`` predicted agent centres, ego frame, metres.
            map_pts: ``(B, N_I, N_P, 2)`` ego frame, metres.
            map_point_feats: ``(B, N_I, N_P, F)`` (the map encoder's ``in_point_feats``).
            map_scores: ``(B, N_I)`` max class probability of each instance.
            map_valid: ``(B, N_I)`` bool, False for padded instances; None = all valid.
            agent_yaw_rad: ``(B, N_A)`` predicted headings (rad, ego frame); read only on the HD-map
                path with agent-wise normalization, where it is required.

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
        # PIP: agent-wise filtering keeps only the map elements within a range of each agent.
        mask = self.map_filter(map_scores, closest_dist).to(torch.bool)
        if map_valid is not None:
            mask = mask & valid
        values = self._encode_map(map_pts, map_point_feats, agent_xy, agent_yaw_rad)
        key_pe = self.pe(closest_xy) if self.interaction_pe else None  # (B, N_A, N_I, C)
        q_ca, attn = self._map_interact(q_sa, values, mask, key_pe)
        return InteractorOutput(torch.cat([q_sa, q_ca], dim=-1), attn, mask)

    def _encode_map(
        self,
        map_pts: torch.Tensor,
        map_point_feats: torch.Tensor,
        agent_xy: torch.Tensor,
        agent_yaw_rad: torch.Tensor | None,
    ) -> torch.Tensor:
        """VectorNet encodings, the keys / values of the cross-attention (the module docstring's table).

        Predicted map, or either path without agent-wise normalization: one encoding per map of the
        ego-frame points, ``(B, N_I, C)``. HD map with agent-wise normalization (PIP: the GT map
        goes through the same agent-wise normalization and filtering as the predicted map, then
        VectorNet): each agent's normalized map ``R(-psi_A)(p_M - p_A)`` encoded in one call,
        ``(B, N_A, N_I, N_P, 2) -> (B, N_A, N_I, C)``; the elements the filter dropped are encoded
        too and masked out of the attention (dense shapes, no loop over agents, no host sync).
        """
        if self.map_source == "predicted" or not self.agent_wise_normalization:
            return self.map_encoder(map_pts, map_point_feats)  # (B, N_I, C), once: independent of the agent
        if agent_yaw_rad is None:
            raise ValueError("the interactor's HD-map path with agent-wise normalization needs agent_yaw_rad (B, N_A)")
        b, n_a = agent_xy.shape[:2]
        local = to_agent_frame(map_pts, agent_xy, agent_yaw_rad.to(map_pts.dtype))  # (B, N_A, N_I, N_P, 2)
        feats = map_point_feats[:, None]  # (B, 1, N_I, N_P, F): the element's own, the same for every agent
        if not getattr(self.map_encoder, "broadcasts_point_feats", False):
            feats = feats.expand(b, n_a, *feats.shape[2:])
        return self.map_encoder(local, feats)  # (B, N_A, N_I, C)

    def _map_interact(
        self, q_sa: torch.Tensor, values: torch.Tensor, mask: torch.Tensor, key_pe: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The agent-map interaction, PIP's ``Q^CA = FFN(CrossAttention(Q, K, V))``:
        ``h = Norm(CrossAttention(q_sa, values + PE))``, then ``Q^CA = Norm(h + FFN(h))``.

        No residual to ``q_sa`` around the cross-attention: ``q_sa`` is the other half of the
        concatenation. An agent without any kept instance gets exact zeros. Returns
        ``q_ca (B, N_A, K, C)`` and the head-averaged weights ``(B, N_A, K, N_I)``."""
        q_ca, attn = self.cross_attn(q_sa, values, mask, key_pe)
        q_ca = self.norm_ca(q_ca)
        q_ca = self.norm_ffn_ca(q_ca + self.ffn_ca(q_ca))
        has_key = mask.any(dim=-1)[:, :, None, None].to(q_ca.dtype)  # (B, N_A, 1, 1)
        return q_ca * has_key, attn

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
