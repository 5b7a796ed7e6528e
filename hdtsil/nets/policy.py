"""The trajectory-conditioned policy of DTSIL (Appendix B.2 of Guo et al. 2020).

:class:`TrajectoryPolicy` (its docstring gives the network) and the records it returns
(:class:`PolicyOutput`, :class:`EvalOutput`, :class:`ActOutput`). Recurrent state is reset
explicitly: ``reset[t]`` zeroes h before step t (episode starts and demo-part switches,
Section 3.2), so a reset in mid-sequence gives exactly a fresh start.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hdtsil.nets.attention import additive_attention
from hdtsil.nets.config import NetConfig
from hdtsil.nets.encoders import make_encoder
from hdtsil.nets.gru import GRUGroup, gru_unroll_many
from hdtsil.nets.heads import ActionDist, CategoricalHead, GaussianHead


class PolicyOutput(NamedTuple):
    """Result of :meth:`TrajectoryPolicy.forward` over a (T, B) sequence."""

    dist: ActionDist
    """Action distribution with batch shape (T, B)."""
    value: Tensor
    """State values V(s_t), (T, B)."""
    h: Tensor
    """Hidden state after the last step, (B, H)."""


class EvalOutput(NamedTuple):
    """Log-probabilities, entropies and values of given actions over a (T, B) sequence."""

    log_prob: Tensor
    """(T, B)."""
    entropy: Tensor
    """(T, B)."""
    value: Tensor
    """(T, B)."""
    h: Tensor
    """(B, H)."""


class ActOutput(NamedTuple):
    """One collection step for B environments."""

    action: Tensor
    """(B,) int64 for categorical, (B, A) float32 (unclipped) for Gaussian."""
    log_prob: Tensor
    """(B,)."""
    value: Tensor
    """(B,)."""
    h: Tensor
    """Hidden state after this step, (B, H)."""


class _DemoCache(NamedTuple):
    """Encodings of the demo parts shown at the previous collection step."""

    versions: tuple[int, ...]
    demo: Tensor
    mask: Tensor
    enc: Tensor
    keys: Tensor


class TrajectoryPolicy(nn.Module):
    """Recurrent actor-critic conditioned on a demonstration part.

    Inputs per step t: the agent's own state embedding e_t, the current demonstration part
    g = (g_0 .. g_m) (m+1 embeddings, padded and masked past the demo's end), and optionally an
    observation o_t. The network:

    1. every embedding (the agent's and each demo state) -> fully-connected 64 units, ReLU;
    2. the agent's features -> GRU(128), hidden state h_t carried between steps;
    3. the demo part's features -> encoder outputs: the same GRU run over g_0 .. g_m from a
       zero state (``demo_encoder="gru"``, as the official release does) or the features
       themselves (``"fc"``);
    4. additive (Bahdanau) attention of h_t over the valid encoder outputs:
       ``score_j = v . tanh(W h_t + U enc_j)``, softmax over valid j, ``readout = sum_j w_j
       enc_j`` (:mod:`hdtsil.nets.attention`);
    5. ``[readout, h_t, obs features]`` -> linear policy head (categorical or Gaussian) and
       linear value head.

    ``use_demo=False`` drops steps 3-4 (same network otherwise): the recurrent PPO, PPO+EXP
    and PPO+SIL baselines. Demo offsets (``demo_offset_scale > 0``, a departure from B.2 for
    the point mazes): step 1 sees each demo state as its offset from the agent's own embedding
    at that step, times the scale, through a separate FC layer (``demo_embed``): "where the
    demonstration goes from here" instead of "where it is", so moving toward it is nearly a
    linear function of the input.

    The FC layers, attention and heads run batched over all T*B steps; only the GRU
    recurrence loops (:mod:`hdtsil.nets.gru`). Demo parts repeat over consecutive steps (they
    change only at part switches and episode starts) and across environments (the empty part,
    the best trajectory when exploiting), so each distinct part of a batch is encoded once;
    inside :meth:`demo_cache` (a rollout) the encodings are kept between calls of
    :meth:`act` and :meth:`value` and only the environments whose part changed are re-encoded
    (docs/training.md, "Throughput").

    Args:
        embed_dim: embedding dimensions D.
        action_space: ``gymnasium.spaces.Discrete`` (categorical head) or a 1-D
            ``gymnasium.spaces.Box`` (Gaussian head with state-independent log-std).
        obs_shape: observation shape, required unless ``config.encoder == "none"``.
        config: architecture, :class:`NetConfig`.
        seed: seeds the parameter initialisation (its own ``torch.Generator``).
        input_dims: the embedding dimensions the network sees, in order (default: all D);
            the task's ``EmbeddingSpec.net_dims`` (a structure id is left out).
        input_scale: factor per ``input_dims`` entry (or one for all), the spec's
            ``net_scale``. Inputs are always full D-wide embeddings; the selection and scaling
            happen here, once, for the agent's steps and the demonstration states alike.
    """

    def __init__(
        self,
        embed_dim: int,
        action_space: gym.Space,
        obs_shape: tuple[int, ...] | None = None,
        config: NetConfig | None = None,
        seed: int = 0,
        input_dims: tuple[int, ...] | list[int] | None = None,
        input_scale: float | tuple[float, ...] | list[float] = 1.0,
    ) -> None:
        super().__init__()
        config = config or NetConfig()
        if embed_dim <= 0:
            raise ValueError(f"TrajectoryPolicy embed_dim must be positive, got {embed_dim}")
        self.config = config
        self.embed_dim = int(embed_dim)
        dims = tuple(range(self.embed_dim)) if input_dims is None else tuple(input_dims)
        if not dims or any(not 0 <= d < self.embed_dim for d in dims):
            raise ValueError(f"input_dims {input_dims} must be indices in [0, {embed_dim})")
        scale = np.broadcast_to(np.asarray(input_scale, dtype=np.float32), (len(dims),))
        self.input_dims = dims
        self._identity_input = dims == tuple(range(self.embed_dim)) and bool(np.all(scale == 1))
        # Not persistent: they follow from the constructor's arguments, and checkpoints made
        # before they existed keep loading.
        self.register_buffer("_in_idx", torch.as_tensor(dims, dtype=torch.long), persistent=False)
        self.register_buffer("_in_scale", torch.as_tensor(scale.copy()), persistent=False)
        self.hidden_size = config.hidden_size
        self.use_demo = config.use_demo
        self.encoder = make_encoder(config.encoder, obs_shape, config)
        self.obs_shape = None if config.encoder == "none" else tuple(obs_shape or ())

        self.embed = nn.Linear(len(dims), config.embed_units)
        self.gru = nn.GRUCell(config.embed_units, config.hidden_size)
        feat = config.hidden_size + self.encoder.out_dim
        if self.use_demo:
            enc_dim = config.hidden_size if config.demo_encoder == "gru" else config.embed_units
            self.att_query = nn.Linear(config.hidden_size, config.attention_units)
            self.att_key = nn.Linear(enc_dim, config.attention_units)
            self.att_v = nn.Linear(config.attention_units, 1, bias=False)
            feat += enc_dim
        self.offsets = self.use_demo and config.demo_offset_scale > 0
        if self.offsets:
            self.demo_embed = nn.Linear(len(dims), config.embed_units)

        if isinstance(action_space, gym.spaces.Discrete):
            self.continuous = False
            self.action_shape: tuple[int, ...] = ()
            self.pi_head: nn.Module = CategoricalHead(feat, int(action_space.n))
        elif isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1:
            self.continuous = True
            self.action_shape = (int(action_space.shape[0]),)
            self.pi_head = GaussianHead(feat, self.action_shape[0], config.init_log_std)
        else:
            raise ValueError(
                f"TrajectoryPolicy supports Discrete or 1-D Box action spaces, got {action_space}"
            )
        self.v_head = nn.Linear(feat, 1)
        self._demo_cache: _DemoCache | None = None
        self._caching = False
        # Modules the demo encodings depend on (their parameters' versions key the cache).
        self._encoding_modules: tuple[nn.Module, ...] = ()
        if self.use_demo:
            self._encoding_modules = (self.embed, self.gru, self.att_key)
        self._init_parameters(torch.Generator().manual_seed(int(seed)))

    # ------------------------------------------------------------------ set-up

    def _init_parameters(self, gen: torch.Generator) -> None:
        """Orthogonal weights (gain sqrt 2 for ReLU/tanh layers), zero biases; policy head
        gain 0.01 and value head gain 1 (the PPO conventions of the official release)."""
        for module in self.modules():
            if isinstance(module, nn.Linear | nn.Conv2d):
                nn.init.orthogonal_(module.weight, math.sqrt(2.0), generator=gen)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        h = self.hidden_size
        for w in (self.gru.weight_ih, self.gru.weight_hh):
            for k in range(3):  # reset, update, new gates
                nn.init.orthogonal_(w.data[k * h : (k + 1) * h], 1.0, generator=gen)
        nn.init.zeros_(self.gru.bias_ih)
        nn.init.zeros_(self.gru.bias_hh)
        if self.use_demo:
            for lin in (self.att_query, self.att_key, self.att_v):
                nn.init.orthogonal_(lin.weight, 1.0, generator=gen)
        nn.init.orthogonal_(self.pi_head.linear.weight, 0.01, generator=gen)
        nn.init.orthogonal_(self.v_head.weight, 1.0, generator=gen)

    @property
    def device(self) -> torch.device:
        return self.v_head.weight.device

    def initial_state(self, batch: int) -> Tensor:
        """The zero hidden state, (batch, H)."""
        return torch.zeros(batch, self.hidden_size, device=self.device)

    # ------------------------------------------------------------------ inputs

    def _inputs(
        self,
        obs: Tensor | np.ndarray | None,
        emb: Tensor | np.ndarray,
        demo: Tensor | np.ndarray | None,
        demo_mask: Tensor | np.ndarray | None,
        reset: Tensor | np.ndarray,
        h0: Tensor | np.ndarray,
    ) -> tuple[Tensor | None, Tensor, Tensor | None, Tensor | None, Tensor, Tensor]:
        dev = self.device
        emb = torch.as_tensor(emb, dtype=torch.float32, device=dev)
        if emb.dim() != 3 or emb.shape[-1] != self.embed_dim:
            raise ValueError(f"emb has shape {tuple(emb.shape)}, expected (T, B, {self.embed_dim})")
        t, b = emb.shape[:2]
        reset = torch.as_tensor(reset, dtype=torch.bool, device=dev)
        if reset.shape != (t, b):
            raise ValueError(f"reset has shape {tuple(reset.shape)}, expected ({t}, {b})")
        h0 = torch.as_tensor(h0, dtype=torch.float32, device=dev)
        if h0.shape != (b, self.hidden_size):
            raise ValueError(f"h0 has shape {tuple(h0.shape)}, expected ({b}, {self.hidden_size})")
        if self.obs_shape is not None:
            if obs is None:
                raise ValueError(f"obs is required by the {self.config.encoder!r} encoder")
            obs = torch.as_tensor(obs, device=dev)
            if tuple(obs.shape) != (t, b, *self.obs_shape):
                raise ValueError(
                    f"obs has shape {tuple(obs.shape)}, expected ({t}, {b}, {self.obs_shape})"
                )
        else:
            obs = None
        if self.use_demo:
            if demo is None or demo_mask is None:
                raise ValueError("demo and demo_mask are required when use_demo is True")
            demo = torch.as_tensor(demo, dtype=torch.float32, device=dev)
            demo_mask = torch.as_tensor(demo_mask, dtype=torch.bool, device=dev)
            if demo.dim() != 4 or demo.shape[:2] != (t, b) or demo.shape[-1] != self.embed_dim:
                raise ValueError(
                    f"demo has shape {tuple(demo.shape)}, expected ({t}, {b}, m+1, "
                    f"{self.embed_dim})"
                )
            if demo_mask.shape != demo.shape[:3]:
                raise ValueError(
                    f"demo_mask has shape {tuple(demo_mask.shape)}, expected "
                    f"{tuple(demo.shape[:3])}"
                )
            if self.config.demo_encoder == "gru" and bool(
                (demo_mask[..., 1:] & ~demo_mask[..., :-1]).any()
            ):
                raise ValueError(
                    "demo_mask must mark a prefix of each part (valid states first, padding "
                    "after) for the 'gru' demo encoder"
                )
        else:
            demo = demo_mask = None
        if not self._identity_input:
            emb = self._net_view(emb)
            if demo is not None:
                demo = self._net_view(demo)
        return obs, emb, demo, demo_mask, reset, h0

    def _net_view(self, e: Tensor) -> Tensor:
        """The embedding dimensions the network sees, scaled (``input_dims``, ``input_scale``)."""
        return e.index_select(-1, self._in_idx) * self._in_scale

    # ------------------------------------------------------------------ network

    def _unroll_many(self, groups: list[GRUGroup]) -> list[Tensor]:
        """The policy's GRU over groups of sequences in one packed unroll (``gru_unroll_many``)."""
        g, backend = self.gru, self.config.gru_backend
        return gru_unroll_many(groups, g.weight_ih, g.weight_hh, g.bias_ih, g.bias_hh, backend)

    def _unroll(self, x: Tensor, reset: Tensor | None, h0: Tensor) -> Tensor:
        """GRU over time with h zeroed before every step where ``reset``; (T, B, H)."""
        return self._unroll_many([(x, h0, reset)])[0]

    def _part_sequences(self, d: Tensor) -> GRUGroup:
        """FC features (K, M, E) of K demo parts as GRU sequences: (M, K, E) from zero."""
        x = d.transpose(0, 1)
        return x, x.new_zeros(x.shape[1], self.hidden_size), None

    def _demo_features(self, parts: Tensor) -> Tensor:
        """FC features (K, M, E) of demo parts (K, M, D): ``demo_embed`` for offsets."""
        return F.relu((self.demo_embed if self.offsets else self.embed)(parts))

    def _encode_parts(self, parts: Tensor, mask: Tensor) -> Tensor:
        """Encoder outputs (K, M, E) for K demo parts (K, M, D) with prefix masks (K, M).

        The GRU runs over all M states from zero; padding comes after the valid states, so it
        can only change the outputs at padded positions, which the attention ignores.
        """
        d = self._demo_features(parts)
        if self.config.demo_encoder == "fc":
            return d
        return self._unroll_many([self._part_sequences(d)])[0].transpose(0, 1).contiguous()

    def _part_keys(self, parts: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Encoder outputs (K, M, E) and attention keys (K, M, A) of K demo parts."""
        enc = self._encode_parts(parts, mask)
        return enc, self.att_key(enc)

    def _cached_part_keys(self, parts: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`_part_keys` for one collection step (B parts) inside :meth:`demo_cache`,
        re-encoding only the rows whose part changed since the previous call. The cache is
        also dropped when a parameter it depends on was modified in place by an operation
        that bumps tensor version counters (``load_state_dict``, the for-loop optimisers);
        fused optimiser kernels do not bump them, hence the context manager."""
        versions = tuple(
            p._version for mod in self._encoding_modules for p in mod._parameters.values()
        )
        c = self._demo_cache
        if (
            c is None
            or c.versions != versions
            or c.demo.shape != parts.shape
            or c.demo.device != parts.device
        ):
            enc, keys = self._part_keys(parts, mask)
            self._demo_cache = _DemoCache(versions, parts.clone(), mask.clone(), enc, keys)
            return enc, keys
        changed = ~((parts == c.demo).all(-1).all(-1) & (mask == c.mask).all(-1))
        idx = torch.nonzero(changed).squeeze(-1)
        if idx.numel():
            enc, keys = self._part_keys(parts[idx], mask[idx])
            c.enc[idx], c.keys[idx] = enc, keys
            c.demo[idx], c.mask[idx] = parts[idx], mask[idx]
        return c.enc, c.keys

    def clear_demo_cache(self) -> None:
        """Forget the collection-time demo encodings (see :meth:`_cached_part_keys`)."""
        self._demo_cache = None

    @contextlib.contextmanager
    def demo_cache(self) -> Iterator[None]:
        """Within this context, :meth:`act` and :meth:`value` keep the encodings of the demo
        parts between calls and re-encode only the environments whose part changed: for a
        rollout, during which the parameters must not change. Leaving it forgets them."""
        outer = self._caching
        self._caching = True
        try:
            yield
        finally:
            self._caching = outer
            if not outer:
                self._demo_cache = None

    def _parts(self, demo: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`_unique_parts`, or with offsets (each step's part its own) every step's part
        as it is, in the same env-major order."""
        if not self.offsets:
            return self._unique_parts(demo, mask)
        t, b, m1, d = demo.shape
        mask_bt = mask.transpose(0, 1).reshape(b * t, m1)
        ids = torch.arange(b * t, device=demo.device)
        return demo.transpose(0, 1).reshape(b * t, m1, d), mask_bt, ids, mask_bt

    def _unique_parts(self, demo: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The K distinct parts (K, M, D) of a (T, B) batch with their masks (K, M), the part
        of each step (BT,) and each step's mask (BT, M), steps in env-major order (b, t)."""
        t, b, m1, d = demo.shape
        # Env-major order so that a part repeated on consecutive steps of one env is adjacent.
        mask_bt = mask.transpose(0, 1).reshape(b * t, m1)
        new = torch.ones(b, t, dtype=torch.bool, device=demo.device)
        if t > 1:
            same = (demo[1:] == demo[:-1]).all(-1).all(-1) & (mask[1:] == mask[:-1]).all(-1)
            new[:, 1:] = ~same.transpose(0, 1)
        new = new.reshape(-1)
        first = torch.nonzero(new).squeeze(-1)
        ids = torch.cumsum(new.long(), 0) - 1  # position -> its run of one part
        # Then across runs and envs (envs following the same demo, empty parts): sorting the
        # few run-distinct parts is cheap, sorting all T*B would not be.
        rows = torch.cat(
            [demo.transpose(0, 1).reshape(b * t, m1 * d)[first], mask_bt[first].float()], 1
        )
        rows, inverse = torch.unique(rows, dim=0, return_inverse=True)
        demo_u = rows[:, : m1 * d].reshape(-1, m1, d)
        return demo_u, rows[:, m1 * d :] > 0.5, inverse[ids], mask_bt

    def _readout(
        self, hs: Tensor, enc_u: Tensor, keys_u: Tensor, ids: Tensor, mask_bt: Tensor
    ) -> Tensor:
        """Bahdanau readout (T, B, E) of hidden states (T, B, H) over the encoded parts."""
        t, b = hs.shape[:2]
        query = self.att_query(hs.transpose(0, 1).reshape(b * t, -1))  # (BT, A)
        v = self.att_v.weight.view(-1)
        readout = additive_attention(query, keys_u, enc_u, v, ids, mask_bt)  # (BT, E)
        return readout.reshape(b, t, -1).transpose(0, 1)

    def _uses_cache(self, t: int) -> bool:
        # in demo_cache(); offsets change with the agent's every step, so they are not kept
        return t == 1 and self._caching and not torch.is_grad_enabled() and not self.offsets

    def _attend(self, hs: Tensor, demo: Tensor, mask: Tensor) -> Tensor:
        """Readout (T, B, E) of hidden states (T, B, H) over demo parts encoded on their own
        (collection steps, the ``fc`` demo encoder; :meth:`forward` otherwise encodes them in
        the same GRU unroll as the agent's steps)."""
        t, b, m1, _ = demo.shape
        if self._uses_cache(t):
            enc_u, keys_u = self._cached_part_keys(demo[0], mask[0])
            ids = torch.arange(b, device=demo.device)
            mask_bt = mask[0]
        else:
            demo_u, mask_u, ids, mask_bt = self._parts(demo, mask)
            enc_u, keys_u = self._part_keys(demo_u, mask_u)  # (K, M, E/A)
        return self._readout(hs, enc_u, keys_u, ids, mask_bt)

    def _unroll_with_parts(
        self, x: Tensor, reset: Tensor, h0: Tensor, demo: Tensor, mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Hidden states (T, B, H) and readouts (T, B, E): the agent's steps and the distinct
        demo parts (each from a zero state) in one packed GRU unroll."""
        demo_u, mask_u, ids, mask_bt = self._parts(demo, mask)
        d = self._demo_features(demo_u)  # (K, M, E)
        hs, enc = self._unroll_many([(x, h0, reset), self._part_sequences(d)])
        enc_u = enc.transpose(0, 1).contiguous()  # (K, M, E)
        return hs, self._readout(hs, enc_u, self.att_key(enc_u), ids, mask_bt)

    def forward(
        self,
        obs: Tensor | np.ndarray | None,
        emb: Tensor | np.ndarray,
        demo: Tensor | np.ndarray | None,
        demo_mask: Tensor | np.ndarray | None,
        reset: Tensor | np.ndarray,
        h0: Tensor | np.ndarray,
    ) -> PolicyOutput:
        """Distribution and values over a (T, B) sequence; see the class docstring.

        Shapes: obs (T, B, *obs_shape) or None, emb (T, B, D), demo (T, B, m+1, D),
        demo_mask (T, B, m+1) bool (both None when ``use_demo`` is False), reset (T, B) bool
        (zero h before step t), h0 (B, H).
        """
        obs, emb, demo, demo_mask, reset, h0 = self._inputs(obs, emb, demo, demo_mask, reset, h0)
        t, b = emb.shape[:2]
        x = F.relu(self.embed(emb))
        if self.offsets:  # each demo state relative to the agent's own, padding kept at zero
            scale = self.config.demo_offset_scale
            demo = (demo - emb[:, :, None, :]) * (demo_mask[..., None] * scale)
        if self.use_demo and self.config.demo_encoder == "gru" and not self._uses_cache(t):
            hs, readout = self._unroll_with_parts(x, reset, h0, demo, demo_mask)
            feats = [readout, hs]
        else:
            hs = self._unroll(x, reset, h0)
            feats = [hs]
            if self.use_demo:
                feats.insert(0, self._attend(hs, demo, demo_mask))
        if obs is not None:
            flat = obs.reshape(t * b, *self.obs_shape)
            feats.append(self.encoder(flat).reshape(t, b, -1))
        features = torch.cat(feats, dim=-1)
        return PolicyOutput(self.pi_head(features), self.v_head(features).squeeze(-1), hs[-1])

    def evaluate_actions(
        self,
        obs: Tensor | np.ndarray | None,
        emb: Tensor | np.ndarray,
        demo: Tensor | np.ndarray | None,
        demo_mask: Tensor | np.ndarray | None,
        reset: Tensor | np.ndarray,
        h0: Tensor | np.ndarray,
        actions: Tensor | np.ndarray,
    ) -> EvalOutput:
        """log pi(a_t | ...), entropy and V over a sequence; actions (T, B) or (T, B, A)."""
        out = self.forward(obs, emb, demo, demo_mask, reset, h0)
        actions = torch.as_tensor(actions, device=self.device)
        return EvalOutput(out.dist.log_prob(actions), out.dist.entropy(), out.value, out.h)

    @staticmethod
    def _step(x: Tensor | np.ndarray | None) -> Tensor | np.ndarray | None:
        return None if x is None else x[None]

    @torch.no_grad()
    def act(
        self,
        obs: Tensor | np.ndarray | None,
        emb: Tensor | np.ndarray,
        demo: Tensor | np.ndarray | None,
        demo_mask: Tensor | np.ndarray | None,
        reset: Tensor | np.ndarray,
        h: Tensor | np.ndarray,
        generator: torch.Generator | None = None,
        deterministic: bool = False,
    ) -> ActOutput:
        """One step for B environments: obs (B, ...), emb (B, D), demo (B, m+1, D),
        demo_mask (B, m+1), reset (B,) (zero h first), h (B, H). Samples with ``generator``
        (or takes the mode when ``deterministic``)."""
        s = self._step
        out = self.forward(s(obs), s(emb), s(demo), s(demo_mask), s(reset), h)
        action = out.dist.mode() if deterministic else out.dist.sample(generator)
        return ActOutput(action[0], out.dist.log_prob(action)[0], out.value[0], out.h)

    @torch.no_grad()
    def value(
        self,
        obs: Tensor | np.ndarray | None,
        emb: Tensor | np.ndarray,
        demo: Tensor | np.ndarray | None,
        demo_mask: Tensor | np.ndarray | None,
        reset: Tensor | np.ndarray,
        h: Tensor | np.ndarray,
    ) -> Tensor:
        """V for one step of B environments (same inputs as :meth:`act`), (B,)."""
        s = self._step
        return self.forward(s(obs), s(emb), s(demo), s(demo_mask), s(reset), h).value[0]
