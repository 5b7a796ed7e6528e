"""The hierarchy's test-time memory (``HierarchicalDTSIL.evaluate_memory``, ``--memory``): the
goal source's memory mode on hand-made buffers, the exploitation probability, frozen weights,
one buffer per structure, measurements that leave the memory as it was."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hdtsil import HierarchicalDTSIL
from hdtsil.buffer import TrajectoryBuffer
from hdtsil.buffer.types import BufferConfig, Episode
from hdtsil.collect.control import EpisodeStarts
from hdtsil.collect.hierarchy import GoalSource
from hdtsil.collect.subgoals import SubgoalGeometry, SubgoalMechanics
from hdtsil.embedding import EmbeddingSpec
from tests.hdtsil.test_hierarchical import frames, tiny_config
from tests.hdtsil.test_own_goal import SEALED, WALL

# ----------------------------------------------------------------------------- goal source

H, W = SEALED.shape


def _emb(cells, sid=0):
    cells = np.asarray(cells, dtype=np.float32)
    out = np.zeros((len(cells), 4), np.float32)
    out[:, 0], out[:, 1] = cells[:, 1] / W, cells[:, 0] / H  # (x / W, y / H, reward, id)
    out[:, 3] = sid
    return out


def _spec():
    return EmbeddingSpec(4, location_dims=(0, 1), delta=(1 / W, 1 / H))


def _episode(cells, rewards, sid=0):
    emb = _emb(cells, sid)
    n = len(cells) - 1
    return Episode(
        embeddings=emb,
        actions=np.zeros(n, np.int64),
        rewards=np.asarray(rewards, np.float32),
    )


def _source(buffer, picked, exploit_prob=None):
    g = SubgoalGeometry.for_structures([SEALED], 2, WALL)
    mech = SubgoalMechanics(g, 2)

    def picker(obs, cells):
        return np.repeat(np.array([picked]), len(cells), axis=0), np.ones(len(cells), bool)

    return GoalSource(buffer, mech, "memory", picker=picker, exploit_prob=exploit_prob), mech


def _starts(cells, sid=0):
    return EpisodeStarts(
        np.arange(len(cells)), _emb(cells, sid), frames(SEALED, cells), np.full(len(cells), -1)
    )


def test_memory_mode_takes_the_own_goal_until_the_buffer_holds_the_structure():
    buf = TrajectoryBuffer(_spec(), BufferConfig(group_dims=(3,), top_k=1), seed=0)
    src, mech = _source(buf, [2, 5], exploit_prob=1.0)
    src.start(_starts([[1, 1], [1, 2]]), 0.0)
    np.testing.assert_array_equal(mech.goal, [[2, 5], [2, 5]])  # empty: the picker's
    assert mech.goal_active.tolist() == [True, True] and src.exploit.tolist() == [True, True]
    # one structure stored: its best entry's end cell, exploitation (p = 1)
    buf.add_episode(_episode([[1, 1], [2, 1], [2, 2]], [0.0, 5.0]))
    buf.add_episode(_episode([[1, 1], [1, 2]], [1.0]))
    src.start(_starts([[1, 1], [1, 2]]), 0.0)
    np.testing.assert_array_equal(mech.goal, [[2, 2], [2, 2]])
    assert src.exploit.tolist() == [True, True]
    # another structure's episodes are not this one's memory: still the picker's
    src.start(_starts([[1, 1]], sid=1), 0.0)
    np.testing.assert_array_equal(mech.goal[:1], [[2, 5]])
    with pytest.raises(ValueError, match="picker"):
        GoalSource(buf, mech, "memory")
    with pytest.raises(ValueError, match="exploit_prob"):
        GoalSource(buf, mech, "buffer", exploit_prob=1.0)


def test_exploit_prob_overrides_the_schedule():
    buf = TrajectoryBuffer(_spec(), BufferConfig(top_k=1), seed=3)
    buf.add_episode(_episode([[1, 1], [2, 1], [2, 2]], [0.0, 5.0]))
    # progress 0: the schedule explores; p = 1 exploits every draw, p = 0 none
    assert not any(d.exploit for d in buf.sample(50, 0.0))
    assert all(d.exploit for d in buf.sample(50, 0.0, exploit_prob=1.0))
    assert not any(d.exploit for d in buf.sample(50, 1.0, exploit_prob=0.0))
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="exploit_prob"):
            buf.sample(1, 0.0, exploit_prob=bad)


# ----------------------------------------------------------------------------- the agent


@pytest.fixture(scope="module")
def trained():
    agent = HierarchicalDTSIL("train12", tiny_config(seed="6", **{"ppo.num_steps": "48"}))
    for _ in range(2):
        agent.iterate()
    return agent


def _weights(agent):
    nets = (agent.high.net, agent.low.net, agent.goal_learner.net)
    return [{k: v.clone() for k, v in n.state_dict().items()} for n in nets]


def test_memory_leaves_the_weights_and_the_training_buffer_untouched(trained):
    before, buf = _weights(trained), trained.buffer.to_bytes()
    res = trained.evaluate_memory(memory=6, episodes=2, task="val6", points=[0, 3, 6])
    for a, b in zip(before, _weights(trained), strict=True):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert trained.buffer.to_bytes() == buf
    assert res.points == (0, 3, 6) and len(res.reports) == 3
    for rep in res.reports:  # equal exploitation episodes per structure at every point
        assert np.bincount(rep.local_structure, minlength=6).tolist() == [2] * 6
    assert (res.cells[0] == 0).all() and (res.cells[-1] > 0).all()
    assert ((res.memory_gold >= 0) & (res.memory_gold <= 1)).all()


def test_memory_keeps_one_buffer_per_structure(trained):
    res = trained.evaluate_memory(memory=4, episodes=1, task="val6", points=[4])
    ids = [18 + k for k in range(6)]  # val6's structure ids
    assert len({id(b) for b in res.buffers}) == 6
    for sid, buf in zip(ids, res.buffers, strict=True):
        ends = [e.demo.embeddings[-1] for e in buf.entries()]
        assert ends and {int(round(float(e[3]))) for e in ends} == {sid}
    assert res.cells[0].tolist() == [len(b) for b in res.buffers]


def test_measurements_leave_the_memory_as_it_was(trained):
    """A measurement at 2 memory episodes changes nothing of what the memory holds at 5."""
    a = trained.evaluate_memory(memory=5, episodes=2, task="val6", points=[0, 5], seed=300)
    b = trained.evaluate_memory(memory=5, episodes=2, task="val6", points=[0, 2, 5], seed=300)
    assert [x.to_bytes() for x in a.buffers] == [x.to_bytes() for x in b.buffers]
    np.testing.assert_array_equal(a.cells[-1], b.cells[-1])
    np.testing.assert_array_equal(a.reports[-1].returns, b.reports[-1].returns)
    np.testing.assert_array_equal(a.reports[0].returns, b.reports[0].returns)


def test_memory_refuses_bad_arguments(trained):
    with pytest.raises(ValueError, match="points"):
        trained.evaluate_memory(memory=5, episodes=1, task="val6", points=[0, 7])
    with pytest.raises(ValueError, match="memory must be"):
        trained.evaluate_memory(memory=-1, episodes=1, task="val6")
