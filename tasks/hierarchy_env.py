"""The two-level decision process of the hierarchical agent as a PettingZoo ``ParallelEnv``.

Agents ``manager`` (proposes sub-goals) and ``worker`` (moves) act in one Apple-Gold world of a
maze task (``train12`` by default), through the pieces the hierarchical agent's collector uses:
its goal source with a given goal (:class:`hdtsil.collect.hierarchy.GoalSource`) and the sub-goal
mechanics (:class:`hdtsil.collect.subgoals.SubgoalMechanics`: same proposal window, reaching
test and rewards). Spaces and rewards: :class:`HierarchyParallelEnv`. Registered as
:data:`ENV_NAME` (:func:`make`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from hdtsil.collect.control import EpisodeStarts
from hdtsil.collect.hierarchy import GoalSource
from hdtsil.collect.subgoals import SubgoalGeometry, SubgoalMechanics, cells_from_embedding
from hdtsil.config import HierConfig
from tasks.registry import TaskSpec, resolve

ENV_NAME = "hdtsil_hierarchy_v0"
_AGENT = HierConfig()  # the hierarchical agent's defaults are this env's

__all__ = ["ENV_NAME", "HierarchyParallelEnv", "make"]


class HierarchyParallelEnv(ParallelEnv):
    """Manager and worker over one maze world.

    - ``manager`` proposes a sub-goal, a cell of the ``(2c+1) x (2c+1)`` window around the
      agent (``Discrete((2c+1)^2)``), whenever one is due (observation ``due`` = 1: at the
      episode's start and after the last sub-goal was reached or ran out of its c steps); its
      action is ignored at other steps. An invalid proposal (a cell not 1 to c steps away; its
      observation's ``action_mask`` lists the valid ones) is replaced by a uniformly drawn
      valid one and reported as ``infos["manager"]["invalid_action"]``. Its reward at every
      step: the environment reward times ``env_reward_scale`` plus ``goal_bonus`` on reaching
      the long-term goal.
    - ``worker`` moves (``Discrete(5)``, the world's actions) and gets ``reach_reward`` on the
      step it stands on its sub-goal.

    Observations: the manager sees ``map`` (the RGB image), ``goal`` (a gray image marking the
    long-term goal's cell: the gold the map shows, or ``options={"goal": (row, col)}`` at
    reset), ``action_mask`` and ``due``; the worker sees ``map`` and ``subgoal`` (a gray image
    marking its sub-goal). Both agents terminate or truncate with the world's episode; the env
    must then be reset.
    """

    metadata = {"name": ENV_NAME, "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        task: TaskSpec | str = "train12",
        horizon: int = _AGENT.horizon,
        goal_bonus: float = _AGENT.goal_bonus,
        reach_reward: float = _AGENT.reach_reward,
        env_reward_scale: float = _AGENT.env_reward_scale,
        task_options: dict[str, Any] | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.task = task = resolve(task)
        opts = dict(task.check_options(task_options))
        if opts.setdefault("obs_type", "rgb") != "rgb":
            raise ValueError("HierarchyParallelEnv: the agents observe the map, obs_type 'rgb'")
        self.world = task.make_vector_env(1, **opts)
        self.render_mode = render_mode
        structures = tuple(task.structures)
        self.height, self.width = structures[0].shape
        colors = dict(task.map_colors)
        self.geometry = SubgoalGeometry.for_structures(structures, horizon, colors["wall"])
        mech = SubgoalMechanics(self.geometry, 1, goal_bonus, reach_reward, env_reward_scale)
        self.goals = GoalSource(None, mech, "given", gold_color=colors["gold"])
        self.mech = mech
        self.possible_agents = ["manager", "worker"]
        self.agents: list[str] = []
        self._rng = np.random.default_rng()
        frame = self.world.single_observation_space
        plane = spaces.Box(0, 255, (self.height, self.width), dtype=np.uint8)
        self._obs_spaces = {
            "manager": spaces.Dict(
                {
                    "map": frame,
                    "goal": plane,
                    "action_mask": spaces.MultiBinary(self.geometry.num_actions),
                    "due": spaces.Discrete(2),
                }
            ),
            "worker": spaces.Dict({"map": frame, "subgoal": plane}),
        }
        self._act_spaces = {
            "manager": spaces.Discrete(self.geometry.num_actions),
            "worker": self.world.single_action_space,
        }

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_spaces[agent]

    # ------------------------------------------------------------------ internals

    def _plane(self, cell: np.ndarray, on: bool) -> np.ndarray:
        img = np.zeros((self.height, self.width), dtype=np.uint8)
        if on and (cell >= 0).all():
            img[int(cell[0]), int(cell[1])] = 255
        return img

    def _observe(self) -> dict[str, dict[str, Any]]:
        cell = self.cells
        mask = self.geometry.window_mask(self.frame, cell)[0].astype(np.int8)
        return {
            "manager": {
                "map": self.frame[0].copy(),
                "goal": self._plane(self.mech.goal[0], bool(self.mech.goal_active[0])),
                "action_mask": mask,
                "due": int(self.mech.due[0]),
            },
            "worker": {
                "map": self.frame[0].copy(),
                "subgoal": self._plane(self.mech.subgoal[0], bool(self.mech.active[0])),
            },
        }

    # ------------------------------------------------------------------ API

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        obs, info = self.world.reset(seed=seed)
        self.frame = obs
        self.structure = np.asarray(info["maze_id"], dtype=np.int64)
        self.cells = cells_from_embedding(info["embedding"], self.height, self.width)
        goal = (options or {}).get("goal")
        ids = np.array([0])
        if goal is None:  # the gold the map shows, as in the agent's zero-shot evaluation
            emb = np.asarray(info["embedding"], dtype=np.float32)
            self.goals.start(EpisodeStarts(ids, emb, obs, self.structure), 1.0)
        else:
            g = np.asarray([goal], dtype=np.int64)
            self.goals.set_goals(ids, g, (g >= 0).all(axis=1), np.ones(1, dtype=bool))
        self.agents = list(self.possible_agents)
        infos = {a: {"embedding": info["embedding"][0].copy()} for a in self.agents}
        return self._observe(), infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("HierarchyParallelEnv.step: the episode is over; call reset()")
        infos: dict[str, dict[str, Any]] = {a: {} for a in self.agents}
        if self.mech.due[0]:
            a = int(actions["manager"])
            mask = self.geometry.window_mask(self.frame, self.cells)
            invalid = not (0 <= a < mask.shape[1] and mask[0, a])
            if invalid:
                a = int(self.geometry.random_actions(mask, self._rng)[0])
            infos["manager"]["invalid_action"] = invalid
            self.mech.propose(np.array([0]), self.cells, np.array([a]))
        obs, reward, terminated, truncated, info = self.world.step(
            np.array([int(actions["worker"])], dtype=np.int64)
        )
        done = np.logical_or(terminated, truncated)
        final_emb = np.asarray(info["final_embedding"], dtype=np.float32)
        st = self.goals.step(final_emb, np.asarray(reward, dtype=np.float32), done)
        final = cells_from_embedding(final_emb, self.height, self.width)
        rewards = {"manager": float(st.high_reward[0]), "worker": float(st.low_reward[0])}
        for a in self.agents:
            infos[a].update(
                env_reward=float(reward[0]),
                subgoal_reached=bool(st.reached[0]),
                subgoal_done=bool(st.subgoal_done[0]),
                goal_reached=bool(st.goal_reached[0]),
                embedding=info["final_embedding"][0].copy(),
            )
        term = {a: bool(terminated[0]) for a in self.agents}
        trunc = {a: bool(truncated[0]) for a in self.agents}
        if done[0]:
            # the world has already started its next episode (same-step autoreset): show the
            # last frame of this one and end the episode for both agents
            self.frame = info["final_obs"]
            self.cells = final
            observations = self._observe()
            self.agents = []
        else:
            self.frame = obs
            self.cells = cells_from_embedding(info["embedding"], self.height, self.width)
            observations = self._observe()
        return observations, rewards, term, trunc, infos

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.frame[0].copy()

    def close(self) -> None:
        pass


def make(**kwargs: Any) -> HierarchyParallelEnv:
    """A :class:`HierarchyParallelEnv` (the registered constructor of :data:`ENV_NAME`)."""
    return HierarchyParallelEnv(**kwargs)
