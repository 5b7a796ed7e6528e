"""The two networks of the hierarchical agent (Appendix C.9): small CNNs over the map image.

:class:`SubgoalNet` (high level) proposes a sub-goal in the window of cells around the agent
by value propagation over the map toward the long-term goal; :class:`ReachNet` (low level)
acts toward the sub-goal from the window around the agent. Both read the RGB observation as
one pixel per cell (each ``rgb_scale`` square sampled at its top-left pixel) and are
feed-forward (``hidden_size`` 0): the map shows everything the levels need. Both keep the
:class:`Level` protocol, whose inputs follow :class:`hdtsil.learn.ppo.RolloutBatch`, so the
shared PPO learns either. Design: docs/hierarchy.md, "Networks".
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hdtsil.nets.heads import CategoricalDist
from hdtsil.nets.policy import ActOutput, EvalOutput

_MASKED = -1e9
_FAR = -1e4  # u outside the map: below any reachable value, far above float32 overflow

COND_DIM = 5
"""Width of the condition: agent row, col, target row, col, has-target flag."""


def map_cells(obs: Tensor, height: int, width: int) -> Tensor:
    """(B, 3, H, W) float in [0, 1] from (B, H*s, W*s, 3) uint8 RGB frames."""
    s = obs.shape[1] // height
    if obs.shape[1] != height * s or obs.shape[2] != width * s:
        raise ValueError(
            f"map frames of shape {tuple(obs.shape[1:])} are not a {height}x{width} map"
        )
    x = obs[:, ::s, ::s, :] if s > 1 else obs
    return x.permute(0, 3, 1, 2).float() / 255.0


def _plane(rows: Tensor, cols: Tensor, on: Tensor, height: int, width: int) -> Tensor:
    """(B, 1, H, W) one-hot image of cells (rows, cols) where ``on``."""
    b = rows.shape[0]
    img = torch.zeros(b, height * width, device=rows.device)
    idx = (rows.clamp(0, height - 1) * width + cols.clamp(0, width - 1)).long()
    img.scatter_(1, idx[:, None], on.float()[:, None])
    return img.view(b, 1, height, width)


@runtime_checkable
class Level(Protocol):
    """A level of the hierarchy (:class:`SubgoalNet`, :class:`ReachNet`) as the two-level
    controller, the learner and the agent call it. ``cond`` is (..., 5) ``[agent cell, target
    cell, has target]``, ``mask`` (..., W2) the valid window cells or None.

    In the PPO calls the inputs follow :class:`hdtsil.learn.ppo.RolloutBatch`: ``obs`` (T, B,
    H*s, W*s, 3) uint8; the condition in the batch's condition slot (``demo``), (T, B, 5)
    float (target: the long-term goal for the high level, the sub-goal for the low level);
    the high level's valid window cells in the ``demo_mask`` slot, (T, B, W2) bool. ``emb``,
    ``reset`` and ``h0`` are accepted and unused."""

    hidden_size: int
    """0: a level is feed-forward."""
    obs_shape: tuple[int, ...]
    """One observation: the (H*s, W*s, 3) map image."""

    @property
    def device(self) -> torch.device: ...

    def act(
        self,
        obs: Tensor | np.ndarray,
        cond: Tensor | np.ndarray,
        mask: Tensor | np.ndarray | None = None,
        generator: torch.Generator | None = None,
        deterministic: bool = False,
    ) -> ActOutput:
        """One action per world, with its log-probability and V (no gradients)."""
        ...

    def value(
        self, obs: Tensor | np.ndarray, cond: Tensor | np.ndarray, mask: Tensor | np.ndarray | None
    ) -> Tensor:
        """V per world (no gradients)."""
        ...

    def dist_value(
        self, obs: Tensor | np.ndarray, cond: Tensor | np.ndarray, mask: Tensor | np.ndarray | None
    ) -> tuple[CategoricalDist, Tensor]:
        """Action distribution and V over any leading shape (the supervised objective)."""
        ...

    def evaluate_actions(
        self,
        obs: Tensor,
        emb: Tensor,
        demo: Tensor,
        demo_mask: Tensor | None,
        reset: Tensor,
        h0: Tensor,
        actions: Tensor,
    ) -> EvalOutput:
        """PPO's call over a (T, B) batch (the condition in the ``demo`` slot)."""
        ...

    def demo_cache(self) -> contextlib.AbstractContextManager[None]:
        """Around a rollout: per-map results may be remembered while the weights stay."""
        ...

    def parameters(self) -> Iterator[nn.Parameter]: ...
    def state_dict(self) -> Mapping[str, Any]: ...
    def load_state_dict(self, state_dict: Mapping[str, Any]) -> Any: ...


class _Level(nn.Module):
    """What the shared PPO and SL code need of a feed-forward level network (:class:`Level`)."""

    hidden_size = 0
    obs_shape: tuple[int, ...]

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def initial_state(self, batch: int) -> Tensor:
        return torch.zeros(batch, 0, device=self.device)

    @contextlib.contextmanager
    def demo_cache(self) -> Iterator[None]:
        yield

    def clear_demo_cache(self) -> None:
        pass

    def logits_value(
        self, obs: Tensor, cond: Tensor, mask: Tensor | None
    ) -> tuple[Tensor, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _flat(
        self, obs: Tensor | np.ndarray, cond: Tensor | np.ndarray, mask: Tensor | np.ndarray | None
    ) -> tuple[tuple[int, ...], Tensor, Tensor]:
        dev = self.device
        obs_t = torch.as_tensor(obs, device=dev)
        cond_t = torch.as_tensor(cond, dtype=torch.float32, device=dev)
        lead = tuple(cond_t.shape[:-1])
        if cond_t.shape[-1] != COND_DIM or tuple(obs_t.shape[: len(lead)]) != lead:
            raise ValueError(
                f"{type(self).__name__}: obs {tuple(obs_t.shape)} and condition "
                f"{tuple(cond_t.shape)} must share leading dims, condition width {COND_DIM}"
            )
        logits, value = self.logits_value(
            obs_t.reshape(-1, *obs_t.shape[len(lead) :]),
            cond_t.reshape(-1, COND_DIM),
            None
            if mask is None
            else torch.as_tensor(mask, device=dev).reshape(math.prod(lead), -1),
        )
        return lead, logits, value

    def dist_value(
        self, obs: Tensor | np.ndarray, cond: Tensor | np.ndarray, mask: Tensor | np.ndarray | None
    ) -> tuple[CategoricalDist, Tensor]:
        """Action distribution and value over any leading shape."""
        lead, logits, value = self._flat(obs, cond, mask)
        return CategoricalDist(logits.reshape(*lead, -1)), value.reshape(lead)

    def evaluate_actions(
        self,
        obs: Tensor,
        emb: Tensor,
        demo: Tensor,
        demo_mask: Tensor | None,
        reset: Tensor,
        h0: Tensor,
        actions: Tensor,
    ) -> EvalOutput:
        """log pi(a), entropy and V over (T, B) (the :class:`hdtsil.learn.ppo.SequencePolicy`
        call)."""
        dist, value = self.dist_value(obs, demo, demo_mask)
        actions = torch.as_tensor(actions, device=self.device)
        return EvalOutput(dist.log_prob(actions), dist.entropy(), value, h0)

    @torch.no_grad()
    def act(
        self,
        obs: Tensor | np.ndarray,
        cond: Tensor | np.ndarray,
        mask: Tensor | np.ndarray | None = None,
        generator: torch.Generator | None = None,
        deterministic: bool = False,
    ) -> ActOutput:
        """One decision for B worlds: obs (B, ...), cond (B, 5), mask (B, W2) or None."""
        dist, value = self.dist_value(obs, cond, mask)
        action = dist.mode() if deterministic else dist.sample(generator)
        b = value.shape[0]
        return ActOutput(action, dist.log_prob(action), value, torch.zeros(b, 0))

    @torch.no_grad()
    def value(
        self, obs: Tensor | np.ndarray, cond: Tensor | np.ndarray, mask: Tensor | np.ndarray | None
    ) -> Tensor:
        """V for B worlds, (B,)."""
        return self.dist_value(obs, cond, mask)[1]


def _candidates(u: Tensor, log_p: Tensor) -> Tensor:
    """(5, B, H, W): u itself, then u + log p of the up, down, left and right neighbour."""
    w = F.pad(u + log_p, (1, 1, 1, 1), value=_FAR)
    return torch.stack([u, w[:, :-2, 1:-1], w[:, 2:, 1:-1], w[:, 1:-1, :-2], w[:, 1:-1, 2:]])


class _Propagate(torch.autograd.Function):
    """Max-plus value propagation with a hand-written backward pass.

    The forward takes the maximum of the five candidates as a tournament of pairwise maxima
    (up/down, left/right, then the two winners, then the cell itself) and keeps the four
    comparisons of every round as bool maps; the backward routes each cell's gradient down the
    same tournament to the one winner (the cell itself, or a neighbour's u and its step cost;
    ties go to the first of a pair, the cell itself first of all). About ten times faster than
    autograd through ``torch.maximum``, whose backward handles ties per op.
    """

    @staticmethod
    def forward(ctx, u0: Tensor, log_p: Tensor, iterations: int) -> Tensor:  # type: ignore[override]
        # (H, W, B) layout: the neighbour shifts are then long contiguous runs of the batch
        u = u0.permute(1, 2, 0).contiguous()
        lp = log_p.permute(1, 2, 0).contiguous()
        saved = []
        for _ in range(iterations):
            w = F.pad(u + lp, (0, 0, 1, 1, 1, 1), value=_FAR)
            up, down, left, right = w[:-2, 1:-1], w[2:, 1:-1], w[1:-1, :-2], w[1:-1, 2:]
            a_ud = up >= down
            a_lr = left >= right
            m_ud = torch.maximum(up, down)
            m_lr = torch.maximum(left, right)
            a_m = m_ud >= m_lr
            m = torch.maximum(m_ud, m_lr)
            a_self = u >= m
            if bool(a_self.all()):
                # a fixed point: every later round keeps u and routes every gradient to the
                # cell itself, so stopping here changes neither the result nor the backward
                break
            u = torch.maximum(u, m)
            saved.append(torch.stack([a_self, a_m, a_ud, a_lr]))
        ctx.save_for_backward(torch.stack(saved) if saved else u0.new_zeros(0, dtype=torch.bool))
        return u.permute(2, 0, 1).contiguous()

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, Tensor, None]:  # type: ignore[override]
        (saved,) = ctx.saved_tensors
        g = grad.permute(1, 2, 0).contiguous()
        g_log_p = torch.zeros_like(g)
        h, w, b = g.shape
        gw = g.new_zeros(h + 2, w + 2, b)
        inner = gw[1:-1, 1:-1]
        for k in range(saved.shape[0] - 1, -1, -1):
            # float masks: a product is several times cheaper than torch.where here
            a_self, a_m, a_ud, a_lr = saved[k].to(g.dtype)
            g_self = g * a_self
            g_n = g - g_self
            g_ud = g_n * a_m
            g_lr = g_n - g_ud
            g_up = g_ud * a_ud
            g_left = g_lr * a_lr
            gw.zero_()
            gw[:-2, 1:-1] += g_up
            gw[2:, 1:-1] += g_ud - g_up
            gw[1:-1, :-2] += g_left
            gw[1:-1, 2:] += g_lr - g_left
            g_log_p += inner
            g = g_self + inner
        return g.permute(2, 0, 1), g_log_p.permute(2, 0, 1), None


def _forward_numpy(
    u0: Tensor, log_p: Tensor, iterations: int, keep: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """The forward of :class:`_Propagate` in numpy: the propagated u in (H, W, B) layout and,
    with ``keep``, the four comparisons of every round, (rounds, 4, H, W, B) bool.

    The same float additions and maxima as the torch ops, so the same bits. On these small
    maps numpy's cost per operation is a fraction of torch's, and every operation writes into
    a buffer allocated once (torch allocates each result and stacks the comparisons)."""
    b, h, w = u0.shape
    u = u0.detach().permute(1, 2, 0).numpy().copy()
    lp = log_p.detach().permute(1, 2, 0).numpy()
    s = np.full((h + 2, w + 2, b), _FAR, dtype=u.dtype)  # u + log p, unreachable outside
    inner = s[1:-1, 1:-1]
    up, down, left, right = s[:-2, 1:-1], s[2:, 1:-1], s[1:-1, :-2], s[1:-1, 2:]
    m_ud = np.empty_like(u)
    if not keep:  # values only: the maxima, no comparisons kept
        at_fixed = np.empty((h, w, b), dtype=bool)
        for k in range(iterations):
            np.add(u, lp, out=inner)
            np.maximum(up, down, out=m_ud)
            np.maximum(m_ud, left, out=m_ud)
            np.maximum(m_ud, right, out=m_ud)
            # rounds past the fixed point leave u as it is: enough to test now and then
            if k % 4 == 3:
                np.greater_equal(u, m_ud, out=at_fixed)
                if at_fixed.all():
                    break
            np.maximum(u, m_ud, out=u)
        return u, None
    m_lr = np.empty_like(u)
    saved = np.empty((iterations, 4, h, w, b), dtype=bool)
    rounds = 0
    for k in range(iterations):
        np.add(u, lp, out=inner)
        a = saved[k]  # [a_self, a_m, a_ud, a_lr] as in _Propagate
        np.greater_equal(up, down, out=a[2])
        np.greater_equal(left, right, out=a[3])
        np.maximum(up, down, out=m_ud)
        np.maximum(left, right, out=m_lr)
        np.greater_equal(m_ud, m_lr, out=a[1])
        np.maximum(m_ud, m_lr, out=m_ud)
        np.greater_equal(u, m_ud, out=a[0])
        if a[0].all():  # the fixed point (see _Propagate.forward)
            break
        np.maximum(u, m_ud, out=u)
        rounds = k + 1
    return u, saved[:rounds]


def _backward_numpy(saved: np.ndarray, grad: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The backward of :class:`_Propagate` in numpy from the kept comparisons: the gradients
    of u0 and log p in (H, W, B) layout, the same float operations in the same order."""
    g = grad.detach().permute(1, 2, 0).numpy().copy()
    h, w, b = g.shape
    g_log_p = np.zeros_like(g)
    # each direction's share in its own zero-bordered map, shifted onto the cell it came from
    pads = np.zeros((4, h + 2, w + 2, b), dtype=g.dtype)
    g_up, g_down, g_left, g_right = (p[1:-1, 1:-1] for p in pads)
    from_up, from_down = pads[0, 2:, 1:-1], pads[1, :-2, 1:-1]
    from_left, from_right = pads[2, 1:-1, 2:], pads[3, 1:-1, :-2]
    g_self, g_n, g_ud, g_lr, inner = (np.empty_like(g) for _ in range(5))
    for k in range(saved.shape[0] - 1, -1, -1):
        a_self, a_m, a_ud, a_lr = saved[k]
        np.multiply(g, a_self, out=g_self)
        np.subtract(g, g_self, out=g_n)
        np.multiply(g_n, a_m, out=g_ud)
        np.subtract(g_n, g_ud, out=g_lr)
        np.multiply(g_ud, a_ud, out=g_up)
        np.subtract(g_ud, g_up, out=g_down)
        np.multiply(g_lr, a_lr, out=g_left)
        np.subtract(g_lr, g_left, out=g_right)
        np.add(from_up, from_down, out=inner)  # the order of _Propagate's sums: 0 + up +
        np.add(inner, from_left, out=inner)  # down + left + right
        np.add(inner, from_right, out=inner)
        np.add(g_log_p, inner, out=g_log_p)
        np.add(g_self, inner, out=g)
    return g, g_log_p


def _to_torch(x: np.ndarray) -> Tensor:
    """(B, H, W) tensor from an (H, W, B) array."""
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


class _PropagateNumpy(torch.autograd.Function):
    """:class:`_Propagate` computed in numpy on the CPU: the same values and gradients bit
    for bit (tested), forward and backward about three times faster on the agent's maps."""

    @staticmethod
    def forward(ctx, u0: Tensor, log_p: Tensor, iterations: int) -> Tensor:  # type: ignore[override]
        u, saved = _forward_numpy(u0, log_p, iterations, keep=True)
        ctx.saved_rounds = saved
        return _to_torch(u)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, Tensor, None]:  # type: ignore[override]
        g, g_log_p = _backward_numpy(ctx.saved_rounds, grad.contiguous())
        return _to_torch(g), _to_torch(g_log_p), None


def propagate(u0: Tensor, log_p: Tensor, iterations: int) -> Tensor:
    """``iterations`` rounds of ``u <- max(u, max over 4 neighbours of (u + log p))`` on
    (B, H, W) maps (outside the map counts as unreachable). On the CPU in numpy (with the
    backward of :class:`_Propagate` when a gradient is needed), elsewhere in torch."""
    iterations = int(iterations)
    numpy_ok = u0.device.type == "cpu" and log_p.device == u0.device and u0.dtype == log_p.dtype
    needs_grad = torch.is_grad_enabled() and (u0.requires_grad or log_p.requires_grad)
    if numpy_ok and not needs_grad:
        return _to_torch(_forward_numpy(u0, log_p, iterations, keep=False)[0])
    if numpy_ok:
        return _PropagateNumpy.apply(u0, log_p, iterations)
    return _Propagate.apply(u0, log_p, iterations)


def propagate_reference(u0: Tensor, log_p: Tensor, iterations: int) -> Tensor:
    """The same through autograd of plain ops (the tests' reference)."""
    u = u0
    for _ in range(int(iterations)):
        u = _candidates(u, log_p).amax(dim=0)
    return u


def unique_rows(x: Tensor) -> tuple[Tensor, Tensor]:
    """The distinct rows of a (B, D) tensor and, per row, the index of its distinct row.

    Rows are kept in order of first appearance. On the CPU the rows' bytes are hashed (about
    ten times faster than the sort of ``torch.unique(dim=0)`` for a few hundred map-sized
    rows); elsewhere ``torch.unique`` does it. Rows are compared bit for bit.
    """
    if x.device.type != "cpu":
        return torch.unique(x, dim=0, return_inverse=True)
    first: dict[bytes, int] = {}
    keep: list[int] = []
    inverse: list[int] = []
    for i, row in enumerate(x.detach().contiguous().numpy()):
        j = first.setdefault(row.tobytes(), len(keep))
        if j == len(keep):
            keep.append(i)
        inverse.append(j)
    inv = torch.as_tensor(inverse, dtype=torch.long)
    if len(keep) == len(inverse):
        return x, inv
    return x[torch.as_tensor(keep, dtype=torch.long)], inv


def _init(module: nn.Module, gen: torch.Generator) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear | nn.Conv2d):
            nn.init.orthogonal_(m.weight, math.sqrt(2.0), generator=gen)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class SubgoalNet(_Level):
    """High level: value propagation over the map toward the goal.

    Sees the map and the long-term goal as a gray image marking its cell, and proposes a
    sub-goal in the window of cells around the agent (:mod:`hdtsil.collect.subgoals`):

    1. two 1x1 convolutions over [map, goal image] give per-cell features f (what a cell is:
       wall, floor, rock, apple, gold, the goal);
    2. from f, a per-cell reward map ``u0 = log sigmoid(r(f) + w_g [goal cell])`` (w_g a
       learned scalar: the goal's cell starts at a logit of about +5, every other cell at
       ``reward_floor``, -40, below the cost of any path the time limit allows) and step cost
       ``log p = -softplus(k(f))`` (1x1 convolutions too);
    3. K rounds of value propagation in log space (a value-propagation network, max-plus
       form): ``u <- max(u, max over the 4 neighbours of (u + log p))``, so u(s) is the best
       of ``u0(s') - (cost of the cells entered on the way)`` over cells s' within K steps;
    4. the logit of window cell s is ``a * u(s) + l(f)(s)`` (a > 0 learned, l a 1x1
       convolution), invalid cells masked; the value head reads u and f around the agent.

    Propagation is what makes the proposal generalise to unseen mazes: the same local rule
    plans on any map, and what is learned is which cells are rewarding (the goal) and costly
    (rock, walls).
    """

    def __init__(
        self,
        height: int,
        width: int,
        radius: int,
        iterations: int = 45,
        channels: int = 16,
        obs_shape: tuple[int, ...] | None = None,
        seed: int = 0,
        reward_floor: float = -40.0,
    ) -> None:
        super().__init__()
        self.height, self.width, self.radius = int(height), int(width), int(radius)
        self.side = 2 * self.radius + 1
        self.iterations = int(iterations)
        self.obs_shape = tuple(obs_shape) if obs_shape is not None else (height, width, 3)
        ch = int(channels)
        self.conv1 = nn.Linear(4, ch)  # 1x1 convolutions, as Linear over channels-last maps
        self.conv2 = nn.Linear(ch, ch)
        self.reward = nn.Linear(ch, 1)
        self.cost = nn.Linear(ch, 1)
        self.local = nn.Linear(ch, 1)
        self.log_scale = nn.Parameter(torch.tensor(math.log(2.0)))
        # The goal's cell enters the reward map through its own weight, initially large: the
        # goal is rewarding from the start, so its value propagates and the gradients of the
        # first updates reach the costs along the paths to it (a learned reward map alone
        # starts flat, and a flat map propagates nothing).
        self.goal_weight = nn.Parameter(torch.tensor(5.0 - float(reward_floor)))
        self.v_head = nn.Sequential(nn.Linear(ch + 4, 64), nn.ReLU(), nn.Linear(64, 1))
        gen = torch.Generator().manual_seed(int(seed))
        _init(self, gen)
        for head, gain in ((self.reward, 0.1), (self.cost, 0.1), (self.local, 0.01)):
            nn.init.orthogonal_(head.weight, gain, generator=gen)
        # Every other cell starts unrewarding, at the floor: u = max(u0, propagated) hides a
        # propagated value below u0, so the floor must lie below the cost of any path the
        # time limit allows, or a goal far along costly cells (rock) is invisible from the
        # start and the proposals there are noise (``HierConfig.reward_floor``).
        nn.init.constant_(self.reward.bias, float(reward_floor))
        nn.init.constant_(self.cost.bias, -1.0)  # log p about -0.3 per cell entered
        nn.init.orthogonal_(self.v_head[-1].weight, 1.0, generator=gen)
        self._cache: dict[bytes, Tensor] = {}
        self._cache_version = -1
        self._caching = False
        c = self.radius
        dr, dc = np.divmod(np.arange(self.side * self.side), self.side)
        self.register_buffer("_dr", torch.as_tensor(dr - c), persistent=False)
        self.register_buffer("_dc", torch.as_tensor(dc - c), persistent=False)

    def propagate(self, u: Tensor, log_p: Tensor) -> Tensor:
        """K rounds of ``u <- max(u, max_nbr(u + log p))`` over (B, H, W)."""
        return propagate(u, log_p, self.iterations)

    def _weights_version(self) -> int:
        return sum(p._version for p in self.parameters())

    @contextlib.contextmanager
    def demo_cache(self) -> Iterator[None]:
        """Within this context (a rollout, when the weights do not change) the per-map
        results without gradients (:meth:`_per_map`) are remembered per planning map and goal;
        emptied on entry and exit.
        """
        self._cache = {}
        self._caching = True
        try:
            yield
        finally:
            self._caching = False
            self._cache = {}

    def _per_map(self, maps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """For (M, H*W*4) distinct planning maps: the propagated values u (M, H, W), the
        local logit term (M, H, W) and the mean cell features (M, ch)."""
        h, w = self.height, self.width
        x = maps.view(-1, h, w, 4)
        f = F.relu(self.conv2(F.relu(self.conv1(x))))
        u0 = F.logsigmoid(self.reward(f).squeeze(-1) + self.goal_weight * x[..., 3])
        log_p = (-F.softplus(self.cost(f))).squeeze(-1).clamp(min=-20.0)
        return self.propagate(u0, log_p), self.local(f).squeeze(-1), f.mean(dim=(1, 2))

    def _cached_per_map(self, maps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`_per_map` without gradients, remembering the result per planning map.

        While acting, a world shows the same planning map (the agent left out) and goal at
        every decision of an episode until an apple is eaten, so most decisions find their
        values here. Only inside :meth:`demo_cache`; emptied as well if a parameter's version
        changes (not every optimiser bumps it: the fused Adam does not) and kept bounded."""
        version = self._weights_version()
        if version != self._cache_version or len(self._cache) > 4096:
            self._cache = {}
            self._cache_version = version
        keys = [m.tobytes() for m in maps.cpu().numpy()]
        todo = [i for i, k in enumerate(keys) if k not in self._cache]
        if todo:
            fresh = self._per_map(maps[torch.as_tensor(todo, device=maps.device)])
            for j, i in enumerate(todo):
                self._cache[keys[i]] = tuple(t[j] for t in fresh)
        got = [self._cache[k] for k in keys]
        return tuple(torch.stack(parts) for parts in zip(*got, strict=True))  # type: ignore[return-value]

    def _window(self, x: Tensor, rows: Tensor, cols: Tensor, fill: float) -> Tensor:
        """(B, W2) values of the (B, H, W) map ``x`` in the window around (rows, cols)."""
        c, h, w = self.radius, self.height, self.width
        padded = F.pad(x, (c, c, c, c), value=fill)
        r = rows.long()[:, None] + self._dr[None] + c
        q = cols.long()[:, None] + self._dc[None] + c
        b = torch.arange(x.shape[0], device=x.device)[:, None]
        return padded[b, r.clamp(0, h + 2 * c - 1), q.clamp(0, w + 2 * c - 1)]

    def logits_value(self, obs: Tensor, cond: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
        h, w = self.height, self.width
        b = obs.shape[0]
        rows = torch.arange(b, device=obs.device)
        x = map_cells(obs, h, w).permute(0, 2, 3, 1)  # (B, H, W, 3)
        ar, ac = cond[:, 0].long().clamp(0, h - 1), cond[:, 1].long().clamp(0, w - 1)
        # The planning map leaves the agent out (its cell reads as floor): the map then stays
        # the same over an episode until an apple is eaten, and worlds showing the same map
        # and goal share one propagation.
        x = x.clone()
        x[rows, ar, ac] = 1.0
        has = cond[:, 4] > 0.5
        goal = _plane(cond[:, 2].long(), cond[:, 3].long(), has, h, w).permute(0, 2, 3, 1)
        maps = torch.cat([x, goal], dim=-1)
        uniq, inverse = unique_rows(maps.reshape(b, -1))
        if torch.is_grad_enabled() or not self._caching:
            u_u, l_u, m_u = self._per_map(uniq)
        else:
            u_u, l_u, m_u = self._cached_per_map(uniq)
        # per-map quantities are computed once per distinct map, then spread to the batch
        u = u_u[inverse]
        win_u = self._window(u, ar, ac, _FAR)
        win_l = self._window(l_u[inverse], ar, ac, 0.0)
        logits = self.log_scale.exp() * win_u + win_l
        if mask is not None:
            logits = logits.masked_fill(~mask.bool(), _MASKED)
            best = torch.where(mask.bool(), win_u, torch.full_like(win_u, _FAR)).amax(dim=1)
        else:
            best = win_u.amax(dim=1)
        here = u[rows, ar, ac]
        feats = torch.cat(
            [m_u[inverse], here[:, None], best[:, None], (best - here)[:, None],
             has.float()[:, None]],
            dim=1,
        )  # fmt: skip
        return logits, self.v_head(feats).squeeze(-1)


class CnnSubgoalNet(_Level):
    """High level as the paper draws it (Fig. 13a): a CNN over the map, the agent's cell and
    the long-term goal as images, fully-connected heads to the window's logits and V.

    The input is five planes of the map read as one pixel per cell: its RGB, a one-hot image
    of the agent's cell and the gray image of the goal's cell (zero without a goal). Three
    3x3 convolutions (32, 64, 64 channels, the last with stride 2), a 256-unit layer, then the
    ``(2c+1)^2`` window logits (invalid cells masked) and V. It has no planning step: what
    :class:`SubgoalNet`'s value propagation adds is measured by training this one in its place
    (``hier.high_net = "cnn"``; docs/hierarchy.md, "Networks")."""

    def __init__(
        self,
        height: int,
        width: int,
        radius: int,
        obs_shape: tuple[int, ...] | None = None,
        seed: int = 0,
        units: int = 256,
    ) -> None:
        super().__init__()
        self.height, self.width, self.radius = int(height), int(width), int(radius)
        self.side = 2 * self.radius + 1
        self.obs_shape = tuple(obs_shape) if obs_shape is not None else (height, width, 3)
        self.body = nn.Sequential(
            nn.Conv2d(5, 32, 3, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, padding=1), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Flatten(),
        )  # fmt: skip
        flat = 64 * ((self.height + 1) // 2) * ((self.width + 1) // 2)
        self.fc = nn.Sequential(nn.Linear(flat, int(units)), nn.ReLU())
        self.pi = nn.Linear(int(units), self.side * self.side)
        self.v = nn.Linear(int(units), 1)
        gen = torch.Generator().manual_seed(int(seed))
        _init(self, gen)
        nn.init.orthogonal_(self.pi.weight, 0.01, generator=gen)
        nn.init.orthogonal_(self.v.weight, 1.0, generator=gen)

    def logits_value(self, obs: Tensor, cond: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
        h, w = self.height, self.width
        x = map_cells(obs, h, w)
        b = x.shape[0]
        ones = torch.ones(b, dtype=torch.bool, device=x.device)
        agent = _plane(cond[:, 0].long(), cond[:, 1].long(), ones, h, w)
        goal = _plane(cond[:, 2].long(), cond[:, 3].long(), cond[:, 4] > 0.5, h, w)
        z = self.fc(self.body(torch.cat([x, agent, goal], dim=1)))
        logits = self.pi(z)
        if mask is not None:
            logits = logits.masked_fill(~mask.bool(), _MASKED)
        return logits, self.v(z).squeeze(-1)


class ReachNet(_Level):
    """Low level: the map and the sub-goal in the window around the agent, two FC layers.

    The map and the sub-goal image are cropped to the ``(2c+1) x (2c+1)`` window around the
    agent (walls beyond the border); sub-goals are at most c steps away, so the window holds
    everything needed to reach one, the same way on every map."""

    def __init__(
        self,
        height: int,
        width: int,
        radius: int,
        num_actions: int,
        units: int = 128,
        obs_shape: tuple[int, ...] | None = None,
        seed: int = 0,
        *,
        border_rgb: Sequence[int],
    ) -> None:
        """``border_rgb``: the colour of a wall on the map, shown where the window around the
        agent leaves it (the task's ``map_colors["wall"]``)."""
        super().__init__()
        self.height, self.width, self.radius = int(height), int(width), int(radius)
        self.side = s = 2 * self.radius + 1
        self.obs_shape = tuple(obs_shape) if obs_shape is not None else (height, width, 3)
        self.body = nn.Sequential(
            nn.Linear(4 * s * s, units), nn.ReLU(), nn.Linear(units, units), nn.ReLU()
        )
        self.pi = nn.Linear(units, int(num_actions))
        self.v = nn.Linear(units, 1)
        gen = torch.Generator().manual_seed(int(seed))
        _init(self, gen)
        nn.init.orthogonal_(self.pi.weight, 0.01, generator=gen)
        nn.init.orthogonal_(self.v.weight, 1.0, generator=gen)
        r = torch.arange(s) - self.radius
        self.register_buffer("_off", r, persistent=False)
        self.register_buffer(
            "_wall",
            torch.tensor([float(c) / 255 for c in border_rgb], dtype=torch.float32)[:, None, None],
            persistent=False,
        )

    def crop(self, x: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
        """(B, C, s, s) window of (B, C, H, W) maps around (rows, cols); walls beyond."""
        c, h, w = self.radius, self.height, self.width
        b = x.shape[0]
        padded = self._wall.expand(x.shape[1], h + 2 * c, w + 2 * c).repeat(b, 1, 1, 1)
        padded[:, :, c : c + h, c : c + w] = x
        r = (rows.long()[:, None] + self._off[None] + c)[:, :, None]  # (B, s, 1)
        q = (cols.long()[:, None] + self._off[None] + c)[:, None, :]  # (B, 1, s)
        bi = torch.arange(b, device=x.device)[:, None, None]
        return padded.permute(0, 2, 3, 1)[bi, r, q].permute(0, 3, 1, 2)

    def logits_value(self, obs: Tensor, cond: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
        x = map_cells(obs, self.height, self.width)
        ar, ac = cond[:, 0].long(), cond[:, 1].long()
        win = self.crop(x, ar, ac)
        s, c = self.side, self.radius
        dr = (cond[:, 2].long() - ar).clamp(-c, c) + c
        dc = (cond[:, 3].long() - ac).clamp(-c, c) + c
        target = torch.zeros(x.shape[0], s * s, device=x.device)
        target.scatter_(1, (dr * s + dc)[:, None], (cond[:, 4] > 0.5).float()[:, None])
        z = self.body(torch.cat([win.flatten(1), target], dim=1))
        return self.pi(z), self.v(z).squeeze(-1)


class GoalNet(nn.Module):
    """The long-term goal's scorer: every cell of an episode's first frame gets the return an
    episode that ends on that cell is expected to have.

    Three convolutions over the map read as one pixel per cell (3x3, 3x3, then 1x1 to one
    score per cell), so a score depends on what a cell and its neighbours show, the same way
    on every map: what is learned is which cells end good episodes, from the agent's own
    episodes (:class:`hdtsil.learn.goal.GoalLearner`). The hierarchy's long-term goal on a
    structure it has no buffer entry for is the best-scored reachable cell
    (:class:`hdtsil.collect.hierarchy.OwnGoal`); docs/hierarchy.md, "The own goal"."""

    def __init__(self, height: int, width: int, channels: int = 16, seed: int = 0) -> None:
        super().__init__()
        self.height, self.width = int(height), int(width)
        ch = int(channels)
        self.body = nn.Sequential(
            nn.Conv2d(3, ch, 3, padding=1), nn.ReLU(), nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU()
        )
        self.head = nn.Conv2d(ch, 1, 1)
        gen = torch.Generator().manual_seed(int(seed))
        _init(self, gen)
        nn.init.orthogonal_(self.head.weight, 0.1, generator=gen)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def forward(self, obs: Tensor) -> Tensor:
        """(B, H, W) scores of (B, H*s, W*s, 3) uint8 frames."""
        x = map_cells(obs, self.height, self.width)
        return self.head(self.body(x)).squeeze(1)
