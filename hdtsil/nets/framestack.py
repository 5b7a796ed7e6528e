"""Frame-stack observations kept as their newest frames (``TaskSpec.frame_stack`` = K > 1).

An observation (K, H, W) of such a task is the episode's last K frames, oldest first, and an
episode's first observation is its first frame repeated K times (Atari's preprocessing). So the
observations o_0 .. o_T of an episode are determined by the frames f_0 .. f_T, f_t = o_t[-1]:
``o_t[j] = f_max(t - (K - 1 - j), 0)``. The collector records (T + 1, 1, H, W) frames in
finished episodes (a quarter of the memory of the stacks, in the episode recorder and in the
trajectory buffer), and the stacks are rebuilt where a network needs them: supervised
imitation's segments (:func:`gather_stacks`) and the SIL replay (:func:`stack_frames`).
"""

from __future__ import annotations

import numpy as np


def newest_frames(obs: np.ndarray) -> np.ndarray:
    """``(..., K, H, W)`` stacks -> ``(..., 1, H, W)`` newest frames (a view)."""
    return obs[..., -1:, :, :]


def stack_frames(frames: np.ndarray, k: int) -> np.ndarray:
    """One episode's ``(T + 1, 1, H, W)`` frames -> its ``(T + 1, K, H, W)`` observations."""
    t = np.arange(len(frames))
    idx = np.maximum(t[:, None] - np.arange(k - 1, -1, -1)[None, :], 0)
    return frames[idx, 0]


def gather_stacks(flat: np.ndarray, idx: np.ndarray, first: np.ndarray, k: int) -> np.ndarray:
    """Stacks at rows ``idx`` of episodes' frames concatenated in ``flat`` (S, 1, H, W), each
    row's episode starting at row ``first`` (same shape as ``idx``): ``idx.shape + (K, H, W)``."""
    back = np.arange(k - 1, -1, -1)
    rows = np.maximum(idx[..., None] - back, first[..., None])
    return flat[rows, 0]
