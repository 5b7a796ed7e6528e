"""Cost of the learning building blocks at the paper's Apple-Gold sizes, on one CPU thread.

Times, on synthetic data shaped like an Apple-Gold DTSIL rollout (D = 3, m = 10, 32 envs x
128 steps, episodes of 45 steps, demo parts switching every 10 steps):

- ``act``: one collection step of :class:`TrajectoryPolicy` for 32 envs (mean over a
  rollout's 128 steps, whose demo parts switch as in collection);
- ``ppo_update``: one full PPO update (4 epochs x 4 minibatches) with demonstrations (DTSIL,
  demo parts encoded by the GRU as the release does, or ``demo_encoder="fc"``) and without
  (the plain PPO network), reported also as rollout steps per second of learning
  (4096 / time);
- ``sl_update``: J = 10 and J = 1 SL updates (32 segments of m steps, 4 minibatches);
- ``sil_update``: M = 4 SIL updates of 512 replayed transitions;
- the policy's GRU unroll against an ``nn.GRUCell`` loop (forward + backward, one minibatch).

Writes ``bench/results/learning.json`` (command line, machine, median and per-trial seconds).

    .venv/bin/python bench/bench_learning.py [--trials 5]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from _common import command_line, machine_info, write_json

from hdtsil.nets import NetConfig, TrajectoryPolicy
from hdtsil.nets.gru import gru_unroll
from hdtsil.ppo import PPOConfig, RolloutBatch, make_optimizer, ppo_update
from hdtsil.sil import SILBuffer, SILConfig, sil_update
from hdtsil.sl import SLConfig, sl_update

RESULTS = Path(__file__).resolve().parent / "results" / "learning.json"
D, M, N, T, EPISODE = 3, 10, 32, 128, 45


def rollout(policy: TrajectoryPolicy, rng: np.random.Generator) -> RolloutBatch:
    emb = torch.from_numpy(rng.random((T, N, D), dtype=np.float32))
    step = (np.arange(T)[:, None] + rng.integers(0, EPISODE, N)[None, :]) % EPISODE
    reset = torch.from_numpy((step % M) == 0)  # episode starts and part switches
    parts = torch.from_numpy(rng.random((T, N, M + 1, D), dtype=np.float32))
    part_id = torch.from_numpy(np.cumsum(reset.numpy(), axis=0))
    demo = parts.gather(0, part_id.clamp(max=T - 1)[..., None, None].expand_as(parts))
    mask = torch.ones(T, N, M + 1, dtype=torch.bool)
    h0 = policy.initial_state(N)
    with torch.no_grad():
        out = policy(None, emb, demo if policy.use_demo else None, mask, reset, h0)
        actions = out.dist.sample(torch.Generator().manual_seed(0))
        log_probs = out.dist.log_prob(actions)
    adv = torch.from_numpy(rng.normal(size=(T, N)).astype(np.float32))
    return RolloutBatch(
        None, emb, demo, mask, reset, h0, actions, log_probs, out.value, adv, adv + out.value
    )


class _Demo:
    def __init__(self, rng: np.random.Generator, length: int) -> None:
        self.embeddings = rng.random((length + 1, D), dtype=np.float32)
        self.actions = rng.integers(0, 5, length)


def timed(fn: Callable[[], object], trials: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(trials):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    space = gym.spaces.Discrete(5)
    cfg = PPOConfig()
    results: dict[str, dict[str, object]] = {}

    def record(name: str, secs: list[float], **extra: float) -> None:
        med = float(np.median(secs))
        results[name] = {"median_s": med, "trial_s": secs, **extra}
        print(f"{name:28s} {med * 1e3:9.2f} ms  {extra or ''}", flush=True)

    variants = {
        "dtsil": NetConfig(),
        "dtsil_fc": NetConfig(demo_encoder="fc"),
        "ppo": NetConfig(use_demo=False),
    }
    for tag, net in variants.items():
        use_demo = net.use_demo
        pol = TrajectoryPolicy(D, space, config=net)
        opt = make_optimizer(pol, cfg)
        batch = rollout(pol, rng)
        secs = timed(lambda: ppo_update(pol, opt, batch, cfg, rng), args.trials)  # noqa: B023
        record(f"ppo_update_{tag}", secs, steps_per_s=cfg.batch_size / float(np.median(secs)))
        h = pol.initial_state(N)

        def collect_steps() -> None:
            with pol.demo_cache():  # as the collector runs a rollout  # noqa: B023
                for t in range(T):  # the rollout's own parts: ~1 in 10 envs switches per step
                    d = batch.demo[t] if use_demo else None  # noqa: B023
                    mk = batch.demo_mask[t] if use_demo else None  # noqa: B023
                    pol.act(None, batch.emb[t], d, mk, batch.reset[t], h)  # noqa: B023

        secs = [x / T for x in timed(collect_steps, args.trials)]
        record(f"act_32_envs_{tag}", secs)

    pol = TrajectoryPolicy(D, space)
    opt = make_optimizer(pol, cfg)
    demos = [_Demo(rng, int(n)) for n in rng.integers(1, EPISODE + 1, 200)]
    for j, acc in ((10, None), (1, 1.0)):
        secs = timed(lambda: sl_update(pol, opt, demos, M, SLConfig(), rng, acc), args.trials)  # noqa: B023
        record(f"sl_update_J{j}", secs)

    pol = TrajectoryPolicy(D, space, config=NetConfig(use_demo=False))
    opt = make_optimizer(pol, cfg)
    sil_cfg = SILConfig()
    buf = SILBuffer(sil_cfg, D, hidden_size=pol.hidden_size)
    for _ in range(300):
        n = EPISODE
        buf.add_episode(rng.random((n, D)), rng.integers(0, 5, n), rng.random(n),
                        hidden=rng.normal(size=(n, pol.hidden_size)))  # fmt: skip
    record("sil_update_M4", timed(lambda: sil_update(pol, opt, buf, sil_cfg), args.trials))

    cell = torch.nn.GRUCell(64, 128)
    x = torch.rand(T, N // 4, 64, requires_grad=True)
    reset = torch.rand(T, N // 4) < 0.1
    keep = (~reset).unsqueeze(-1).float()
    h0 = torch.zeros(N // 4, 128)

    def loop() -> None:
        h, out = h0, []
        for t in range(T):
            h = cell(x[t], h * keep[t])
            out.append(h)
        torch.stack(out).sum().backward()

    def mine() -> None:
        w = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
        gru_unroll(x, h0, *w, reset=reset).sum().backward()

    record("gru_grucell_loop_fwd_bwd", timed(loop, args.trials * 4))
    record("gru_unroll_fwd_bwd", timed(mine, args.trials * 4))

    payload = {
        "command": command_line(),
        "machine": machine_info(),
        "sizes": {"D": D, "m": M, "num_envs": N, "num_steps": T, "episode": EPISODE},
        "results": results,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
