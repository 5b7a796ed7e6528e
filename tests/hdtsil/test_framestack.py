"""Frame-stack observations kept as newest frames (hdtsil.nets.framestack): the stacks rebuilt from
them equal the env's, SL segments built from frames equal those built from stacks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hdtsil.buffer import Demo
from hdtsil.learn.sl import sample_segments
from hdtsil.nets.framestack import gather_stacks, newest_frames, stack_frames
from tests.hypothesis_profiles import examples


def _stacks_of(frames: np.ndarray, k: int) -> np.ndarray:
    """Slow reference: the env's rule, a first frame repeated, then shift and append."""
    stack = np.repeat(frames[0], k, axis=0)
    out = [stack.copy()]
    for f in frames[1:]:
        stack = np.concatenate([stack[1:], f])
        out.append(stack.copy())
    return np.stack(out)


@settings(max_examples=examples(40), deadline=None)
@given(st.integers(1, 12), st.integers(2, 5), st.integers(0, 2**31 - 1))
def test_stack_frames_matches_the_shift_rule(length, k, seed):
    frames = np.random.default_rng(seed).integers(0, 256, (length, 1, 3, 2)).astype(np.uint8)
    stacks = _stacks_of(frames, k)
    np.testing.assert_array_equal(stack_frames(frames, k), stacks)
    np.testing.assert_array_equal(newest_frames(stacks), frames)


def test_gather_stacks_stays_inside_each_episode():
    a = np.arange(3, dtype=np.uint8).reshape(3, 1, 1, 1)  # episode of 3 frames: 0 1 2
    b = 10 + np.arange(2, dtype=np.uint8).reshape(2, 1, 1, 1)  # 10 11
    flat = np.concatenate([a, b])
    idx = np.array([0, 2, 3, 4])
    first = np.array([0, 0, 3, 3])
    got = gather_stacks(flat, idx, first, 3)[..., 0, 0]
    np.testing.assert_array_equal(got, [[0, 0, 0], [0, 1, 2], [10, 10, 10], [10, 10, 11]])


def _demo(obs: np.ndarray, rng: np.random.Generator) -> Demo:
    n = len(obs)
    return Demo(
        embeddings=rng.random((n, 2)).astype(np.float32),
        actions=rng.integers(0, 4, n - 1),
        rewards=np.zeros(n - 1, np.float32),
        obs=obs,
        exploit=False,
    )


@settings(max_examples=examples(25), deadline=None)
@given(st.lists(st.integers(1, 9), min_size=1, max_size=4), st.integers(0, 2**31 - 1))
def test_segments_from_frames_equal_segments_from_stacks(lengths, seed):
    rng = np.random.default_rng(seed)
    frame_demos, stack_demos = [], []
    for n in lengths:
        frames = rng.integers(0, 256, (n + 1, 1, 4, 3)).astype(np.uint8)
        frame_demos.append(_demo(frames, rng))
        stack_demos.append(replace(frame_demos[-1], obs=_stacks_of(frames, 4)))
    a = sample_segments(frame_demos, 6, 3, np.random.default_rng(seed), True, frame_stack=4)
    b = sample_segments(stack_demos, 6, 3, np.random.default_rng(seed), True)
    assert a.obs.shape == b.obs.shape == (3, 6, 4, 4, 3)
    assert (a.obs == b.obs).all() and (a.actions == b.actions).all() and (a.emb == b.emb).all()
    # demos of whole stacks (a buffer from before frames were kept) are taken as they are
    c = sample_segments(stack_demos, 6, 3, np.random.default_rng(seed), True, frame_stack=4)
    assert (c.obs == b.obs).all()


def test_atari_stacks_are_rebuilt_exactly_from_newest_frames():
    pytest.importorskip("ale_py")
    import tasks

    env = tasks.get("montezuma").make_vector_env(1)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    episode = [obs[0]]  # from an episode's start: a whole episode or its beginning
    checked = 0
    for t in range(300):
        obs, _, term, trunc, info = env.step(rng.integers(0, 18, 1))
        episode.append(info["final_obs"][0])
        if term[0] or trunc[0] or t == 299:
            stacks = np.stack(episode)
            np.testing.assert_array_equal(stack_frames(newest_frames(stacks), 4), stacks)
            assert (stacks[-1, 0] != stacks[-1, 3]).any()  # the frames do change
            checked += 1
            episode = [obs[0]]
    assert checked >= 1
