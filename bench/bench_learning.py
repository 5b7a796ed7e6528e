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

``--mode gru``: the GRU backends (``NetConfig.gru_backend``) at the shapes one minibatch of
the Apple-Gold PPO update gives the GRU (8 envs x 128 steps, FC-64 inputs, H = 128), forward
+ backward of the GRU alone, for two cases: ``dtsil`` (resets at episode ends and part
switches, plus the minibatch's distinct demo parts, m+1 = 11 steps each from zero, in the same
call, as ``TrajectoryPolicy.forward`` does) and ``ppo`` (resets at episode ends only,
segments of up to 45 steps). Compared: ``packed`` (the hand-written unroll), ``torch``
(torch's GRU over the same packed segments), ``nn_gru_pack_sequence`` (``nn.GRU`` over
``pack_sequence(segments, enforce_sorted=False)``, unpacked with ``pad_packed_sequence``) and
``nn_gru_padded`` (the segments padded to the longest, one ``nn.GRU`` call). Then whole PPO
updates (4 epochs x 4 minibatches) with each ``gru_backend``, DTSIL and plain PPO (whose
resets are episode ends only). Trials of all variants are interleaved (round by round)
so that load from other processes falls on all alike. Writes
``bench/results/gru_backends.json`` (``_common.write_record``: command, commit, clean tree).

    .venv/bin/python bench/bench_learning.py --mode gru [--trials 40]

``--mode profile``: where the time of one PPO update goes (DTSIL, the synthetic rollout
above, 4 epochs x 4 minibatches of 8 envs x 128 steps): wall time per update of the GRU
unroll's forward and backward passes, the attention's, the rest of the forward pass, the rest
of the backward pass (the linear layers' products, the packing's gathers), the loss, gradient
clipping and the Adam step, with the allocator settings training uses
(``hdtsil.runtime``), measured with ``time.perf_counter`` around each (the torch
profiler inflates some of the large element-wise operations several times over on this
machine). Prints milliseconds per update; ``--out`` also writes them.

    .venv/bin/python bench/bench_learning.py --mode profile [--trials 4]

``--mode attention``: whole PPO updates (DTSIL, the synthetic rollout above) with the additive
attention computed in query chunks of 64, 128 (the default, ``attention.QUERY_CHUNK``), 256
and 1,024 rows (all of a minibatch at once, the tanh still recomputed in the backward pass),
and with ``kept``: the implementation before the chunks, one pass that keeps the (N, M, A)
tanh and the gathered (N, M, E) values for the backward pass; on the rollout above (every
part distinct, ~120 per minibatch), on one whose parts come from a pool of 24 (as many as an
Apple-Gold minibatch holds early in training) and on the rollout of the ninth iteration of a
DTSIL run on Apple-Gold (seed 0). Interleaved trials; writes
``bench/results/attention_chunks.json``.

    .venv/bin/python bench/bench_learning.py --mode attention [--trials 40]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from _common import command_line, machine_info, write_json, write_record
from torch import Tensor
from torch.nn.utils.rnn import pack_sequence, pad_packed_sequence, pad_sequence

from hdtsil.learn.ppo import PPOConfig, RolloutBatch, make_optimizer, ppo_update
from hdtsil.learn.sil import SILBuffer, SILConfig, sil_update
from hdtsil.learn.sl import SLConfig, sl_update
from hdtsil.nets import NetConfig, TrajectoryPolicy, attention
from hdtsil.nets.gru import GRU_BACKENDS, GRUGroup, gru_unroll, gru_unroll_many

RESULTS = Path(__file__).resolve().parent / "results" / "learning.json"
GRU_RESULTS = RESULTS.with_name("gru_backends.json")
D, M, N, T, EPISODE = 3, 10, 32, 128, 45


def rollout(
    policy: TrajectoryPolicy,
    rng: np.random.Generator,
    part_resets: bool = True,
    distinct_parts: int | None = None,
) -> RolloutBatch:
    """Synthetic rollout; ``part_resets=False``: resets at episode starts only (no demo
    follower, as for the PPO baselines); ``distinct_parts``: the parts drawn from a pool of
    that many (in training most environments follow one of a few stored trajectories), else
    all distinct."""
    emb = torch.from_numpy(rng.random((T, N, D), dtype=np.float32))
    step = (np.arange(T)[:, None] + rng.integers(0, EPISODE, N)[None, :]) % EPISODE
    # Episode starts and part switches.
    reset = torch.from_numpy((step % M) == 0 if part_resets else step == 0)
    parts = torch.from_numpy(rng.random((T, N, M + 1, D), dtype=np.float32))
    if distinct_parts is not None:
        pool = parts.reshape(T * N, M + 1, D)[:distinct_parts]
        parts = pool[torch.from_numpy(rng.integers(0, distinct_parts, (T, N)))]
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


def interleaved(fns: dict[str, Callable[[], object]], rounds: int) -> dict[str, list[float]]:
    """Seconds per call of each function, ``rounds`` rounds that call every function once
    (order reversed every other round), after one warm-up round."""
    for fn in fns.values():
        fn()
    secs: dict[str, list[float]] = {name: [] for name in fns}
    names = list(fns)
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            fns[name]()
            secs[name].append(time.perf_counter() - t0)
    return secs


def _segments(groups: list[GRUGroup]) -> tuple[list[tuple[int, int, int, int]], list[int]]:
    """The segments of the groups' sequences: (row of the first step in sequence-major rows,
    length, h0 row or -1 for a zero start) each, and each group's row offset."""
    segs, row, h0_row, offsets = [], 0, 0, []
    for x, _, reset in groups:
        t_len, b = x.shape[:2]
        offsets.append(row)
        r = torch.zeros(t_len, b, dtype=torch.bool) if reset is None else reset
        for e in range(b):
            starts = [0, *(torch.nonzero(r[1:, e]).squeeze(1) + 1).tolist(), t_len]
            for a, c in zip(starts[:-1], starts[1:], strict=True):
                from_h0 = a == 0 and not bool(r[0, e])
                segs.append((row + e * t_len + a, c - a, h0_row + e if from_h0 else -1, e))
        row += t_len * b
        h0_row += b
    return segs, offsets


def _nn_gru_segments(gru: torch.nn.GRU, groups: list[GRUGroup], padded: bool) -> list[Tensor]:
    """The groups through ``nn.GRU`` as a list of segments (the textbook route): packed with
    ``pack_sequence(enforce_sorted=False)`` or padded to the longest (one call), then the
    valid steps gathered back into each group's (T, B, H)."""
    segs, _ = _segments(groups)
    rows = torch.cat([x.transpose(0, 1).reshape(-1, x.shape[-1]) for x, _, _ in groups])
    h0_all = torch.cat([h0 for _, h0, _ in groups])
    lengths = [n for _, n, _, _ in segs]
    pieces = rows.split(lengths)  # segments are contiguous in sequence-major rows, in order
    zero = h0_all.new_zeros(1, h0_all.shape[1])
    hx = torch.cat([h0_all[k : k + 1] if k >= 0 else zero for _, _, k, _ in segs]).unsqueeze(0)
    if padded:
        out, _ = gru(pad_sequence(list(pieces)), hx)  # (P, S, H)
    else:
        out, _ = pad_packed_sequence(gru(pack_sequence(list(pieces), enforce_sorted=False), hx)[0])
    pos = torch.cat([torch.arange(n) for n in lengths])
    col = torch.repeat_interleave(torch.arange(len(segs)), torch.tensor(lengths))
    flat = out[pos, col]  # sequence-major rows
    results, start = [], 0
    for x, _, _ in groups:
        t_len, b = x.shape[:2]
        results.append(flat[start : start + t_len * b].view(b, t_len, -1).transpose(0, 1))
        start += t_len * b
    return results


def gru_cases(rng: np.random.Generator) -> dict[str, tuple[list[GRUGroup], dict[str, int]]]:
    """The GRU inputs of one PPO minibatch (N/4 envs x T steps): ``dtsil`` (the agent's
    steps with resets at episode ends and part switches, and the distinct demo parts) and
    ``ppo`` (resets at episode ends only)."""
    pol = TrajectoryPolicy(D, gym.spaces.Discrete(5))
    mb = rollout(pol, rng).select_envs(np.arange(N // 4))
    _, _, _, _, _, h0 = pol._inputs(None, mb.emb, mb.demo, mb.demo_mask, mb.reset, mb.h0)
    parts = pol._unique_parts(mb.demo, mb.demo_mask)[0]
    e, b = pol.config.embed_units, N // 4
    x = torch.rand(T, b, e)
    h0 = torch.randn(b, pol.hidden_size) * 0.1
    step = (np.arange(T)[:, None] + rng.integers(0, EPISODE, b)[None, :]) % EPISODE
    episodes = torch.from_numpy(step == 0)
    xp = torch.rand(M + 1, parts.shape[0], e)
    hp = xp.new_zeros(parts.shape[0], pol.hidden_size)
    cases = {
        "dtsil": [(x, h0, mb.reset), (xp, hp, None)],
        "ppo": [(x.clone(), h0.clone(), episodes)],
    }
    out = {}
    for name, groups in cases.items():
        segs, _ = _segments(groups)
        lengths = [n for _, n, _, _ in segs]
        shape = {"segments": len(segs), "longest": max(lengths), "rows": sum(lengths)}
        if name == "dtsil":
            shape["demo_parts"] = int(parts.shape[0])
        out[name] = ([(g[0].requires_grad_(), g[1], g[2]) for g in groups], shape)
    return out


def bench_gru(args: argparse.Namespace) -> None:
    """``--mode gru``: see the module docstring."""
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    cell = torch.nn.GRUCell(64, 128)
    gru = torch.nn.GRU(64, 128)
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(gru, f"{name}_l0").copy_(getattr(cell, name))
    w = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
    results: list[dict[str, object]] = []

    def report(case: str, secs: dict[str, list[float]], **info: object) -> None:
        for variant, s in secs.items():
            med = float(np.median(s))
            row = {"case": case, "variant": variant, "median_ms": med * 1e3,
                   "min_ms": min(s) * 1e3, "trial_ms": [x * 1e3 for x in s], **info}  # fmt: skip
            results.append(row)
            print(f"{case:18s} {variant:22s} {med * 1e3:8.2f} ms (min {min(s) * 1e3:.2f})  "
                  f"{info}", flush=True)  # fmt: skip

    for case, (groups, shape) in gru_cases(rng).items():

        def run(fn: Callable[[], list[Tensor]]) -> Callable[[], None]:
            return lambda: sum(o.sum() for o in fn()).backward()

        fns = {
            **{
                b: run(lambda b=b: gru_unroll_many(groups, *w, backend=b))  # noqa: B023
                for b in GRU_BACKENDS
            },
            "nn_gru_pack_sequence": run(lambda: _nn_gru_segments(gru, groups, False)),  # noqa: B023
            "nn_gru_padded": run(lambda: _nn_gru_segments(gru, groups, True)),  # noqa: B023
        }
        ref = [o.detach() for o in gru_unroll_many(groups, *w, backend="packed")]
        for name in ("torch", "nn_gru_pack_sequence", "nn_gru_padded"):
            fn = (lambda: gru_unroll_many(groups, *w, backend="torch")) if name == "torch" else (  # noqa: B023
                lambda name=name: _nn_gru_segments(gru, groups, name == "nn_gru_padded")  # noqa: B023
            )  # fmt: skip
            for a, e in zip(fn(), ref, strict=True):
                torch.testing.assert_close(a.detach(), e, atol=1e-5, rtol=1e-4)
        report(f"gru_{case}", interleaved(fns, args.trials), **shape)

    cfg = PPOConfig()
    space = gym.spaces.Discrete(5)
    for tag, net in (("dtsil", NetConfig()), ("ppo", NetConfig(use_demo=False))):
        fns = {}
        for b in GRU_BACKENDS:
            pol = TrajectoryPolicy(D, space, config=dataclasses.replace(net, gru_backend=b))
            opt = make_optimizer(pol, cfg)
            batch = rollout(pol, np.random.default_rng(1), part_resets=net.use_demo)
            fns[b] = lambda pol=pol, opt=opt, batch=batch: ppo_update(pol, opt, batch, cfg, rng)
        report(f"ppo_update_{tag}", interleaved(fns, max(3, args.trials // 4)))

    note = (
        f"{os.cpu_count()} CPU cores shared with other processes (see the load averages); "
        "torch.set_num_threads(1); variants interleaved round by round; times are forward + "
        "backward of the GRU alone (gru_*) or one whole PPO update (ppo_update_*)"
    )
    sizes = {"num_envs": N, "num_steps": T, "minibatch_envs": N // 4, "embed_units": 64,
             "hidden_size": 128, "m": M, "episode": EPISODE}  # fmt: skip
    write_record(
        args.out or GRU_RESULTS, "gru_backends", results, load_before, note=note, sizes=sizes
    )


class _KeptAttention(torch.autograd.Function):
    """The additive attention before the query chunks (``--mode attention``'s baseline)."""

    @staticmethod
    def forward(ctx: Any, *inputs: Tensor) -> Tensor:
        query, keys, values, v, ids, mask = inputs
        (n, a), m = query.shape, keys.shape[1]
        keys, values = keys.contiguous(), values.contiguous()  # as the library's version
        th = keys.index_select(0, ids)  # (N, M, A)
        th.add_(query.unsqueeze(1)).tanh_()
        score = torch.mv(th.view(n * m, a), v).view(n, m)
        score.masked_fill_(~mask, attention.MASKED_SCORE)
        w = torch.softmax(score, dim=-1)
        w.mul_(mask.any(-1, keepdim=True))  # rows without a valid state: all weights 0
        vals = values.index_select(0, ids)  # (N, M, E)
        readout = torch.bmm(w.unsqueeze(1), vals).squeeze(1)
        ctx.save_for_backward(keys, values, v, ids, th, w, vals)
        return readout

    @staticmethod
    def backward(ctx: Any, d_readout: Tensor) -> tuple[Tensor | None, ...]:
        keys, values, v, ids, th, w, vals = ctx.saved_tensors
        d_readout = d_readout.contiguous()
        n, m, a = th.shape
        # Readout: d w[n, j] = values[ids[n], j] . d_readout[n]; d values = sum_n w[n] x d_r[n].
        d_w = torch.bmm(vals, d_readout.unsqueeze(2)).squeeze(2)  # (N, M)
        d_vals = w.unsqueeze(2) * d_readout.unsqueeze(1)
        d_values = torch.zeros_like(values).index_add_(0, ids, d_vals)
        # Softmax (masked weights are 0, so their score gradient is 0).
        d_score = w * (d_w - (w * d_w).sum(-1, keepdim=True))
        # score = v . th: d v = sum th * d_score; d pre = (1 - th^2) * d_score * v, with the
        # factor v applied after the reductions over M (queries) and over N (keys).
        d_v = torch.mv(th.view(n * m, a).t(), d_score.reshape(-1))
        u = torch.ops.aten.tanh_backward(d_score.unsqueeze(2).expand(n, m, a), th)
        d_query = u.sum(1).mul_(v)
        d_keys = torch.zeros_like(keys).index_add_(0, ids, u).mul_(v)
        return d_query, d_keys, d_values, d_v, None, None


def apple_gold_rollout(
    iterations: int = 8,
) -> tuple[TrajectoryPolicy, torch.optim.Optimizer, RolloutBatch]:
    """The policy, optimiser and rollout of the ninth iteration of a DTSIL run on Apple-Gold
    (seed 0, J = 1), as its PPO update receives them."""
    import tasks
    from hdtsil.agents import loop
    from hdtsil.agents.flat import FlatDTSIL
    from hdtsil.config import apply_overrides, default_config_for

    overrides = ["sl.updates_below=1", "sl.min_demos=1", "seed=0", "torch_threads=1",
                 "progress=false", "tensorboard=false"]  # fmt: skip
    agent = FlatDTSIL(
        "apple_gold",
        apply_overrides(default_config_for(tasks.get("apple_gold"), "dtsil"), overrides),
    )
    for _ in range(iterations):
        agent.iterate()
    seen: list[RolloutBatch] = []
    update = loop.ppo_update

    def capture(*a: Any, **k: Any) -> Any:
        seen.append(a[2])
        return update(*a, **k)

    loop.ppo_update = capture  # type: ignore[assignment]
    try:
        agent.iterate()
    finally:
        loop.ppo_update = update
    return agent.net, agent.optimizer, seen[0]


def bench_attention(args: argparse.Namespace) -> None:
    """``--mode attention``: see the module docstring."""
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    cfg = PPOConfig()
    pol = TrajectoryPolicy(D, gym.spaces.Discrete(5))
    opt = make_optimizer(pol, cfg)
    rng = np.random.default_rng(0)
    batches = {
        "distinct": (pol, opt, rollout(pol, np.random.default_rng(1))),
        "pool_24": (pol, opt, rollout(pol, np.random.default_rng(1), distinct_parts=24)),
        "apple_gold_run": apple_gold_rollout(),
    }
    default_fn, default_chunk = attention._AdditiveAttention, attention.QUERY_CHUNK

    def update(
        fn: type[torch.autograd.Function],
        chunk: int,
        pol: TrajectoryPolicy,
        opt: torch.optim.Optimizer,
        batch: RolloutBatch,
    ) -> Callable[[], None]:
        def run() -> None:
            attention._AdditiveAttention, attention.QUERY_CHUNK = fn, chunk  # type: ignore[misc]
            try:
                ppo_update(pol, opt, batch, cfg, rng)
            finally:
                attention._AdditiveAttention, attention.QUERY_CHUNK = default_fn, default_chunk

        return run

    results = []
    for parts, (p, o, batch) in batches.items():
        ids = p._unique_parts(batch.demo[:, : N // 4], batch.demo_mask[:, : N // 4])[2]
        k = int(ids.max()) + 1
        fns = {"kept": update(_KeptAttention, default_chunk, p, o, batch)}
        fns.update({f"chunk_{c}": update(default_fn, c, p, o, batch) for c in (64, 128, 256, 1024)})
        secs = interleaved(fns, args.trials)
        base = float(np.median(secs["kept"]))
        for name, s in secs.items():
            med = float(np.median(s))
            results.append({"parts": parts, "minibatch_distinct_parts": k, "variant": name,
                            "median_ms": med * 1e3, "min_ms": min(s) * 1e3, "vs_kept": med / base,
                            "trial_ms": [x * 1e3 for x in s]})  # fmt: skip
            print(f"{parts:9s} (K={k:3d}) {name:10s} {med * 1e3:8.1f} ms per PPO update "
                  f"({med / base:.3f} of kept)", flush=True)  # fmt: skip
    note = (
        "one whole PPO update (4 epochs x 4 minibatches of 8 envs x 128 steps, DTSIL policy) "
        "per trial, variants interleaved round by round, torch.set_num_threads(1)"
    )
    write_record(args.out or RESULTS.with_name("attention_chunks.json"), "attention_chunks",
                 results, load_before, note=note)  # fmt: skip


def bench_profile(args: argparse.Namespace) -> None:
    """``--mode profile``: see the module docstring."""
    import hdtsil.learn.ppo as ppo
    import hdtsil.nets.attention as attention
    import hdtsil.nets.gru as gru
    from hdtsil import runtime

    runtime.configure(1, allocator=True)  # as training does (RunConfig.tune_allocator)
    load_before = os.getloadavg()
    secs: dict[str, float] = {}

    def add(name: str, t0: float) -> None:
        secs[name] = secs.get(name, 0.0) + time.perf_counter() - t0

    def timing(fn: Callable[..., object], name: str) -> Callable[..., object]:
        def wrapped(*a: object, **k: object) -> object:
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                add(name, t0)

        return wrapped

    patched = [
        (gru._GRUUnroll, "forward", "gru_forward"),
        (gru._GRUUnroll, "backward", "gru_backward"),
        (attention._AdditiveAttention, "forward", "attention_forward"),
        (attention._AdditiveAttention, "backward", "attention_backward"),
    ]
    saved = [(cls, meth, cls.__dict__[meth]) for cls, meth, _ in patched]
    pol = TrajectoryPolicy(D, gym.spaces.Discrete(5))
    cfg = PPOConfig()
    opt = make_optimizer(pol, cfg)
    batch = rollout(pol, np.random.default_rng(1))
    rng = np.random.default_rng(0)
    ppo_update(pol, opt, batch, cfg, rng)  # warm-up
    wrapped_module = [
        (pol, "evaluate_actions", "forward_total"),
        (ppo, "ppo_loss", "loss"),
        (torch.Tensor, "backward", "backward_total"),
        (torch.nn.utils, "clip_grad_norm_", "clip_grad_norm"),
        (opt, "step", "adam_step"),
    ]
    originals = [(obj, name, getattr(obj, name)) for obj, name, _ in wrapped_module]
    try:
        for cls, meth, name in patched:
            setattr(cls, meth, staticmethod(timing(cls.__dict__[meth].__func__, name)))
        for obj, attr, name in wrapped_module:
            setattr(obj, attr, timing(getattr(obj, attr), name))
        t0 = time.perf_counter()
        for _ in range(args.trials):
            ppo_update(pol, opt, batch, cfg, rng)
        total = time.perf_counter() - t0
    finally:
        for cls, meth, fn in saved:
            setattr(cls, meth, fn)
        for obj, attr, fn in originals:
            if obj is pol or obj is opt:
                delattr(obj, attr)
            else:
                setattr(obj, attr, fn)
    ms = {k: v / args.trials * 1e3 for k, v in secs.items()}
    rows = {
        "ppo_update": total / args.trials * 1e3,
        "gru_forward": ms["gru_forward"],
        "attention_forward": ms["attention_forward"],
        "forward_rest": ms["forward_total"] - ms["gru_forward"] - ms["attention_forward"],
        "gru_backward": ms["gru_backward"],
        "attention_backward": ms["attention_backward"],
        "backward_rest": ms["backward_total"] - ms["gru_backward"] - ms["attention_backward"],
        "loss": ms["loss"],
        "clip_grad_norm": ms["clip_grad_norm"],
        "adam_step": ms["adam_step"],
    }
    rows["other"] = rows["ppo_update"] - sum(v for k, v in rows.items() if k != "ppo_update")
    for name, value in rows.items():
        print(f"{name:20s} {value:8.1f} ms per update", flush=True)
    if args.out:
        results = [{"part": k, "ms_per_update": round(v, 2)} for k, v in rows.items()]
        note = "wall ms per PPO update (time.perf_counter), torch.set_num_threads(1)"
        write_record(args.out, "ppo_update_profile", results, load_before, note=note)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--mode", choices=("learning", "gru", "profile", "attention"), default="learning"
    )
    parser.add_argument(
        "--trials", type=int, default=None, help="5 (learning), 40 (gru, attention), 4 (profile)"
    )
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.mode == "gru":
        args.trials = args.trials or 40
        bench_gru(args)
        return
    if args.mode == "attention":
        args.trials = args.trials or 40
        bench_attention(args)
        return
    if args.mode == "profile":
        args.trials = args.trials or 4
        bench_profile(args)
        return
    load_before = os.getloadavg()
    args.trials = args.trials or 5
    args.out = args.out or RESULTS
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
        "machine": machine_info(load_average_before=[round(x, 2) for x in load_before]),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "sizes": {"D": D, "m": M, "num_envs": N, "num_steps": T, "episode": EPISODE},
        "results": results,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
