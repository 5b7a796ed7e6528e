"""K policies of one architecture acting side by side, each for its own block of envs (SVPG)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from hdtsil.nets.policy import ActOutput

__all__ = ["PolicyEnsemble"]


class PolicyEnsemble(nn.Module):
    """K member policies; with N envs (a multiple of K), member k acts for envs
    ``k N/K .. (k+1) N/K - 1``. ``act`` and ``value`` take and return the whole batch, so a
    :class:`~hdtsil.collect.control.PolicyController` drives it like one policy; learning goes
    member by member (:func:`hdtsil.learn.svgd.svpg_update`)."""

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        if not members:
            raise ValueError("PolicyEnsemble needs at least one member")
        self.members = nn.ModuleList(members)
        first = members[0]
        self.hidden_size = int(first.hidden_size)
        self.obs_shape = first.obs_shape
        self.action_shape = first.action_shape

    @property
    def size(self) -> int:
        """K, the number of members."""
        return len(self.members)

    @property
    def device(self) -> torch.device:
        return self.members[0].device

    def blocks(self, num_envs: int) -> list[slice]:
        """The env indices each member acts for (ValueError unless K divides ``num_envs``)."""
        k = self.size
        if num_envs % k:
            raise ValueError(f"{num_envs} envs cannot be split evenly among {k} policies")
        n = num_envs // k
        return [slice(i * n, (i + 1) * n) for i in range(k)]

    def member_of(self, env_ids: Any, num_envs: int) -> Any:
        """The member that acts for each of ``env_ids``."""
        return env_ids // (num_envs // self.size)

    def initial_state(self, batch: int) -> Tensor:
        return torch.cat([m.initial_state(s.stop - s.start) for m, s in
                          zip(self.members, self.blocks(batch), strict=True)])  # fmt: skip

    @contextlib.contextmanager
    def demo_cache(self) -> Iterator[None]:
        with contextlib.ExitStack() as stack:
            for m in self.members:
                stack.enter_context(m.demo_cache())
            yield

    @staticmethod
    def _part(x: Any, s: slice) -> Any:
        return None if x is None else x[s]

    @torch.no_grad()
    def act(
        self,
        obs: Any,
        emb: Any,
        demo: Any,
        demo_mask: Any,
        reset: Any,
        h: Tensor,
        generator: torch.Generator | None = None,
        deterministic: bool = False,
    ) -> ActOutput:
        """One step of every env, each block by its member (the members sample in order with
        the one ``generator``)."""
        p = self._part
        outs = [
            m.act(p(obs, s), p(emb, s), p(demo, s), p(demo_mask, s), p(reset, s), h[s],
                  generator=generator, deterministic=deterministic)
            for m, s in zip(self.members, self.blocks(len(emb)), strict=True)
        ]  # fmt: skip
        return ActOutput(*(torch.cat(parts) for parts in zip(*outs, strict=True)))

    @torch.no_grad()
    def value(self, obs: Any, emb: Any, demo: Any, demo_mask: Any, reset: Any, h: Tensor) -> Tensor:
        p = self._part
        return torch.cat([
            m.value(p(obs, s), p(emb, s), p(demo, s), p(demo_mask, s), p(reset, s), h[s])
            for m, s in zip(self.members, self.blocks(len(emb)), strict=True)
        ])  # fmt: skip
