"""What acts after a demonstration ends, on pointmaze1: the policy or uniform random actions.

From the buffer's cell just above the lower blue door, holding the blue key (reached by a
scripted path: the key, then (10.8, 10.95)), run N episodes of ``--steps`` steps with (a) a
trained run's policy, shown no demonstration part (what ``imitation.after_demo=policy`` does
once a demo is completed), sampled; (b) uniform random actions in [-1, 1]^2
(``after_demo=random``). Counts the episodes that open the lower door (its +2 with the
mass's centre below y = 10.45), that go through it (y < 8.8, the first cell below the
door's top), and that reach the treasure; also the policy's mean action at a few places.

    python bench/point_maze_after_demo.py RUN_DIR --out bench/results/point_maze/after_demo.json
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from _common import write_record

from hdtsil import FlatDTSIL
from tasks.point_maze import PointMazeEnv

ABOVE_DOOR = (10.8, 10.95)
KEY = (13.0, 13.0)


def _go(env: PointMazeEnv, target: tuple[float, float], steps: int = 300) -> None:
    for _ in range(steps):
        d = np.asarray(target) - env.position
        env.step(np.clip(2.0 * d, -1.0, 1.0))
        if np.linalg.norm(d) < 0.05:
            return


def _episode(seed: int, steps: int, act) -> dict[str, float | bool]:
    env = PointMazeEnv("pointmaze1")
    env.reset(seed=seed)
    _go(env, KEY)
    _go(env, ABOVE_DOOR)
    cum, lowest, opened_low = 1.0, float(env.position[1]), False
    state = None
    for _ in range(steps):
        a, state = act(env, cum, state)
        _, r, term, _, _ = env.step(a)
        cum += r
        lowest = min(lowest, float(env.position[1]))
        if r == 2.0 and env.position[1] < 10.45:
            opened_low = True
        if term:
            break
    return {"opened_lower_door": opened_low, "lowest_y": lowest, "return_from_start": cum,
            "through_lower_door": lowest < 8.8, "treasure": cum >= 9.0}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("run_dir", help="a pointmaze1 DTSIL run directory (checkpoint)")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()

    agent = FlatDTSIL.load(args.run_dir)
    pol = agent.net
    m1 = agent.config.agent.imitation.part_len + 1
    gen = torch.Generator().manual_seed(0)
    demo = np.zeros((1, m1, 3), np.float32)
    mask = np.zeros((1, m1), bool)

    def policy_act(env, cum, h):
        first = h is None
        h = pol.initial_state(1) if first else h
        x, y = env.position
        out = pol.act(env._obs()[None].astype(np.float32), np.array([[x, y, cum]], np.float32),
                      demo, mask, np.array([first]), h, generator=gen)  # fmt: skip
        return out.action.numpy()[0], out.h

    rng = np.random.default_rng(0)

    def random_act(env, cum, state):
        return rng.uniform(-1.0, 1.0, 2), state

    results = {}
    for name, act in (("policy", policy_act), ("random", random_act)):
        eps = [_episode(i, args.steps, act) for i in range(args.episodes)]
        results[name] = {
            "episodes": len(eps),
            "opened_lower_door": sum(e["opened_lower_door"] for e in eps),
            "through_lower_door": sum(e["through_lower_door"] for e in eps),
            "treasure": sum(e["treasure"] for e in eps),
            "lowest_y_min": min(e["lowest_y"] for e in eps),
        }
        print(name, results[name])
    means = {}
    env = PointMazeEnv("pointmaze1")
    env.reset(seed=0)
    _go(env, KEY)
    for where in [(11.0, 11.0), (12.0, 10.9), (9.0, 12.0), (15.0, 11.0), (5.0, 11.0)]:
        _go(env, where)
        for _ in range(5):
            env.step(np.zeros(2))
        x, y = env.position
        emb = np.array([[x, y, 1.0]], np.float32)
        obs = env._obs()[None].astype(np.float32)
        h0 = pol.initial_state(1)
        out = pol.act(obs, emb, demo, mask, np.array([True]), h0, deterministic=True)
        means[f"({x:.1f}, {y:.1f})"] = [round(float(v), 3) for v in out.action.numpy()[0]]
    print("policy mean action, key held, no demo part:", means)
    if args.out:
        rows = [{"actor": k, **v} for k, v in results.items()]
        write_record(
            args.out,
            "pointmaze1: what acts after a demonstration ends (above the lower door, key held)",
            rows,
            load_before,
            run=args.run_dir,
            run_env_steps=int(agent.env_steps),
            run_after_demo=agent.config.agent.imitation.after_demo,
            episodes=args.episodes,
            steps=args.steps,
            policy_log_std=[round(float(v), 4) for v in pol.pi_head.log_std.detach()],
            policy_mean_action_no_demo=means,
        )


if __name__ == "__main__":
    main()
