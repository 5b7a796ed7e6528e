"""The hierarchical agent: sub-goal mechanics, value propagation, relabelling, the zero-shot
protocol, checkpoints, the PettingZoo view and its agreement with the collector, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import tasks
from hdtsil import HierarchicalDTSIL
from hdtsil.buffer import BufferConfig, Demo, Episode, TrajectoryBuffer
from hdtsil.collect.hierarchy import greedy_levels, greedy_mode, visible_cells
from hdtsil.collect.subgoals import SubgoalGeometry, SubgoalMechanics, cells_from_embedding
from hdtsil.config import ConfigError, apply_overrides
from hdtsil.embedding import EmbeddingSpec
from hdtsil.learn.ppo import decision_gae
from hdtsil.nets.hier import (
    CnnSubgoalNet,
    Level,
    ReachNet,
    SubgoalNet,
    _Propagate,
    _PropagateNumpy,
    propagate,
    propagate_reference,
    unique_rows,
)
from maze_generator.io import loads
from maze_generator.planner import optimal_return
from maze_generator.scoring import score_episodes
from tasks import default_config
from tasks.apple_gold import PALETTE

ROOT = Path(__file__).resolve().parents[2]
WALL = dict(tasks.resolve("train12").map_colors)["wall"]

# A 5x7 maze: a wall splits the floor; the only way between the halves is the door at (2, 3).
SMALL = loads(
    """name: small
#######
#S.#.G#
#.....#
#..#..#
#######
""",
    "<small>",
)


def frames(structure, cells, gold=None, scale: int = 1) -> np.ndarray:
    """(N, H*s, W*s, 3) frames of ``structure`` with the agent at each of ``cells``, the
    apples uneaten and the gold on ``gold`` (default: its first gold cell), painted as the
    env paints them."""

    codes = structure.grid.copy()  # wall, floor, rock, apple codes are the palette's first 4
    codes[tuple(gold or structure.gold_cells[0])] = 4
    out = []
    for r, c in np.asarray(cells).reshape(-1, 2):
        k = codes.copy()
        k[r, c] = 5
        out.append(np.repeat(np.repeat(PALETTE[k], scale, axis=0), scale, axis=1))
    return np.stack(out)


def tiny_config(task: str = "train12", **extra: str):
    cfg = default_config(task, "hdtsil")
    overrides = {
        "ppo.num_envs": "4",
        "ppo.num_steps": "16",
        "ppo.minibatches": "2",
        "sl.num_segments": "4",
        "hier.sl_samples": "32",
        "hier.iterations": "20",
        "progress": "false",
        "tensorboard": "false",
        "total_steps": "640",
        **extra,
    }
    return apply_overrides(cfg, list(overrides.items()))


# ----------------------------------------------------------------------------- geometry


def test_window_mask_is_fewest_steps_within_c():
    g = SubgoalGeometry.for_structures([SMALL], 2, WALL)
    assert g.num_actions == 25
    mask = g.window_mask(frames(SMALL, [[1, 1]]), np.array([[1, 1]]))[0]
    valid = {tuple(g.offsets[a]) for a in np.flatnonzero(mask)}
    # from (1, 1): (1, 2) 1 step, (2, 1) 1, (2, 2) 2, (3, 1) 2, (2, 3) the door is 3 steps
    assert valid == {(0, 1), (1, 0), (1, 1), (2, 0)}
    # (1, 3) is a wall; (1, 4) lies behind it: 4 steps through the door, not valid for c = 2
    assert g.action_of(np.array([[1, 1]]), np.array([[1, 1]]))[0] == 12  # the centre
    assert not mask[12]  # the agent's own cell is never a sub-goal
    assert g.action_of(np.array([[1, 1]]), np.array([[1, 5]]))[0] == -1  # outside the window
    # (1, 2) -> (1, 4): two columns apart but 4 steps through the door
    for c, ok in ((3, False), (4, True)):
        gc = SubgoalGeometry.for_structures([SMALL], c, WALL)
        here, there = np.array([[1, 2]]), np.array([[1, 4]])
        assert gc.window_mask(frames(SMALL, here), here)[0][gc.action_of(here, there)[0]] == ok


def test_random_actions_are_uniform_over_valid():
    g = SubgoalGeometry.for_structures([SMALL], 2, WALL)
    here = np.tile([[1, 1]], (4000, 1))
    mask = g.window_mask(frames(SMALL, here), here)
    a = g.random_actions(mask, np.random.default_rng(0))
    assert mask[np.arange(4000), a].all()
    counts = np.bincount(a, minlength=25)[mask[0]]
    assert counts.min() > 1000 - 4 * np.sqrt(1000 * 0.75)  # 4 sigma of a fair 1/4 draw


# ----------------------------------------------------------------------------- mechanics


def test_mechanics_rewards_and_endings():
    g = SubgoalGeometry.for_structures([SMALL], 2, WALL)
    m = SubgoalMechanics(g, 2, goal_bonus=1.0, reach_reward=1.0, env_reward_scale=0.1)
    m.set_goals(np.array([0, 1]), np.array([[2, 2], [1, 5]]), np.array([True, False]))
    assert m.due.all()
    m.propose(np.array([0, 1]), np.array([[1, 1], [1, 1]]), g.action_of(
        np.array([[1, 1], [1, 1]]), np.array([[2, 2], [2, 2]])))  # fmt: skip
    # step 1: world 0 to (2, 1) with an apple (+1), world 1 stays
    st = m.step(np.array([[2, 1], [1, 1]]), np.array([1.0, 0.0]), np.array([False, False]))
    np.testing.assert_allclose(st.high_reward, [0.1, 0.0])
    assert not st.reached.any() and not st.subgoal_done.any()
    # step 2: world 0 reaches (2, 2) = its sub-goal and its long-term goal; world 1 times out
    st = m.step(np.array([[2, 2], [1, 1]]), np.array([0.0, 0.0]), np.array([False, False]))
    np.testing.assert_array_equal(st.reached, [True, False])
    np.testing.assert_array_equal(st.subgoal_done, [True, True])
    np.testing.assert_array_equal(st.goal_reached, [True, False])
    np.testing.assert_allclose(st.low_reward, [1.0, 0.0])
    np.testing.assert_allclose(st.high_reward, [1.0, 0.0])  # the bonus, once
    assert m.due.all() and not m.goal_active.any()
    # the goal is not rewarded twice; an episode end closes the sub-goal
    m.propose(
        np.array([0]), np.array([[2, 2]]), g.action_of(np.array([[2, 2]]), np.array([[2, 1]]))
    )
    st = m.step(np.array([[2, 2], [1, 1]]), np.array([0.0, 0.0]), np.array([True, False]))
    assert st.high_reward[0] == 0.0 and st.subgoal_done[0] and not st.reached[0]


def test_cells_from_embedding_round_trip():
    h, w = 13, 17
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    emb = np.stack([cols.ravel() / w, rows.ravel() / h], axis=1).astype(np.float32)
    np.testing.assert_array_equal(
        cells_from_embedding(emb, h, w), np.stack([rows.ravel(), cols.ravel()], axis=1)
    )


def test_the_maze_tasks_declare_the_map_colours_of_their_palette():
    from tasks.apple_gold import PALETTE

    for name in ("apple_gold", "train12", "test6"):
        colors = dict(tasks.resolve(name).map_colors)
        assert colors["gold"] == tuple(int(c) for c in PALETTE[4])
        assert colors["wall"] == tuple(int(c) for c in PALETTE[0])
    assert tasks.resolve("deepsea10").map_colors == ()


def test_visible_cells_finds_the_gold_at_any_scale():
    env = tasks.get("test6").make_vector_env(3, obs_type="rgb", rgb_scale=3)
    obs, _ = env.reset(seed=4)
    got = visible_cells(obs, (255, 215, 0), 13, 17)
    np.testing.assert_array_equal(got, env.gold_cells)
    assert (visible_cells(np.zeros((1, 13, 17, 3), np.uint8), (255, 215, 0), 13, 17) == -1).all()


# ----------------------------------------------------------------------------- networks


def test_propagation_matches_autograd_reference():
    gen = torch.Generator().manual_seed(0)
    u0 = torch.randn(3, 6, 7, generator=gen, dtype=torch.float64, requires_grad=True)
    lp = (-torch.rand(3, 6, 7, generator=gen, dtype=torch.float64)).requires_grad_()
    a, b = propagate(u0, lp, 9), propagate_reference(u0, lp, 9)
    torch.testing.assert_close(a, b)
    g = torch.randn(a.shape, generator=gen, dtype=torch.float64)
    for x, y in zip(
        torch.autograd.grad(a, (u0, lp), g), torch.autograd.grad(b, (u0, lp), g), strict=True
    ):
        torch.testing.assert_close(x, y)


def test_propagation_stops_at_its_fixed_point_with_the_same_gradients():
    # 40 rounds on a 4x5 map: the fixed point comes after at most 7, the rest are skipped
    gen = torch.Generator().manual_seed(1)
    u0 = torch.randn(2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    lp = (-torch.rand(2, 4, 5, generator=gen, dtype=torch.float64)).requires_grad_()
    a, b = propagate(u0, lp, 40), propagate_reference(u0, lp, 40)
    assert torch.equal(a, b)
    assert torch.equal(a, propagate_reference(u0, lp, 7))
    g = torch.randn(a.shape, generator=gen, dtype=torch.float64)
    for x, y in zip(
        torch.autograd.grad(a, (u0, lp), g), torch.autograd.grad(b, (u0, lp), g), strict=True
    ):
        torch.testing.assert_close(x, y)


@pytest.mark.parametrize("iterations", [0, 3, 40])
def test_numpy_propagation_is_the_torch_one_bit_for_bit(iterations):
    # float32 maps with many ties (small integers), on the CPU: the numpy forward and backward
    # give exactly the values and gradients of the torch implementation (the one other
    # devices run), with or without reaching the fixed point
    gen = torch.Generator().manual_seed(3)
    u0 = torch.randint(-6, 1, (5, 6, 7), generator=gen).float().requires_grad_()
    lp = (-torch.randint(0, 3, (5, 6, 7), generator=gen).float()).requires_grad_()
    g = torch.randn(5, 6, 7, generator=gen)
    g[:, :2] = 0.0  # a gradient on part of the map, as the window gives
    a = _Propagate.apply(u0, lp, iterations)
    b = _PropagateNumpy.apply(u0, lp, iterations)
    assert torch.equal(a, b)
    with torch.no_grad():
        assert torch.equal(propagate(u0, lp, iterations), a)  # the no-gradient path too
    ga = torch.autograd.grad(a, (u0, lp), g)
    gb = torch.autograd.grad(b, (u0, lp), g)
    for x, y in zip(ga, gb, strict=True):
        assert torch.equal(x, y)
    assert torch.equal(ga[0], torch.autograd.grad(propagate(u0, lp, iterations), u0, g)[0])


def test_unique_rows_in_order_of_first_appearance():
    x = torch.tensor([[1.0, 2.0], [0.0, 0.0], [1.0, 2.0], [3.0, 1.0], [0.0, 0.0]])
    uniq, inv = unique_rows(x)
    assert torch.equal(uniq, torch.tensor([[1.0, 2.0], [0.0, 0.0], [3.0, 1.0]]))
    assert inv.tolist() == [0, 1, 0, 2, 1]
    assert torch.equal(uniq[inv], x)
    rows = torch.randint(0, 3, (200, 4)).float()
    uniq, inv = unique_rows(rows)
    assert torch.equal(uniq[inv], rows)
    assert len(uniq) == len(torch.unique(rows, dim=0))
    same = torch.eye(3)
    assert unique_rows(same)[0] is same


def test_subgoal_net_shares_distinct_maps_exactly():
    # a batch with repeated maps gives every row what the row alone gives
    gen = torch.Generator().manual_seed(2)
    obs = torch.randint(0, 256, (3, 7, 9, 3), dtype=torch.uint8, generator=gen)
    obs = obs[torch.tensor([0, 1, 0, 2, 1, 0])]
    cond = torch.tensor([[2.0, 2.0, 5.0, 6.0, 1.0]]).repeat(6, 1)
    cond[3, :2] = torch.tensor([4.0, 1.0])
    net = SubgoalNet(7, 9, 2, iterations=12)
    logits, value = net.logits_value(obs, cond, None)
    for i in range(6):
        lo, v = net.logits_value(obs[i : i + 1], cond[i : i + 1], None)
        torch.testing.assert_close(logits[i : i + 1], lo)
        torch.testing.assert_close(value[i : i + 1], v)


def test_propagation_is_shortest_path_with_costs():
    # one rewarding cell, unit cost 1 per cell entered: u = -(steps to the goal)
    u0 = torch.full((1, 4, 5), -100.0)
    u0[0, 3, 4] = 0.0
    lp = torch.full((1, 4, 5), -1.0)
    u = propagate(u0, lp, 20)[0]
    rows, cols = torch.meshgrid(torch.arange(4), torch.arange(5), indexing="ij")
    torch.testing.assert_close(u, -((3 - rows) + (4 - cols)).float())


@pytest.mark.parametrize(("floor", "visible"), [(-40.0, True), (-15.0, False)])
def test_the_reward_floor_lies_below_a_far_goal(floor, visible):
    # A fresh network whose reward head is flat (the floor) and whose cost is 0.8 nats per
    # cell entered, on a 13x17 map: 24 cells from the goal its value is 0.8 * 24 = 19.2 nats
    # below the goal's own log-reward (about -0.007). Above a floor of -40 it reaches the far
    # corner; a floor of -15 leaves the far cells at the floor, where every proposal looks
    # the same (maze-1007 of train12: 30+ rock cells at a learned 0.4 nats each).
    net = SubgoalNet(13, 17, 3, iterations=45, reward_floor=floor)
    with torch.no_grad():
        net.reward.weight.zero_()
        net.cost.weight.zero_()
        net.cost.bias.fill_(float(np.log(np.expm1(0.8))))  # softplus^-1(0.8)
    maps = torch.zeros(1, 13, 17, 4)
    maps[0, 11, 15, 3] = 1.0  # the goal's cell
    u, _, _ = net._per_map(maps.reshape(1, -1))
    u = u[0].detach()
    goal = float(torch.nn.functional.logsigmoid(torch.tensor(floor + 5.0 - floor)))
    torch.testing.assert_close(u[11, 15], torch.tensor(goal))
    far = goal - 0.8 * (10 + 14)  # (1, 1): 10 rows and 14 columns away
    if visible:
        torch.testing.assert_close(u[1, 1], torch.tensor(far), atol=1e-4, rtol=0)
    else:
        torch.testing.assert_close(u[1, 1], torch.tensor(floor), atol=1e-4, rtol=0)
        assert far < floor


def test_hier_config_refuses_a_floor_above_zero_and_unknown_greedy_modes():
    with pytest.raises(ConfigError, match="reward_floor"):
        tiny_config(**{"hier.reward_floor": "0"})
    with pytest.raises(ConfigError, match="eval_greedy"):
        tiny_config(**{"hier.eval_greedy": "mid"})


def test_both_networks_are_levels():
    high, low = SubgoalNet(13, 17, 3, iterations=4), ReachNet(13, 17, 3, 5, border_rgb=WALL)
    assert isinstance(high, Level) and isinstance(low, Level)
    assert high.hidden_size == low.hidden_size == 0


def test_level_networks_shapes_and_masking():
    obs = torch.randint(0, 256, (2, 3, 13, 17, 3), dtype=torch.uint8)
    cond = torch.tensor([[4.0, 4.0, 9.0, 9.0, 1.0]]).expand(2, 3, 5)
    mask = torch.zeros(2, 3, 121, dtype=torch.bool)
    mask[..., 7] = True
    hi = SubgoalNet(13, 17, 5, iterations=10)
    d, v = hi.dist_value(obs, cond, mask)
    assert d.logits.shape == (2, 3, 121) and v.shape == (2, 3)
    assert (d.mode() == 7).all()
    torch.testing.assert_close(d.log_prob(d.mode()), torch.zeros(2, 3))
    assert torch.isfinite(d.entropy()).all()
    lo = ReachNet(13, 17, 5, 5, border_rgb=WALL)
    d, v = lo.dist_value(obs, cond, None)
    assert d.logits.shape == (2, 3, 5) and v.shape == (2, 3)


def test_cnn_high_level_shapes_masking_and_inputs():
    """The paper's CNN high level (the propagation's ablation): window logits masked, V, and
    its output depends on the agent's and the goal's cells (their planes)."""
    hi = CnnSubgoalNet(13, 17, 3, seed=2)
    assert isinstance(hi, Level) and hi.hidden_size == 0
    obs = torch.randint(0, 256, (2, 3, 13, 17, 3), dtype=torch.uint8)
    cond = torch.tensor([[4.0, 4.0, 9.0, 9.0, 1.0]]).expand(2, 3, 5)
    mask = torch.zeros(2, 3, 49, dtype=torch.bool)
    mask[..., [3, 30]] = True
    d, v = hi.dist_value(obs, cond, mask)
    assert d.logits.shape == (2, 3, 49) and v.shape == (2, 3)
    assert set(d.mode().unique().tolist()) <= {3, 30}
    p = d.logits.softmax(-1)
    torch.testing.assert_close(p[..., [3, 30]].sum(-1), torch.ones(2, 3))
    one = obs[0, :1]
    base, _ = hi.logits_value(one, cond[0, :1], None)
    for i in (0, 2, 4):  # the agent's cell, the goal's cell, the goal flag
        c = cond[0, :1].clone()
        c[0, i] = 6.0 if i < 4 else 0.0
        assert not torch.allclose(hi.logits_value(one, c, None)[0], base)


def test_cnn_high_level_trains_and_resumes_exactly(tmp_path):
    cfg = tiny_config(seed="3", **{"hier.high_net": "cnn"})
    a = HierarchicalDTSIL("train12", cfg)
    assert isinstance(a.high.net, CnnSubgoalNet)
    before = [t.clone() for t in a.high.net.parameters()]
    for _ in range(3):  # the high level decides once the buffer gives goals (iteration 3)
        a.iterate()
    assert any(not torch.equal(x, y) for x, y in zip(before, a.high.net.parameters(), strict=True))
    a.save(tmp_path / "ckpt.pt")
    b = HierarchicalDTSIL.load(tmp_path / "ckpt.pt")
    assert isinstance(b.high.net, CnnSubgoalNet)
    ma, mb = a.iterate(), b.iterate()
    for name in ("avg_reward", "high_policy_loss", "high_sl_loss"):
        assert np.isclose(ma.get(name), mb.get(name), equal_nan=True), name
    for x, y in zip(a.high.net.parameters(), b.high.net.parameters(), strict=True):
        torch.testing.assert_close(x, y)
    with pytest.raises(ConfigError, match="high_net"):
        tiny_config(**{"hier.high_net": "mlp"})


def test_reach_net_crop_pads_with_walls():
    lo = ReachNet(5, 7, 2, 5, border_rgb=(40, 40, 40))
    x = torch.rand(1, 3, 5, 7)
    win = lo.crop(x, torch.tensor([0]), torch.tensor([0]))
    assert win.shape == (1, 3, 5, 5)
    torch.testing.assert_close(win[0, :, 2:, 2:], x[0, :, :3, :3])
    torch.testing.assert_close(win[0, :, 0, 0], torch.full((3,), 40 / 255))


# ----------------------------------------------------------------------------- GAE


def test_decision_gae_semi_mdp_by_hand():
    env = np.array([0, 1, 0])
    r = np.array([1.0, 2.0, 0.5])
    v = np.array([0.2, 0.3, 0.4], dtype=np.float32)
    dur = np.array([2, 3, 1])
    term = np.array([False, True, False])
    nxt = np.array([0.0, 0.0, 0.7], dtype=np.float32)
    g, lam = 0.9, 0.8
    adv, ret = decision_gae(env, r, v, dur, term, nxt, g, lam)
    a2 = 0.5 + g * 0.7 - 0.4
    a0 = 1.0 + g**2 * 0.4 - 0.2 + (g * lam) ** 2 * a2
    a1 = 2.0 - 0.3
    np.testing.assert_allclose(adv, [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret, adv + v, rtol=1e-6)


# ----------------------------------------------------------------------------- buffer groups


def test_buffer_groups_sample_within_the_structure():
    spec = EmbeddingSpec(dim=4, location_dims=(0, 1), delta=(1 / 17, 1 / 13))
    buf = TrajectoryBuffer(spec, BufferConfig(group_dims=(3,), top_k=1), seed=0)
    eps = []
    for s, best in ((2, 3.0), (7, 5.0)):
        e = np.array([[i / 17, 1 / 13, 0.0, s] for i in range(4)], np.float32)
        eps.append(Episode(e, np.zeros(3, np.int64), np.array([0, 0, best], np.float32)))
    buf.add_episodes(eps)
    assert buf.stats().num_starts == 2
    for s in (2, 7):
        start = np.array([[0.5, 0.5, 0.0, s]] * 50, np.float32)
        demos = buf.sample(50, 0.5, start_embeddings=start)
        assert {float(d.embeddings[-1, 3]) for d in demos} == {float(s)}
        assert buf.top(1, start[0])[0].total_reward == (3.0 if s == 2 else 5.0)
    assert buf.sample(1, 0.5, start_embeddings=np.array([[0, 0, 0, 9]], np.float32))[0].is_zero
    back = TrajectoryBuffer.from_bytes(buf.to_bytes())
    assert back.config.group_dims == (3,) and len(back) == len(buf)
    with pytest.raises(ValueError, match="group_dims"):
        BufferConfig(group_dims=(3,), random_initial=True)
    with pytest.raises(ValueError, match="start_embeddings"):
        buf.sample(1, 0.5)


# ----------------------------------------------------------------------------- the agent


@pytest.fixture(scope="module")
def agent():
    return HierarchicalDTSIL("train12", tiny_config())


def test_relabelling_from_a_hand_made_trajectory(agent):
    # structure 0 of train12; a path of cells right along a floor row, then a stay
    s = agent.structures[0]
    row = next(r for r in range(13) if (s.grid[r, 1:6] != 0).all())
    cells = [(row, 1), (row, 2), (row, 3), (row, 4), (row, 5), (row, 6), (row, 6)]
    cells = [c for c in cells if s.grid[c] != 0]
    emb = np.array([[c / 17, r / 13, 0.0, 0.0] for r, c in cells], np.float32)
    actions = np.array([3] * (len(cells) - 2) + [4], np.int64)
    obs = np.zeros((len(cells), 13, 17, 3), np.uint8)
    d = Demo(emb, actions, np.zeros(len(actions), np.float32), obs, exploit=False)
    data = agent.sl_samples([d])
    L, c = len(actions), agent.geometry.radius
    want_t = [t for t in range(L) if cells[min(t + c, L)] != cells[t]]
    assert len(data["high_action"]) == len(want_t)
    for k, t in enumerate(want_t):
        target = np.array(cells[min(t + c, L)])
        got = agent.geometry.target(np.array([cells[t]]), data["high_action"][k : k + 1])[0]
        np.testing.assert_array_equal(got, target)
        np.testing.assert_array_equal(data["high_cond"][k], [*cells[t], *cells[L], 1.0])
        np.testing.assert_array_equal(data["low_cond"][k], [*cells[t], *target, 1.0])
        assert data["low_action"][k] == actions[t]


def test_zero_shot_protocol_keeps_test_structures_out(agent):
    for _ in range(3):
        agent.iterate()
    ids = {int(e.demo.embeddings[-1, 3]) for e in agent.buffer.entries()}
    assert ids <= set(range(12)) and ids
    before = agent.buffer.to_bytes()
    params = [p.detach().clone() for p in agent.high.net.parameters()]
    res = agent.evaluate(8, task="test6")
    assert agent.buffer.to_bytes() == before
    assert all(torch.equal(a, b) for a, b in zip(params, agent.high.net.parameters(), strict=True))
    assert set(res.structure.tolist()) <= set(range(12, 18))
    assert len(res.returns) == 8
    env = tasks.get("test6").make_vector_env(1, obs_type="rgb")
    for i in range(8):  # each episode's goal is its gold, from its structure's gold region
        st = env.structures[res.local_structure[i]]
        assert tuple(res.gold_cells[i]) in st.gold_cells
        assert tuple(res.start_cells[i]) in st.start_cells
        assert res.gold[i] == (res.returns[i] >= 9.0)


def test_greedy_levels():
    assert greedy_levels(False) == (False, False)
    assert greedy_levels(True) == greedy_levels("both") == (True, True)
    assert greedy_levels("low") == (False, True) and greedy_levels("high") == (True, False)
    with pytest.raises(ValueError, match="greedy must be"):
        greedy_levels("mid")
    assert [greedy_mode(g) for g in (False, True, "none", "low", "high")] == [
        "none", "both", "none", "low", "high"
    ]  # fmt: skip


@pytest.mark.parametrize(("greedy", "want"), [("low", (False, True)), ("high", (True, False))])
def test_evaluation_makes_only_the_chosen_level_greedy(agent, monkeypatch, greedy, want):
    seen: dict[str, set[bool]] = {"high": set(), "low": set()}
    for level in ("high", "low"):
        net = getattr(agent, level).net
        act = net.act

        def spy(*args, _act=act, _level=level, **kwargs):
            seen[_level].add(bool(args[4]))  # (obs, cond, mask, generator, deterministic)
            return _act(*args, **kwargs)

        monkeypatch.setattr(net, "act", spy)
    agent.evaluate(4, task="test6", greedy=greedy)
    assert seen["high"] == {want[0]} and seen["low"] == {want[1]}


@pytest.mark.parametrize(
    ("mode", "want"), [("high", (True, False)), ("none", (False, False)), ("both", (True, True))]
)
def test_periodic_evaluation_follows_eval_greedy(monkeypatch, mode, want):
    # want: (high level greedy, low level greedy) of the evaluation the agent runs
    agent = HierarchicalDTSIL("train12", tiny_config(**{"hier.eval_greedy": mode}))
    seen = []
    evaluate = agent.evaluate

    def spy(*args, **kwargs):
        seen.append(kwargs.get("greedy"))
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(agent, "evaluate", spy)
    out = agent._periodic_eval()
    assert [greedy_levels(g) for g in seen] == [want]
    assert set(out) >= {"test_norm_return", "test_trap_rate"}


def test_scores_against_the_planner():
    s = tasks.get("test6").structures[0]
    start, gold = s.start_cells[0], s.gold_cells[0]
    opt = optimal_return(s, start, gold)
    sc = score_episodes(
        [s], np.array([0, 0]), np.array([start, start]), np.array([gold, gold]),
        np.array([opt, 1.0]), np.array([True, False]),
    )  # fmt: skip
    np.testing.assert_allclose(sc.normalized, [1.0, 1.0 / opt])
    np.testing.assert_array_equal(sc.trapped, [False, True])


def test_resume_continues_exactly(tmp_path):
    a = HierarchicalDTSIL("train12", tiny_config(seed="3"))
    for _ in range(2):
        a.iterate()
    a.save(tmp_path / "ckpt.pt")
    b = HierarchicalDTSIL.load(tmp_path / "ckpt.pt")
    ma, mb = a.iterate(), b.iterate()
    for name in ("avg_reward", "num_cells", "policy_loss", "sl_loss"):
        assert np.isclose(ma.get(name), mb.get(name), equal_nan=True), name
    for x, y in zip(a.low.net.parameters(), b.low.net.parameters(), strict=True):
        torch.testing.assert_close(x, y)
    assert a.buffer.to_bytes() == b.buffer.to_bytes()


def test_refuses_flat_tasks_and_vector_observations():
    with pytest.raises(ConfigError, match="structures"):
        HierarchicalDTSIL("deepsea10", replace(tiny_config(), task="deepsea10"))
    with pytest.raises(ConfigError, match="obs_type"):
        HierarchicalDTSIL("train12", tiny_config(**{"task.obs_type": "vector"}))
    with pytest.raises(ConfigError, match="collectors must divide agent.num_envs"):
        HierarchicalDTSIL("train12", replace(tiny_config(), collectors=3))


# ----------------------------------------------------------------------------- PettingZoo


def test_parallel_api():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(tasks.make_multiagent("hdtsil_hierarchy_v0", task="test6"), num_cycles=120)


def test_pettingzoo_env_agrees_with_the_collector(agent):
    """A seeded episode run by the agent's collector, replayed through the PettingZoo env with
    the same sub-goals and moves, gives the same rewards and endings step for step."""
    env1 = agent.task.make_vector_env(1, obs_type="rgb")
    col = agent._make_collector(env1, agent.buffer.__class__(agent.spec, agent.config.agent.buffer),
                                seed=11, learn=False)  # fmt: skip
    log = []
    mech = col.demos.mech  # the goal source's sub-goal mechanics
    mech_step = mech.step
    propose = mech.propose

    def spy_propose(ids, cells, actions):
        log.append(("propose", cells[0].copy(), np.asarray(actions)[0]))
        propose(ids, cells, actions)

    def spy_step(cells, reward, ended):
        st = mech_step(cells, reward, ended)
        log.append(("step", st.low_reward[0], st.high_reward[0], bool(st.subgoal_done[0]),
                    bool(st.goal_reached[0]), bool(ended[0])))  # fmt: skip
        return st

    low_act = col.controller.low.act
    moves = []

    def spy_act(*a, **k):
        out = low_act(*a, **k)
        moves.append(int(out.action[0]))
        return out

    mech.propose, mech.step, col.controller.low.act = spy_propose, spy_step, spy_act
    goal0 = mech.goal[0].copy()
    col.num_steps = 45
    col.collect(0.0)
    pz = tasks.make_multiagent("hdtsil_hierarchy_v0", task="train12")
    pz.reset(seed=11, options={"goal": tuple(goal0)} if mech.goal_active.any() else None)
    k = 0
    for t, move in enumerate(moves):
        manager = 0
        if log[k][0] == "propose":
            manager = int(log[k][2])
            k += 1
        _, rew, term, trunc, info = pz.step({"manager": manager, "worker": move})
        _, low, high, done, goal, ended = log[k]
        k += 1
        assert rew["worker"] == pytest.approx(low), t
        assert rew["manager"] == pytest.approx(high), t
        assert info["worker"]["subgoal_done"] == done, t
        assert info["worker"]["goal_reached"] == goal, t
        assert (term["worker"] or trunc["worker"]) == ended, t
        if ended:
            break
    assert t > 3


# ----------------------------------------------------------------------------- CLI


def test_cli_train_and_generalization(tmp_path):
    run = tmp_path / "run"
    py = sys.executable
    train = [
        py, "-m", "hdtsil.train", "--tasks", "train12", "--steps", "128", "--out", str(run),
        "--no-progress", "--set", "ppo.num_envs=4", "--set", "ppo.num_steps=16",
        "--set", "ppo.minibatches=2", "--set", "hier.iterations=20", "--eval_every", "64",
        "--set", "hier.eval_episodes=4", "--set", "tensorboard=false",
    ]  # fmt: skip
    p = subprocess.run(train, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["agent"]["algo"] == "hdtsil" and cfg["task_options"]["obs_type"] == "rgb"
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"subgoal_success", "goal_success", "test_norm_return", "return_s00"} <= set(header)
    ev = [py, "-m", "evaluation", "generalization", str(run), "--tasks", "test6",
          "--episodes", "6"]  # fmt: skip
    p = subprocess.run(ev, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "overall" in p.stdout
    doc = json.loads((run / "generalization_test6.json").read_text())
    assert doc["overall"]["episodes"] == 36  # --episodes is per structure: 6 x 6
    assert (run / "generalization_test6.csv").read_text().splitlines()[-1].startswith("overall")
    p = subprocess.run([*ev, "--greedy", "low"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "greedy low level" in p.stdout
    assert json.loads((run / "generalization_test6_greedy_low.json").read_text())["greedy"] == "low"
    assert json.loads((run / "generalization_test6.json").read_text())["greedy"] == "none"
    assert json.loads((run / "generalization_test6.json").read_text())["goal"] == "own"
    p = subprocess.run([*ev, "--goal", "given"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "goal given" in p.stdout
    given = json.loads((run / "generalization_test6_given_goal.json").read_text())
    assert given["goal"] == "given" and given["overall"]["episodes"] == 36
    p = subprocess.run([*ev, "--greedy", "mid"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and "--greedy" in p.stderr
    bad = tmp_path / "mazes"
    bad.mkdir()
    (bad / "broken.txt").write_text("name: x\n###\n#S.\n###\n")
    p = subprocess.run([*ev, "--mazes", str(bad)], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and "broken.txt" in p.stderr
    p = subprocess.run([*ev[:4], str(tmp_path / "nowhere")], cwd=ROOT, capture_output=True,
                       text=True)  # fmt: skip
    assert p.returncode == 2


def test_acting_cache_gives_the_same_values_and_follows_the_weights():
    net = SubgoalNet(13, 17, 5, iterations=12)
    obs = torch.randint(0, 256, (6, 13, 17, 3), dtype=torch.uint8)
    obs[3:] = obs[:3]  # repeated maps
    cond = torch.tensor([[4.0, 4.0, 9.0, 9.0, 1.0]] * 6)
    mask = torch.ones(6, 121, dtype=torch.bool)
    with torch.no_grad(), net.demo_cache():
        cold = net.dist_value(obs, cond, mask)[0].logits
        assert len(net._cache) == 3
        warm = net.dist_value(obs, cond, mask)[0].logits  # from the cache
    assert not net._cache  # emptied with the context
    grad = net.dist_value(obs, cond, mask)[0].logits  # with gradients: no cache
    torch.testing.assert_close(cold, warm)
    torch.testing.assert_close(cold, grad.detach())
    with torch.no_grad(), net.demo_cache():
        net.dist_value(obs, cond, mask)
        net.cost.bias.add_(1.0)  # a parameter changes (version bump): the cache must not answer
        after = net.dist_value(obs, cond, mask)[0].logits
    torch.testing.assert_close(after, net.dist_value(obs, cond, mask)[0].logits.detach())
    assert not torch.equal(after, cold)


def test_flat_evaluation_reports_start_and_gold_cells():
    from hdtsil import FlatDTSIL

    a = FlatDTSIL("train12", algo="ppo", config=None)
    res = a.evaluate(6, task="test6")
    structs = tasks.get("test6").structures
    for i in range(6):
        st = structs[res.local_structure[i]]
        assert tuple(res.start_cells[i]) in st.start_cells
        assert tuple(res.gold_cells[i]) in st.gold_cells
        assert res.gold[i] == (res.returns[i] >= 7.0)


def test_maze_dir_becomes_a_suite_with_ids_apart(tmp_path):
    from evaluation.generalization import load_maze_dir
    from maze_generator.io import save

    for s in tasks.get("test6").structures[:2]:
        save(s, tmp_path / f"{s.name}.txt")
    spec = load_maze_dir(tmp_path)
    assert [s.name for s in spec.structures] == [s.name for s in tasks.get("test6").structures[:2]]
    assert spec.structure_ids == (1000, 1001)
    env = spec.make_vector_env(2, obs_type="rgb")
    _, info = env.reset(seed=0)
    assert set(info["embedding"][:, 3].tolist()) <= {1000.0, 1001.0}
    with pytest.raises(ValueError, match="no .txt"):
        load_maze_dir(tmp_path / "empty" if (tmp_path / "empty").mkdir() is None else tmp_path)
