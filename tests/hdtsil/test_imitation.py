"""DemoFollower: Eq. 1 reward, look-ahead, parts and switching, against hand-made sequences
and a slow per-env reference."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hdtsil.collect.imitation import DemoFollower, RewardFn, identity
from hdtsil.embedding import EmbeddingSpec
from tasks.atari import atari_reward
from tests.hypothesis_profiles import examples

# One exact dimension: an embedding value is its own cell, which keeps hand-made demos legible.
SPEC1 = EmbeddingSpec(dim=1)


def demo(*values: float) -> np.ndarray:
    """A 1-D demo g[0 .. L] with the given values."""
    return np.asarray(values, dtype=np.float64).reshape(-1, 1)


def step1(follower: DemoFollower, *values: float, rewards: tuple[float, ...] | None = None):
    e = np.asarray(values, dtype=np.float64).reshape(-1, 1)
    r = np.zeros(len(values)) if rewards is None else np.asarray(rewards, dtype=np.float64)
    return follower.step(e, r)


def single(d: np.ndarray, **kwargs) -> DemoFollower:
    f = DemoFollower(SPEC1, 1, **kwargs)
    f.set_demo([0], [d])
    return f


# --------------------------------------------------------------------- Eq. 1 and look-ahead


def test_starts_on_the_start_state():
    f = single(demo(0, 1, 2, 3))
    assert f.u.tolist() == [0]
    assert f.part_start.tolist() == [0]
    assert f.length.tolist() == [3]
    assert not f.completed[0]
    # Staying on (or returning to) the start state g[0] is not a match.
    res = step1(f, 0)
    assert not res.matched[0] and res.reward[0] == 0.0 and f.u[0] == 0


def test_match_on_a_later_index_jumps_u_to_the_furthest_match():
    # Window after u=0 with Δt=4 is g[1..4] = (1, 7, 3, 7): 7 matches at 2 and 4 -> u = 4.
    f = single(demo(0, 1, 7, 3, 7, 5, 6), lookahead=4, part_len=10)
    res = step1(f, 7)
    assert res.matched[0]
    assert f.u[0] == 4
    assert res.reward[0] == pytest.approx(0.1)
    # Next window g[5..6]: 6 at index 6 (skipping 5) is the last state -> completed.
    res = step1(f, 6)
    assert res.matched[0] and f.u[0] == 6 and f.completed[0]


def test_no_match_gives_zero_and_keeps_u():
    f = single(demo(0, 1, 2, 3, 4, 5), lookahead=2, part_len=10)
    for value in (0, 3, 9):  # start state, just outside the window (u+3), unknown cell
        res = step1(f, value, rewards=(1.0,))
        assert not res.matched[0]
        assert res.reward[0] == 0.0
        assert f.u[0] == 0
    step1(f, 2)  # u = 2 (window g[1..2])
    res = step1(f, 1)  # behind u: no reward for going back
    assert not res.matched[0] and res.reward[0] == 0.0 and f.u[0] == 2


def test_window_edge_is_inclusive():
    f = single(demo(0, 1, 2, 3, 4), lookahead=3, part_len=10)
    assert step1(f, 3).matched[0]  # u + Δt exactly
    assert f.u[0] == 3


@pytest.mark.parametrize(
    ("reward_fn", "r", "expected"),
    [
        (identity, -0.05, 0.05),
        (identity, 10.0, 10.1),
        (atari_reward, 5.0, 2.1),
        (atari_reward, 0.25, 0.6),
        (atari_reward, -1.0, 0.1),
    ],
)
def test_env_reward_goes_through_f_on_match_only(reward_fn: RewardFn, r: float, expected: float):
    f = single(demo(0, 1, 2), reward_fn=reward_fn)
    miss = step1(f, 5, rewards=(r,))
    assert miss.reward[0] == 0.0
    hit = step1(f, 1, rewards=(r,))
    assert hit.reward.dtype == np.float32
    assert hit.reward[0] == pytest.approx(expected, abs=1e-6)


def test_r_im_is_configurable():
    f = single(demo(0, 1), r_im=0.5)
    assert step1(f, 1, rewards=(1.0,)).reward[0] == pytest.approx(1.5)


def test_location_dims_match_by_cell_not_by_value():
    spec = EmbeddingSpec(dim=2, location_dims=(0,), delta=0.1)
    f = DemoFollower(spec, 1, lookahead=2)
    f.set_demo([0], [np.array([[0.05, 0.0], [0.12, 0.0], [0.25, 1.0]])])
    assert not f.step(np.array([[0.12, 1.0]]), np.zeros(1)).matched[0]  # exact dim differs
    assert not f.step(np.array([[0.21, 0.0]]), np.zeros(1)).matched[0]  # cell 2, wrong dim 1
    res = f.step(np.array([[0.18, 0.0]]), np.zeros(1))  # same cell [0.1, 0.2) as g[1]
    assert res.matched[0] and f.u[0] == 1


# --------------------------------------------------------------------- parts and switching


def test_part_content_and_padding():
    f = single(demo(*range(7)), part_len=4, lookahead=2)
    np.testing.assert_array_equal(f.part()[0, :, 0], [0, 1, 2, 3, 4])
    assert f.part_mask[0].all()
    for v in (2, 4):  # u = 2, then u = 4 = p + m: switch
        step1(f, v)
    assert f.part_start[0] == 4
    np.testing.assert_array_equal(f.part()[0, :, 0], [4, 5, 6, 0, 0])
    np.testing.assert_array_equal(f.part_mask[0], [True, True, True, False, False])
    assert f.part().dtype == np.float32 and f.part().shape == (1, 5, 1)


def test_short_demo_part_is_padded_from_the_start():
    f = single(demo(3, 4), part_len=4)
    np.testing.assert_array_equal(f.part()[0, :, 0], [3, 4, 0, 0, 0])
    np.testing.assert_array_equal(f.part_mask[0], [True, True, False, False, False])


def test_part_switch_exact_timing_and_reset_flag():
    f = single(demo(*range(13)), part_len=4, lookahead=2)
    for v in (1, 2, 3):
        res = step1(f, v)
        assert res.matched[0] and not res.reset_hidden[0]
        assert f.part_start[0] == 0
    res = step1(f, 4)  # u reaches p + m = 4, the part's last state
    assert res.reset_hidden[0] and f.part_start[0] == 4
    np.testing.assert_array_equal(f.part()[0, :, 0], [4, 5, 6, 7, 8])
    res = step1(f, 4)  # no move, no reset
    assert not res.matched[0] and not res.reset_hidden[0]
    step1(f, 6)
    step1(f, 7)
    res = step1(f, 9)  # jumps past p + m = 8: next part starts where u landed
    assert res.reset_hidden[0] and f.part_start[0] == 9 and f.u[0] == 9
    np.testing.assert_array_equal(f.part()[0, :, 0], [9, 10, 11, 12, 0])


def test_switch_margin_moves_the_switch_earlier():
    # margin = Δt - 1 = 1: switch once the window u+1 .. u+2 reaches past p + m = 4.
    f = single(demo(*range(13)), part_len=4, lookahead=2, switch_margin=1)
    for v in (1, 2):
        assert not step1(f, v).reset_hidden[0]
    res = step1(f, 3)
    assert res.reset_hidden[0] and f.part_start[0] == 3


def test_completion_gives_zero_reward_and_the_empty_part():
    f = single(demo(0, 1, 2, 3), part_len=10, lookahead=10)
    res = step1(f, 3, rewards=(10.0,))
    assert res.matched[0] and res.reward[0] == pytest.approx(10.1)
    assert res.reset_hidden[0]  # the part changed to the empty one
    assert f.completed[0] and f.u[0] == 3
    assert not f.part().any() and not f.part_mask.any()
    for v in (0, 1, 2, 3, 4):
        res = step1(f, v, rewards=(10.0,))
        assert res.reward[0] == 0.0 and not res.matched[0] and not res.reset_hidden[0]
    assert f.u[0] == 3 and f.success_ratio[0] == 1.0


def test_success_ratio():
    f = single(demo(*range(9)), lookahead=3)
    assert f.success_ratio[0] == 0.0
    step1(f, 3)
    assert f.success_ratio[0] == pytest.approx(3 / 8)
    step1(f, 4)
    assert f.success_ratio[0] == pytest.approx(4 / 8)
    f.set_demo([0], [demo(0, 1)])
    assert f.success_ratio[0] == 0.0


def test_empty_demo():
    f = DemoFollower(SPEC1, 2, part_len=3)
    # Before any set_demo every env follows the empty demo.
    assert f.completed.all() and f.length.tolist() == [0, 0]
    assert f.success_ratio.tolist() == [1.0, 1.0]
    assert not f.part().any() and not f.part_mask.any()
    res = step1(f, 0, 1, rewards=(1.0, 1.0))
    assert not res.matched.any() and not res.reward.any() and not res.reset_hidden.any()
    f.set_demo([1], [np.zeros((1, 1))])  # the buffer's all-zero demo, L = 0
    assert f.completed[1] and f.length[1] == 0 and not f.part_mask.any()
    assert step1(f, 0, 0).reward.tolist() == [0.0, 0.0]


def test_envs_are_independent():
    f = DemoFollower(SPEC1, 3, part_len=2, lookahead=2)
    f.set_demo([0, 1, 2], [demo(0, 1, 2, 3, 4), demo(0, 5, 6), demo(0, 1)])
    res = step1(f, 2, 9, 1, rewards=(1.0, 1.0, 1.0))
    assert res.matched.tolist() == [True, False, True]
    assert res.reward == pytest.approx([1.1, 0.0, 1.1])
    assert f.u.tolist() == [2, 0, 1]
    assert res.reset_hidden.tolist() == [True, False, True]  # switch at p+m=2; completion
    assert f.completed.tolist() == [False, False, True]
    before = (f.u, f.part_start, f.part(), f.part_mask)
    f.set_demo([1], [demo(8, 9, 10, 11)])
    after = (f.u, f.part_start, f.part(), f.part_mask)
    for b, a in zip(before, after, strict=True):
        np.testing.assert_array_equal(np.delete(b, 1, axis=0), np.delete(a, 1, axis=0))
    np.testing.assert_array_equal(f.part()[1, :, 0], [8, 9, 10])
    assert f.u[1] == 0 and f.length[1] == 3


def test_capacity_grows_without_touching_other_envs():
    f = DemoFollower(SPEC1, 2, part_len=2, lookahead=3, capacity=2)
    f.set_demo([0], [demo(0, 1, 2)])
    step1(f, 1, 0)
    f.set_demo([1], [demo(*range(50))])
    assert f.u.tolist() == [1, 0]
    assert step1(f, 2, 3).matched.tolist() == [True, True]
    assert f.completed.tolist() == [True, False]


def test_accepts_objects_with_embeddings():
    @dataclass
    class FakeDemo:
        embeddings: np.ndarray

    f = DemoFollower(SPEC1, 1)
    f.set_demo(np.array([0]), [FakeDemo(demo(0, 1, 2))])
    assert f.length[0] == 2 and step1(f, 2).matched[0]


def test_returned_arrays_are_copies():
    f = single(demo(0, 1, 2))
    f.part()[:] = 7
    f.u[:] = 5
    assert f.part()[0, 0, 0] == 0 and f.u[0] == 0


# --------------------------------------------------------------------- bad input


def test_bad_input_is_refused_with_a_clear_error():
    f = DemoFollower(SPEC1, 2)
    with pytest.raises(ValueError, match="next_embeddings has shape"):
        f.step(np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="env_rewards has shape"):
        f.step(np.zeros((2, 1)), np.zeros(3))
    with pytest.raises(ValueError, match="not all finite"):
        f.step(np.full((2, 1), np.nan), np.zeros(2))
    with pytest.raises(ValueError, match=r"demos\[1\] embeddings have shape"):
        f.set_demo([0, 1], [demo(0, 1), np.zeros((3, 2))])
    with pytest.raises(ValueError, match=r"demos\[0\] embeddings have shape"):
        f.set_demo([0], [np.zeros((0, 1))])
    with pytest.raises(ValueError, match="outside"):
        f.set_demo([2], [demo(0)])
    with pytest.raises(ValueError, match="repeat"):
        f.set_demo([1, 1], [demo(0), demo(0)])
    with pytest.raises(ValueError, match="2 env_ids but 1 demos"):
        f.set_demo([0, 1], [demo(0)])
    with pytest.raises(ValueError, match="switch_margin"):
        DemoFollower(SPEC1, 1, part_len=3, switch_margin=3)
    with pytest.raises(ValueError, match="reward_fn returned shape"):
        g = DemoFollower(SPEC1, 2, reward_fn=lambda r: r[:1])
        g.step(np.zeros((2, 1)), np.zeros(2))


# --------------------------------------------------------------------- slow reference


class ReferenceFollower:
    """Eq. 1 and B.2 written per env with plain loops over Python lists, from the spec."""

    def __init__(self, spec, n, m, dt, r_im, reward_fn, margin):
        self.spec, self.m, self.dt, self.r_im, self.f, self.margin = (
            spec,
            m,
            dt,
            r_im,
            reward_fn,
            margin,
        )
        self.demos = [[np.zeros(spec.dim)] for _ in range(n)]
        self.u = [0] * n
        self.p = [0] * n

    def set_demo(self, i, emb):
        self.demos[i] = [row.copy() for row in emb]
        self.u[i] = 0
        self.p[i] = 0

    def step(self, next_e, rewards):
        out = []
        for i, g in enumerate(self.demos):
            last = len(g) - 1
            matched, reset = False, False
            for j in range(min(self.u[i] + self.dt, last), self.u[i], -1):  # furthest first
                if self.spec.same_cell(next_e[i], g[j]):
                    self.u[i], matched = j, True
                    break
            if matched:
                if self.u[i] == last:
                    reset = True
                elif self.u[i] >= self.p[i] + self.m - self.margin:
                    self.p[i], reset = self.u[i], True
            fr = float(self.f(np.array([rewards[i]]))[0])
            out.append((fr + self.r_im if matched else 0.0, reset, matched))
        return out

    def part(self, i):
        g, rows, mask = self.demos[i], [], []
        for k in range(self.m + 1):
            j = self.p[i] + k
            real = j < len(g) and self.u[i] < len(g) - 1
            rows.append(g[j] if real else np.zeros(self.spec.dim))
            mask.append(real)
        return np.array(rows, dtype=np.float32), np.array(mask)


SPEC3 = EmbeddingSpec(dim=3, location_dims=(0, 1), delta=0.25)  # 4 x 4 cells + exact dim


def random_demo(rng: np.random.Generator, length: int) -> np.ndarray:
    cells = rng.integers(0, 4, size=(length + 1, 2))
    # Random offsets inside the cell, so matching must go through cell keys.
    loc = (cells + rng.uniform(0.05, 0.95, size=cells.shape)) * 0.25
    extra = rng.integers(0, 2, size=(length + 1, 1)).astype(np.float64)
    return np.concatenate([loc, extra], axis=1)


@settings(max_examples=examples(60), deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 6),
    m=st.integers(1, 6),
    dt=st.integers(1, 6),
    margin_frac=st.floats(0.0, 0.999),
    atari=st.booleans(),
)
def test_vectorised_step_equals_reference(seed, n, m, dt, margin_frac, atari):
    rng = np.random.default_rng(seed)
    margin = int(margin_frac * m)
    reward_fn = atari_reward if atari else identity
    fast = DemoFollower(
        SPEC3, n, part_len=m, lookahead=dt, reward_fn=reward_fn, switch_margin=margin, capacity=3
    )
    ref = ReferenceFollower(SPEC3, n, m, dt, 0.1, reward_fn, margin)
    demos: list[np.ndarray] = [np.zeros((1, 3)) for _ in range(n)]
    for _t in range(40):
        # Episodes end at random: new demos (sometimes empty, sometimes long) for those envs.
        ended = np.flatnonzero(rng.random(n) < 0.1)
        if ended.size:
            new = [
                np.zeros((1, 3)) if rng.random() < 0.15 else random_demo(rng, rng.integers(0, 30))
                for _ in ended
            ]
            fast.set_demo(ended, new)
            for i, d in zip(ended, new, strict=True):
                ref.set_demo(int(i), d)
                demos[int(i)] = d
        # Mostly visit a demo state near (and sometimes past) the window, else a random point.
        nxt = random_demo(rng, n - 1)
        for i in range(n):
            if rng.random() < 0.7:
                j = min(ref.u[i] + int(rng.integers(0, dt + 3)), len(demos[i]) - 1)
                nxt[i] = demos[i][j]
        rewards = rng.normal(size=n)
        res = fast.step(nxt, rewards)
        expected = ref.step(nxt, rewards)
        np.testing.assert_allclose(res.reward, [e[0] for e in expected], rtol=1e-6, atol=1e-6)
        assert res.reset_hidden.tolist() == [e[1] for e in expected]
        assert res.matched.tolist() == [e[2] for e in expected]
        assert fast.u.tolist() == ref.u
        assert fast.part_start.tolist() == ref.p
        part, mask = fast.part(), fast.part_mask
        for i in range(n):
            ref_part, ref_mask = ref.part(i)
            np.testing.assert_array_equal(part[i], ref_part)
            np.testing.assert_array_equal(mask[i], ref_mask)
        lengths = [len(d) - 1 for d in demos]
        assert fast.completed.tolist() == [u == L for u, L in zip(ref.u, lengths, strict=True)]
        ratios = [u / L if L else 1.0 for u, L in zip(ref.u, lengths, strict=True)]
        np.testing.assert_allclose(fast.success_ratio, ratios)
