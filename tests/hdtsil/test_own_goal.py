"""The own-goal hierarchy: reachability read off the observation (against the Structure BFS),
the goal network and its learner, the own goal, no reward-finding colour rule in the agent's
path (a recolouring test), old configs, and the policies a user drives in their own loop."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

import tasks
from hdtsil import FlatDTSIL, HierarchicalDTSIL
from hdtsil.collect.build import build_collector, build_flat_parts
from hdtsil.collect.control import EpisodeStarts
from hdtsil.collect.hierarchy import GoalSource, OwnGoal
from hdtsil.collect.policy import LoopPolicy
from hdtsil.collect.subgoals import SubgoalGeometry, SubgoalMechanics, cells_from_embedding
from hdtsil.config import HierConfig, apply_overrides, from_dict, to_dict
from hdtsil.learn.goal import GoalLearner, goal_targets
from hdtsil.nets import hier as hier_nets
from hdtsil.nets.hier import GoalNet
from maze_generator.io import loads
from maze_generator.planner import step_distances
from maze_generator.structure import WALL as WALL_CODE
from tasks import default_config
from tasks.apple_gold import PALETTE
from tests.hdtsil.test_hierarchical import frames, tiny_config

WALL = dict(tasks.resolve("train12").map_colors)["wall"]
GOLD, APPLE = tuple(int(c) for c in PALETTE[4]), tuple(int(c) for c in PALETTE[3])

# Two rooms with no door: the right one cannot be reached from the left.
SEALED = loads(
    """name: sealed
#######
#S.#..#
#.G#..#
#######
""",
    "<sealed>",
)


def structure_masks(structure, radius: int) -> np.ndarray:
    """(H*W, W2) the former Structure-based mask (the slow reference): window cells 1..c
    steps from each cell by the planner's BFS over the structure's terrain."""
    h, w = structure.shape
    c, side = radius, 2 * radius + 1
    cells = [(r, q) for r in range(h) for q in range(w)]
    dist = step_distances(structure, cells).reshape(h * w, h, w)
    pad = np.full((h * w, h + 2 * c, w + 2 * c), -1, dtype=np.int64)
    pad[:, c : c + h, c : c + w] = dist
    dr, dc = np.divmod(np.arange(side * side), side)
    rows, cols = np.divmod(np.arange(h * w), w)
    win = pad[np.arange(h * w)[:, None], rows[:, None] + dr[None] - c + c, cols[:, None] + dc[None]]
    return (win >= 1) & (win <= c)


# ----------------------------------------------------------------------------- reachability


@pytest.mark.parametrize("suite", ["train12", "test6"])
def test_observed_mask_equals_the_structure_bfs_on_every_structure(suite):
    for s in tasks.get(suite).structures:
        free = [
            (r, q) for r in range(s.height) for q in range(s.width) if s.grid[r, q] != WALL_CODE
        ]
        cells = np.array(free, dtype=np.int64)
        for radius in (3, 5):
            g = SubgoalGeometry.for_structures([s], radius, WALL)
            want = structure_masks(s, radius)[cells[:, 0] * s.width + cells[:, 1]]
            got = g.window_mask(frames(s, cells), cells)
            np.testing.assert_array_equal(got, want, err_msg=f"{s.name} c={radius}")
        # every gold cell, at rgb_scale 2: the gold and the apples are not walls
        gold = s.gold_cells[-1]
        got2 = g.window_mask(frames(s, cells, gold=gold, scale=2), cells)
        np.testing.assert_array_equal(got2, want, err_msg=f"{s.name} scale 2")
        reach = g.reachable(frames(s, cells[:1]), cells[:1])[0]
        dist = step_distances(s, [tuple(cells[0])]).reshape(s.shape)
        np.testing.assert_array_equal(reach, dist >= 0)


def test_observed_mask_on_the_env_frames():
    env = tasks.get("test6").make_vector_env(8, obs_type="rgb", rgb_scale=2)
    g = SubgoalGeometry(13, 17, 3, WALL)
    ref = {i: structure_masks(s, 3) for i, s in enumerate(env.structures)}
    obs, info = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        cells = cells_from_embedding(info["embedding"], 13, 17)
        pairs = zip(info["maze_id"], cells, strict=True)
        want = np.stack([ref[int(m)][r * 17 + c] for m, (r, c) in pairs])
        np.testing.assert_array_equal(g.window_mask(obs, cells), want)
        obs, _, _, _, info = env.step(rng.integers(0, 5, 8))


def test_geometry_refuses_frames_of_another_map():
    g = SubgoalGeometry(13, 17, 3, WALL)
    with pytest.raises(ValueError, match="not a 13x17 map"):
        g.window_mask(np.zeros((1, 14, 17, 3), np.uint8), np.zeros((1, 2), np.int64))
    with pytest.raises(ValueError, match="wall_rgb"):
        SubgoalGeometry(13, 17, 3, (1, 2))


# ----------------------------------------------------------------------------- the own goal


def test_own_goal_is_the_best_scored_reachable_cell():
    g = SubgoalGeometry.for_structures([SEALED], 2, WALL)
    start = np.array([[1, 1]])
    obs = frames(SEALED, start)

    def scores(o):
        sc = np.zeros((len(o), 4, 7), np.float32)
        sc[:, 2, 5] = 50.0  # behind the wall: unreachable
        sc[:, 1, 1] = 40.0  # the agent's own cell: never its goal
        sc[:, 2, 2] = 7.0
        sc[:, 2, 1] = 7.0  # a tie with (2, 2): the first in row-major order wins
        return sc

    goals, has = OwnGoal(scores, g)(obs, start)
    np.testing.assert_array_equal(goals, [[2, 1]])
    assert has.tolist() == [True]
    # from the right room it is reachable and wins
    goals, _ = OwnGoal(scores, g)(frames(SEALED, [[1, 4]]), np.array([[1, 4]]))
    np.testing.assert_array_equal(goals, [[2, 5]])


def test_goal_source_own_mode_reads_the_picker_only():
    g = SubgoalGeometry.for_structures([SEALED], 2, WALL)
    mech = SubgoalMechanics(g, 2)
    seen = []

    def picker(obs, cells):
        seen.append(cells.copy())
        return np.array([[2, 2], [1, 5]]), np.array([True, False])

    src = GoalSource(None, mech, "own", picker=picker)
    emb = np.array([[1 / 7, 1 / 4, 0, 0], [4 / 7, 1 / 4, 0, 0]], np.float32)
    starts = EpisodeStarts(np.arange(2), emb, frames(SEALED, [[1, 1], [1, 4]]), np.array([7, 9]))
    src.start(starts, 0.0)
    np.testing.assert_array_equal(seen[0], [[1, 1], [1, 4]])
    np.testing.assert_array_equal(mech.goal, [[2, 2], [1, 5]])
    assert mech.goal_active.tolist() == [True, False]
    with pytest.raises(ValueError, match="picker"):
        GoalSource(None, mech, "own")
    with pytest.raises(ValueError, match="buffer"):
        GoalSource(None, mech, "buffer")
    with pytest.raises(ValueError, match="colour"):
        GoalSource(None, mech, "given")


# ----------------------------------------------------------------------------- goal network


def test_goal_targets_by_hand():
    first = np.zeros((2, 8, 14, 3), np.uint8)  # a 4x7 map at rgb_scale 2
    first[0, 2:4, 4:6] = (1, 2, 3)  # cell (1, 2)
    frames_, ends, rets = goal_targets(first, np.array([[1, 2], [3, 6]]), [10.0, 0.5], 4, 7)
    assert frames_.shape == (2, 4, 7, 3)
    assert tuple(frames_[0, 1, 2]) == (1, 2, 3) and not frames_[1].any()
    np.testing.assert_array_equal(ends, [1 * 7 + 2, 3 * 7 + 6])
    np.testing.assert_allclose(rets, [10.0, 0.5])
    with pytest.raises(ValueError, match="outside the map"):
        goal_targets(first, np.array([[4, 0], [0, 0]]), [0, 0], 4, 7)


def _synthetic_episodes(rng, k, h=6, w=8):
    """First frames of floor with one marked cell; an episode ends on the mark with return 10,
    elsewhere with 0."""
    first = np.full((k, h, w, 3), 255, np.uint8)
    mark = np.stack([rng.integers(0, h, k), rng.integers(0, w, k)], axis=1)
    first[np.arange(k), mark[:, 0], mark[:, 1]] = GOLD
    on = rng.random(k) < 0.5
    end = np.where(on[:, None], mark, np.stack([rng.integers(0, h, k), rng.integers(0, w, k)], 1))
    hit = (end == mark).all(axis=1)
    return first, end, np.where(hit, 10.0, 0.0), mark


def test_goal_learner_learns_which_cells_end_good_episodes():
    rng = np.random.default_rng(0)
    learner = GoalLearner(GoalNet(6, 8, 8, seed=0), memory=2000, batch=64, updates=300, lr=3e-3,
                          seed=1)  # fmt: skip
    first, end, ret, _ = _synthetic_episodes(rng, 2000)
    learner.add(first, end, ret)
    st = learner.update()
    assert st.updates == 300 and st.samples == 2000 and st.loss < 2.0
    test_first, _, _, mark = _synthetic_episodes(rng, 50)
    best = learner.scores(test_first).reshape(50, -1).argmax(axis=1)
    assert (best == mark[:, 0] * 8 + mark[:, 1]).mean() >= 0.95


def test_goal_learner_memory_is_a_ring_and_resumes_exactly():
    rng = np.random.default_rng(1)
    a = GoalLearner(GoalNet(6, 8, 4, seed=3), memory=50, batch=16, updates=2, lr=1e-3, seed=4)
    first, end, ret, _ = _synthetic_episodes(rng, 70)
    a.add(first, end, ret)
    assert a.size == 50 and a.pos == 20
    np.testing.assert_array_equal(a.frames[0], first[50])  # the oldest made room
    a.update()
    b = GoalLearner(GoalNet(6, 8, 4, seed=99), memory=50, batch=16, updates=2, lr=1e-3, seed=0)
    b.net.load_state_dict(a.net.state_dict())
    b.load_state_dict(a.state_dict())
    more = _synthetic_episodes(rng, 5)[:3]
    for x in (a, b):
        x.add(*more)
        x.update()
    for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True):
        assert torch.equal(p, q)
    assert a.num_updates == b.num_updates == 4
    small = GoalLearner(GoalNet(6, 8, 4), memory=10, batch=4, updates=1, lr=1e-3, seed=0)
    with pytest.raises(Exception, match="goal_memory"):
        small.load_state_dict(a.state_dict())


def test_agent_checkpoint_keeps_the_goal_network(tmp_path):
    a = HierarchicalDTSIL("train12", tiny_config(seed="5", **{"ppo.num_steps": "48"}))
    a.iterate()
    assert a.goal_learner.num_updates > 0 and a.goal_learner.size > 0
    a.save(tmp_path / "a.pt")
    b = HierarchicalDTSIL.load(tmp_path / "a.pt")
    ma, mb = a.iterate(), b.iterate()
    assert ma.get("goal_net_loss") == mb.get("goal_net_loss")
    for p, q in zip(a.goal_learner.net.parameters(), b.goal_learner.net.parameters(),
                    strict=True):  # fmt: skip
        assert torch.equal(p, q)
    np.testing.assert_array_equal(a.goal_learner.returns, b.goal_learner.returns)


# ----------------------------------------------------------------------------- no colour rule


class _Recoloured:
    """A vector env whose frames show the gold and the apples in other colours."""

    NEW = {GOLD: (0, 160, 60), APPLE: (150, 0, 170)}

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _paint(self, obs):
        out = obs.copy()
        for old, new in self.NEW.items():
            out[(obs == np.array(old, np.uint8)).all(axis=-1)] = new
        return out

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return self._paint(obs), info

    def step(self, actions):
        obs, reward, term, trunc, info = self.env.step(actions)
        info = dict(info)
        if "final_obs" in info:
            info["final_obs"] = self._paint(np.asarray(info["final_obs"]))
        return self._paint(obs), reward, term, trunc, info


def _run(monkeypatch, recolour: bool, exploit_goal: str = "buffer"):
    make = HierarchicalDTSIL._make_env

    def env(self, task, n, **extra):
        e = make(self, task, n, **extra)
        return _Recoloured(e) if recolour else e

    monkeypatch.setattr(HierarchicalDTSIL, "_make_env", env)
    cfg = tiny_config(seed="2", **{"hier.exploit_goal": exploit_goal, "ppo.num_steps": "48"})
    agent = HierarchicalDTSIL("train12", cfg)
    rows = [agent.iterate() for _ in range(3)]
    out = {
        "metrics": [(m.avg_reward, m.num_cells, m.policy_loss, m.sl_loss,
                     m.get("goal_net_loss"), m.get("high_policy_loss")) for m in rows],
        "buffer": [(e.demo.embeddings.tobytes(), e.demo.actions.tobytes())
                   for e in agent.buffer.entries()],
    }  # fmt: skip
    for goal in ("own", "given"):
        res = agent.evaluate(8, task="test6", goal=goal, greedy="high")
        out[goal] = (res.returns.tolist(), res.goal_cells.tolist(), res.goal_reached.tolist())
    return out


def test_no_reward_finding_colour_rule_reaches_the_own_goal_agent(monkeypatch):
    """Gold and apples recoloured in every frame the agent sees, in training and at test.
    The networks are made blind to every colour but the walls' (their map input becomes the
    wall rule's), so whatever still differs was read off the gold or the apples by a rule
    outside them. Training (buffer goals) and the own-goal evaluation come out the same, bit
    for bit; the given goal (the colour rule, by request) sees the recolouring."""

    def wall_only(obs, height, width):
        s = obs.shape[1] // height
        x = obs[:, ::s, ::s, :] if s > 1 else obs
        wall = (x == torch.tensor(WALL, dtype=x.dtype)).all(dim=-1, keepdim=True)
        return wall.expand(*wall.shape[:-1], 3).permute(0, 3, 1, 2).float()

    monkeypatch.setattr(hier_nets, "map_cells", wall_only)
    plain, recoloured = _run(monkeypatch, False), _run(monkeypatch, True)
    assert plain["buffer"] and plain["metrics"] == recoloured["metrics"]
    assert plain["buffer"] == recoloured["buffer"]
    assert plain["own"] == recoloured["own"]
    assert plain["given"] != recoloured["given"]  # the check sees a colour rule when one acts
    assert all(g == [-1, -1] for g in recoloured["given"][1])  # no gold of the task's colour


def test_own_goal_agent_needs_no_gold_colour():
    spec = tasks.get("train12")
    walls_only = type(spec)(**{**spec.__dict__, "name": "train12_walls",
                               "map_colors": (("wall", WALL),)})  # fmt: skip
    agent = HierarchicalDTSIL(walls_only, tiny_config().__class__(
        **{**tiny_config().__dict__, "task": "train12_walls"}))  # fmt: skip
    agent.iterate()
    agent.evaluate(4, task=walls_only, goal="own")
    with pytest.raises(ValueError, match="colour"):
        agent.evaluate(4, task=walls_only, goal="given")


# ----------------------------------------------------------------------------- old configs


def test_a_config_of_the_version_before_keeps_its_rules():
    new = to_dict(HierConfig())
    added = {"exploit_goal", "goal", "goal_channels", "goal_memory", "goal_batch",
             "goal_updates", "goal_lr", "high_net"}  # fmt: skip
    old = {k: v for k, v in new.items() if k not in added}  # a section written before them
    assert len(old) == 14
    cfg = from_dict(HierConfig, old)
    assert (cfg.exploit_goal, cfg.goal) == ("gold", "given")
    assert from_dict(HierConfig, new) == HierConfig()  # today's: as written
    assert from_dict(HierConfig, {"horizon": 5}).goal == "own"  # a partial section: defaults
    with pytest.raises(ValueError, match="exploit_goal"):
        HierConfig(exploit_goal="oracle")
    with pytest.raises(ValueError, match="goal"):
        apply_overrides(default_config("train12", "hdtsil"), [("hier.goal", "oracle")])


# ----------------------------------------------------------------------------- your own loop


@pytest.fixture(scope="module")
def trained():
    agent = HierarchicalDTSIL("train12", tiny_config(seed="4", **{"ppo.num_steps": "48"}))
    for _ in range(2):
        agent.iterate()
    return agent


@pytest.mark.parametrize("goal", ["own", "given"])
def test_hierarchical_policy_in_a_gymnasium_loop_is_the_evaluation(trained, goal):
    seed = 17
    env1 = trained._make_env(trained.task, 1)
    col = trained._make_collector(env1, None, seed, learn=False, deterministic="high", goal=goal)
    col.num_steps = 46
    want = col.collect(1.0).episodes[0]
    env = gymnasium.make("hdtsil/AppleGold-v0", structures=tasks.get("train12").structures,
                         obs_type="rgb")  # fmt: skip
    pi = trained.policy(goal=goal, greedy="high", seed=seed)
    obs, info = env.reset(seed=seed)
    pi.reset(obs, info)
    actions, total = [], 0.0
    while True:
        a = pi.act(obs, info)
        actions.append(int(a))
        obs, r, term, trunc, info = env.step(a)
        total += float(r)
        if term or trunc:
            break
    assert actions == want.episode.actions.tolist()
    assert total == pytest.approx(want.env_return)
    with pytest.raises(ValueError, match="shape"):
        pi.act(obs[:-1], info)
    fresh = trained.policy(goal=goal)
    with pytest.raises(RuntimeError, match="reset"):
        fresh.act(obs, info)


def test_flat_policy_in_a_loop_is_the_collector():
    cfg = apply_overrides(default_config("apple_gold", "dtsil"), [
        ("ppo.num_envs", "4"), ("ppo.num_steps", "64"), ("progress", "false"),
        ("tensorboard", "false"), ("total_steps", "100000"),
    ])  # fmt: skip
    agent = FlatDTSIL("apple_gold", cfg)
    for _ in range(3):
        agent.iterate()
    assert len(agent.buffer) > 0
    seed, opts = 23, agent.task.env_options(agent.config.task_options)
    buf = agent.buffer.copy()
    col = build_collector(
        agent.task.make_vector_env(1, **opts), agent.spec, agent.algo, buf, agent.net,
        agent._make_follower(1), num_steps=200, obs_input=agent.obs_input, env_seed=seed,
        action_seed=seed + 1, random_seed=seed + 2, record_obs=False,
    )  # fmt: skip
    # the loop's parts draw from the buffer as the collector's first episode did (progress 0)
    controller, demos = build_flat_parts(
        col.action_space, agent.algo, agent.buffer.copy(), agent.net, agent._make_follower(1),
        agent.obs_input, seed + 1, seed + 2,
    )  # fmt: skip
    pi = LoopPolicy(controller, demos, agent.obs_input, emb_dim=agent.spec.dim, progress=0.0)
    want = col.collect(0.0).episodes[0]
    env = agent.task.make_env(**opts)
    obs, info = env.reset(seed=seed)
    pi.reset(obs, info)
    actions = []
    while True:
        a = pi.act(obs, info)
        actions.append(int(a))
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    assert actions == want.episode.actions.tolist()
    # the agent's own: exploitation demos from a copy of its buffer, which it leaves alone
    before = agent.buffer.to_bytes()
    user = agent.policy()
    obs, info = env.reset(seed=1)
    user.reset(obs, info)
    assert env.action_space.contains(user.act(obs, info))
    assert agent.buffer.to_bytes() == before
    with pytest.raises(ValueError, match="embedding"):
        user.act(obs, {"embedding": np.zeros(2, np.float32)})


def test_the_documented_loop_runs(trained):
    """The loop of docs/hierarchy.md, as written, with a trained agent."""
    doc = (Path(__file__).resolve().parents[2] / "docs" / "hierarchy.md").read_text()
    blocks = [b.split("```", 1)[0] for b in doc.split("```python\n")[1:]]
    (loop,) = [b for b in blocks if "gymnasium.make" in b]
    scope = {"agent": trained}
    exec(compile(loop, "docs/hierarchy.md", "exec"), scope)
    assert scope["terminated"] or scope["truncated"]
