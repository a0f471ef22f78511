"""The goal (TNT / DenseTNT) and heatmap (HOME) trajectory decoders: contract, selection, losses, end to end."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F

import pipkit.models.motion.decoders.goal as goal_mod
import pipkit.models.motion.decoders.heatmap as heatmap_mod  # noqa: F401  (registers "heatmap")
from pipkit import registry
from pipkit.bases import TrajDecoder
from pipkit.commands.build import build_module
from pipkit.config import compose
from pipkit.data.types import collate_samples
from pipkit.losses.motion import MatchedAgents, gather_matched, winner_take_all_loss
from pipkit.models.motion.decoders.goal import (
    GoalDecoder,
    endpoint_targets,
    grid_candidates,
    nearest_candidate,
    select_goals_nms,
)
from pipkit.models.motion.decoders.heatmap import HeatmapDecoder, cell_centres, greedy_coverage
from pipkit.models.output import MotionContext, cumulate
from test_pip import TINY, sample  # the tiny PIP of tests/test_pip.py (tests/ is on sys.path)

C, K, T_F = 16, 4, 6
B, N_A, N_I, N_P = 2, 5, 4, 3
NAMES = ["goal", "heatmap"]
SMALL = {  # small grids: the tests run on two busy cores
    "goal": {"grid_extent_m": 40.0, "grid_step_m": 4.0, "nms_radius_m": 3.0},
    "heatmap": {"heatmap_shape": [20, 20], "extent_m": [40.0, 40.0], "cover_radius_m": 3.0},
}


pytestmark = pytest.mark.usefixtures("one_thread")


def make(name: str, **kw) -> TrajDecoder:
    torch.manual_seed(0)
    args = {"embed_dims": C, "num_modes": K, "num_future_steps": T_F, **SMALL[name], **kw}
    return {"goal": GoalDecoder, "heatmap": HeatmapDecoder}[name](**args)


def make_context(seed: int = 0, keep: float = 0.5) -> MotionContext:
    g = torch.Generator().manual_seed(seed)
    return MotionContext(
        agent_xy=torch.randn(B, N_A, 2, generator=g) * 5,
        map_pts=torch.randn(B, N_I, N_P, 2, generator=g) * 8,
        map_mask=torch.rand(B, N_A, N_I, generator=g) < keep,
        map_scores=torch.rand(B, N_I, generator=g),
    )


def queries(seed: int = 1) -> torch.Tensor:
    return torch.randn(B, N_A, K, 2 * C, generator=torch.Generator().manual_seed(seed))


def gt_lists(centre: torch.Tensor, future: torch.Tensor, valid: torch.Tensor, agents: list[tuple[int, int]]) -> tuple:
    """Per-sample (assignment, boxes, labels, future, valid) lists with GT row i matched to query agents[i]."""
    assignment, boxes, labels, fut, val = [], [], [], [], []
    for b in range(B):
        rows = [i for i, (bb, _) in enumerate(agents) if bb == b]
        assignment.append((torch.tensor([agents[i][1] for i in rows], dtype=torch.long),
                           torch.arange(len(rows), dtype=torch.long)))
        box = torch.zeros(len(rows), 9)
        box[:, :2] = centre[rows]
        boxes.append(box)
        labels.append(torch.zeros(len(rows), dtype=torch.long))  # car: dynamic
        fut.append(future[rows])
        val.append(valid[rows])
    return assignment, boxes, labels, fut, val


def matched_from(out: dict, centre: torch.Tensor, future: torch.Tensor, valid: torch.Tensor,
                 agents: list[tuple[int, int]]) -> MatchedAgents:
    """MatchedAgents of the listed (sample, query) pairs via gather_matched, with the decoder's extras."""
    extras = {k: v for k, v in out.items() if k not in ("traj", "mode_logits")}
    return gather_matched(out["traj"], out["mode_logits"], *gt_lists(centre, future, valid, agents), extras=extras)


AGENTS = [(0, 0), (0, 2), (1, 1), (1, 4)]


def gt_for_agents(seed: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centres (4, 2), curved futures (4, T_f, 2) within 15 m, valid (4, T_f); agent 3 has only 2 valid steps."""
    g = torch.Generator().manual_seed(seed)
    centre = torch.randn(len(AGENTS), 2, generator=g) * 5
    vel = torch.randn(len(AGENTS), 1, 2, generator=g) * 1.5
    t = torch.arange(1, T_F + 1, dtype=torch.float32)[None, :, None]
    future = centre[:, None] + vel * t + 0.1 * t**2 * torch.tensor([0.0, 1.0])
    valid = torch.ones(len(AGENTS), T_F, dtype=torch.bool)
    valid[3, 2:] = False
    return centre, future, valid


# ----------------------------------------------------------------------------------- contract


@pytest.fixture(scope="module")
def composed() -> dict:
    """The two decoders' composed Hydra nodes (one compose each, shared by the module)."""
    return {name: compose("train", [f"model/traj_decoder={name}", f"model.embed_dims={C}", f"model.num_modes={K}",
                                    f"data.num_future_steps={T_F}"]) for name in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_registry_builds_the_composed_config_and_outputs_follow_the_contract(name: str, composed: dict) -> None:
    """build("traj_decoder", cfg.model.traj_decoder) gives the decoder with the config's sizes; traj is
    (B, N_A, K, T_f, 2), mode_logits (B, N_A, K), every extra leads with (B, N_A), all finite; with map,
    without context and with every map instance masked."""
    node = composed[name].model.traj_decoder
    torch.manual_seed(0)
    dec = registry.build("traj_decoder", node)
    assert isinstance(dec, {"goal": GoalDecoder, "heatmap": HeatmapDecoder}[name])
    assert set(dec.loss_terms) == set(dec.default_loss_weights)
    ctx = make_context()
    masked = MotionContext(ctx.agent_xy, ctx.map_pts, torch.zeros_like(ctx.map_mask), ctx.map_scores)
    for context in (ctx, None, masked):
        out = dec(queries(), context)
        assert out["traj"].shape == (B, N_A, K, T_F, 2) and out["mode_logits"].shape == (B, N_A, K)
        for key, value in out.items():
            assert value.shape[:2] == (B, N_A), key
            assert torch.isfinite(value.float()).all(), key
    with pytest.raises(ValueError, match="modes"):
        dec(queries()[:, :, :2])


@pytest.mark.parametrize(("name", "arg", "value"), [
    ("goal", "grid_step_m", 0.0), ("goal", "nms_radius_m", -1.0), ("goal", "map_samples_per_segment", 0),
    ("goal", "grid_extent_m", 1.0), ("heatmap", "cover_radius_m", -0.5), ("heatmap", "target_sigma_m", 0.0),
    ("heatmap", "heatmap_shape", [1, 2]), ("goal", "num_modes", 0),
])
def test_bad_arguments_are_value_errors_naming_them(name: str, arg: str, value) -> None:
    """A non-positive size, or a grid with fewer cells than modes, fails at construction naming the argument."""
    with pytest.raises(ValueError, match=arg if arg != "grid_extent_m" else "grid_extent_m.*fewer than num_modes"):
        make(name, **{arg: value})


def test_trajectories_end_at_their_endpoints_and_mode_scores_follow_them() -> None:
    """Cumulated trajectories end exactly at the selected goals / endpoints (a line to the goal plus a zero-sum
    residual); goal mode_logits are the selected candidates' logits, heatmap ones the log of the covered
    masses (which sum to at most 1)."""
    ctx = make_context()
    for name, key in (("goal", "goal_xy"), ("heatmap", "hm_endpoints")):
        out = make(name)(queries(), ctx)
        end = cumulate(out["traj"], torch.zeros(B, N_A, 2))[..., -1, :]
        assert torch.allclose(end, out[key], atol=1e-4), name
        if name == "goal":
            assert torch.equal(out["mode_logits"], out["goal_cand_logits"].gather(2, out["goal_idx"]))
        else:
            prob = out["hm_logits"].softmax(-1)
            assert (out["mode_logits"].exp().sum(-1) <= 1 + 1e-5).all()
            assert (out["mode_logits"].exp() >= prob.gather(2, out["hm_idx"]) - 1e-6).all()


@pytest.mark.parametrize("name", NAMES)
def test_the_k_modes_are_distinct(name: str) -> None:
    """The K selected endpoints of every agent are pairwise apart: goals by at least nms_radius_m (the NMS), heatmap
    picks by more than cover_radius_m (only uncovered cells are picked), their centroids by > 0.5 m."""
    dec = make(name)
    out = dec(queries(), make_context())
    ends = out["goal_xy"] if name == "goal" else out["hm_endpoints"]
    pairs = list(itertools.combinations(range(K), 2))
    d_end = torch.stack([(ends[..., i, :] - ends[..., j, :]).norm(dim=-1) for i, j in pairs])
    if name == "goal":
        assert d_end.min() >= dec.nms_radius_m - 1e-4
    else:
        cells = dec.cells[out["hm_idx"]]
        d_cell = torch.stack([(cells[..., i, :] - cells[..., j, :]).norm(dim=-1) for i, j in pairs])
        assert d_cell.min() > dec.cover_radius_m
        assert d_end.min() > 0.5


# ---------------------------------------------------------------------------- hand-made cases


def test_goal_target_is_the_valid_candidate_nearest_the_gt_endpoint() -> None:
    """GT endpoint = last valid future position - GT centre; the goal_cls target is the nearest *valid* candidate
    (a masked map candidate lying exactly on the endpoint is skipped): goal_cls equals the cross-entropy
    toward the hand-picked index, goal_reg the smooth L1 at it."""
    centre = torch.tensor([[10.0, -2.0], [0.0, 0.0]])
    future = torch.zeros(2, T_F, 2)
    future[0, :3] = centre[0] + torch.tensor([[1.0, 0.0], [3.0, 1.0], [5.3, 2.9]])  # then invalid, garbage
    future[0, 3:] = 99.0
    future[1] = torch.tensor([0.5, -1.2]) * torch.arange(1, T_F + 1)[:, None]  # endpoint (3.0, -7.2)
    valid = torch.ones(2, T_F, dtype=torch.bool)
    valid[0, 3:] = False
    end, has = endpoint_targets(centre, future, valid)
    assert torch.allclose(end, torch.tensor([[5.3, 2.9], [3.0, -7.2]])) and has.all()
    grid = grid_candidates(16.0, 4.0)  # -8..8 step 4: 25 points
    cand = torch.cat([grid, torch.tensor([[5.3, 2.9], [3.5, -7.0]])])[None].expand(2, -1, -1)
    mask = torch.ones(2, cand.shape[1], dtype=torch.bool)
    mask[:, 25] = False  # the map point on agent 0's endpoint is masked; 26 is valid and near agent 1's
    expected = torch.tensor([int(((grid - torch.tensor([4.0, 4.0])).norm(dim=-1)).argmin()), 26])
    assert grid[expected[0]].tolist() == [4.0, 4.0]
    assert nearest_candidate(cand, mask, end).tolist() == expected.tolist()
    logits = torch.randn(2, cand.shape[1], generator=torch.Generator().manual_seed(0))
    offset = torch.randn(2, cand.shape[1], 2, generator=torch.Generator().manual_seed(1))
    dec = make("goal")
    m = MatchedAgents(traj=torch.zeros(2, K, T_F, 2), mode_logits=torch.zeros(2, K), centre=centre, future=future,
                      valid=valid, extras={"goal_cand_xy": cand, "goal_cand_logits": logits, "goal_cand_mask": mask,
                                           "goal_cand_offset": offset, "goal_mode_feats": torch.randn(2, K, 2 * C)})
    terms = dec.loss(m)
    ce = F.cross_entropy(logits.masked_fill(~mask, -1e4), expected)
    reg = F.smooth_l1_loss(cand[[0, 1], expected] + offset[[0, 1], expected], end, reduction="sum") / 2
    assert torch.allclose(terms["goal_cls"], ce, atol=1e-5) and torch.allclose(terms["goal_reg"], reg, atol=1e-5)


def test_nms_never_selects_masked_candidates_and_suppresses_neighbours() -> None:
    """Masked candidates with the highest scores are never picked; a pick suppresses those within the radius
    (the runner-up 1 m away loses to a lower score 5 m away) while enough unsuppressed ones remain."""
    goals = torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    scores = torch.tensor([5.0, 4.0, 3.0, 2.0, 100.0, 90.0])
    valid = torch.tensor([True, True, True, True, False, False])
    idx = select_goals_nms(scores[None], goals[None], valid[None], 3, radius_m=2.0)
    assert idx[0].tolist() == [0, 2, 3]
    # more picks than unsuppressed valid candidates: the suppressed valid one comes before any masked one
    idx = select_goals_nms(scores[None], goals[None], valid[None], 4, radius_m=2.0)
    assert idx[0].tolist() == [0, 2, 3, 1]


def test_map_candidates_follow_the_filter_mask_and_are_never_selected() -> None:
    """Map candidates are the kept instances' points (agent frame) inside the grid square; a forward pass whose
    map candidates are boosted above every grid one selects only kept, in-range map points."""
    dec = make("goal", nms_radius_m=0.0)
    ctx = make_context(seed=3, keep=0.4)
    xy, valid, _ = goal_mod.map_candidates(ctx, 1, dec.half_extent_m)
    rel = ctx.agent_centric_map()
    inside = (rel.abs() <= dec.half_extent_m).all(-1)
    assert torch.allclose(xy, rel.reshape(B, N_A, -1, 2))
    assert torch.equal(valid, (ctx.map_mask[..., None] & inside).reshape(B, N_A, -1))
    with torch.no_grad():  # make the is-map flag dominate the prior logit
        dec.cand_mlp[0].weight.zero_()
        dec.cand_mlp[0].bias.zero_()
        dec.cand_mlp[0].weight[:, -2] = 1.0
        dec.cand_mlp[2].weight.zero_()
        dec.cand_mlp[2].weight[dec.rank] = 100.0
    out = dec(queries(), ctx)
    g = dec.grid.shape[0]
    picked_map = out["goal_idx"] >= g
    assert picked_map.any(), "the boost should make valid map candidates win"
    assert out["goal_cand_mask"].gather(2, out["goal_idx"]).all()
    n_valid = valid.sum(-1, keepdim=True)  # agents with >= K valid map points pick only map points
    assert picked_map[(n_valid >= K).expand_as(picked_map)].all()


def test_greedy_coverage_picks_the_blob_centres_in_order_of_mass() -> None:
    """Hand-made heatmap on 1 m cells, radius 1.5 m (3x3 disks): a broad blob (9 cells x 0.06 = 0.54) beats a
    sharp peak (one cell 0.3, the largest single value), then comes the peak, then a faint blob; each pick
    reports the mass it covered and its centroid, and the picks are > radius apart."""
    shape, extent = (12, 12), (12.0, 12.0)
    cells = cell_centres(shape, extent)
    heat = torch.zeros(12, 12)
    heat[2:5, 2:5] = 0.06  # broad blob centred on cell (3, 3)
    heat[9, 9] = 0.3  # sharp peak
    heat[8, 2], heat[8, 3] = 0.1, 0.06  # faint blob, its mass centred between (8, 2) and (8, 3)
    prob = heat.flatten()[None]
    idx, mass, centroid = greedy_coverage(prob, cells, shape, 1.5, 3)
    assert [(int(i) // 12, int(i) % 12) for i in idx[0]] == [(3, 3), (9, 9), (8, 2)]
    assert torch.allclose(mass[0], torch.tensor([0.54, 0.3, 0.16]), atol=1e-6)
    assert torch.allclose(centroid[0, 0], cells[3 * 12 + 3], atol=1e-5)
    assert torch.allclose(centroid[0, 2], cells[8 * 12 + 2] + torch.tensor([0.0, 0.06 / 0.16]), atol=1e-5)
    # a coverage that the plain argmax would miss: argmax is the peak, the sampler starts with the blob
    assert int(prob.argmax()) == 9 * 12 + 9
    # a uniform 5x5 blob: after its centre, a covered cell next to it would cover the most of the remaining
    # ring (5 cells); the sampler picks an uncovered ring cell (4 cells, e.g. (2, 1)), farther than the radius
    heat = torch.zeros(12, 12)
    heat[1:6, 1:6] = 0.04
    heat[3, 3] = 0.05  # the 3x3 interior cells tie on covered mass; the tie goes to the cell holding more itself
    idx, mass, _ = greedy_coverage(heat.flatten()[None], cells, shape, 1.5, 2)
    assert int(idx[0, 0]) == 3 * 12 + 3 and torch.allclose(mass[0], torch.tensor([0.37, 0.16]), atol=1e-6)
    assert (cells[idx[0, 1]] - cells[idx[0, 0]]).norm() > 1.5


# ----------------------------------------------------------------------------------------- losses


@pytest.mark.parametrize("name", NAMES)
def test_no_matched_agents_gives_exact_zeros_with_a_graph(name: str) -> None:
    """P = 0 matched agents: every own term is exactly 0, finite, and backward runs; agents without any valid
    step are left out (adding one changes no term)."""
    dec = make(name)
    out = dec(queries(), make_context())
    centre, future, valid = gt_for_agents()
    empty = matched_from(out, centre[:0], future[:0], valid[:0], [])
    terms = dec.loss(empty)
    assert set(terms) == set(dec.loss_terms)
    assert all(float(v.detach()) == 0.0 and v.requires_grad for v in terms.values())
    sum(terms.values()).backward()
    full = dec.loss(matched_from(out, centre[:3], future[:3], valid[:3], AGENTS[:3]))
    valid_none = valid.clone()
    valid_none[3] = False
    extra = dec.loss(matched_from(out, centre, future, valid_none, AGENTS))
    for key in dec.loss_terms:
        assert torch.allclose(full[key], extra[key], atol=1e-6), key


@pytest.mark.parametrize("name", NAMES)
def test_one_batch_overfit_lowers_every_term(name: str) -> None:
    """Adam on one fixed batch (WTA + the decoder's own terms, default weights): every own term and the total
    fall by more than half in 60 steps, and every decoder parameter got a gradient."""
    dec = make(name)
    q, ctx = queries(), make_context()
    centre, future, valid = gt_for_agents()
    opt = torch.optim.Adam(dec.parameters(), lr=3e-3)
    history = []
    for _ in range(60):
        opt.zero_grad()
        out = dec(q, ctx)
        terms = winner_take_all_loss(out["traj"], out["mode_logits"], *gt_lists(centre, future, valid, AGENTS))
        terms.update(dec.loss(matched_from(out, centre, future, valid, AGENTS)))
        weights = {"mot_reg": 0.2, "mode_cls": 0.5, **dec.default_loss_weights}
        total = sum(weights[k] * v for k, v in terms.items())
        total.backward()
        if not history:
            missing = [n for n, p in dec.named_parameters() if p.grad is None or not p.grad.any()]
            assert not missing, missing
        opt.step()
        history.append({"total": float(total.detach()), **{k: float(terms[k].detach()) for k in dec.loss_terms}})
    for key in history[0]:
        assert history[-1][key] < 0.5 * history[0][key], (key, history[0][key], history[-1][key])


# ------------------------------------------------------------------------------------ end to end

@pytest.mark.parametrize("name", NAMES)
def test_tiny_pip_trains_with_the_decoder_and_logs_its_terms(name: str) -> None:
    """A tiny PIP composed with model/traj_decoder=<name>: MultiTaskLoss logs loss/<term> for each own term (with
    the default weight), every traj_decoder parameter gets a gradient, 8 Adam steps on one batch lower the
    decoder's own terms, and a batch without agents or map elements stays finite."""
    torch.manual_seed(0)  # the decoder's default (demo) grid: the TINY agents' endpoints lie 30 m out
    module = build_module(compose("train", [*TINY, f"model/traj_decoder={name}", "model/map_filter=distance"]))
    dec = module.model.traj_decoder
    assert type(dec).__name__ == {"goal": "GoalDecoder", "heatmap": "HeatmapDecoder"}[name]
    batch = collate_samples([sample(2), sample(3)])
    opt = torch.optim.Adam(module.parameters(), lr=1e-3)
    first = last = None
    for step in range(8):
        opt.zero_grad()
        losses = module.criterion(module.model(batch), batch)
        assert all(torch.isfinite(v) for v in losses.values())
        losses["loss/total"].backward()
        if step == 0:
            for term in dec.loss_terms:
                assert f"loss/{term}" in losses
                assert torch.allclose(losses[f"loss_weighted/{term}"],
                                      dec.default_loss_weights[term] * losses[f"loss/{term}"])
            missing = [n for n, p in dec.named_parameters() if p.grad is None or not p.grad.any()]
            assert not missing, missing
            first = {t: float(losses[f"loss/{t}"].detach()) for t in dec.loss_terms}
        opt.step()
    last = {t: float(losses[f"loss/{t}"].detach()) for t in dec.loss_terms}
    for term in dec.loss_terms:
        assert last[term] < first[term], (term, first[term], last[term])
    # no agents and no map elements at all: every term finite, the decoder's own ones exactly 0
    empty = collate_samples([sample(4, num_agents=0, num_map=0), sample(5, num_agents=0, num_map=0)])
    losses = module.criterion(module.model(empty), empty)
    assert all(torch.isfinite(v) for v in losses.values())
    assert all(float(losses[f"loss/{t}"].detach()) == 0.0 for t in dec.loss_terms)
    losses["loss/total"].backward()
