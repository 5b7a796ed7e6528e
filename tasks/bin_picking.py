"""Bin picking with highly random starts (Appendix C.5), on robosuite.

robosuite's ``PickPlaceCereal`` with the Panda arm: the cereal box starts anywhere in a square
of the left bin and belongs in its compartment of the right bin. Seven discrete actions move
the end-effector's target a fixed step along +-x, +-y, +-z or open / close the gripper; the
reward is C.5's (+0.5 on picking the box up, -0.5 on releasing it, +1 for every step it lies
in its compartment); the observation is the 44 values of robosuite's robot and object state.
:class:`BinPickingEnv` (one arm; its docstring is the spec) and :class:`BinPickingVectorEnv`
(N robosuite envs stepped in one process; ``tests/tasks/test_bin_picking.py`` checks the two
agree). The family: ``bin_picking``, registered with its agent presets (robosuite, the
``robots`` extra, is imported only when an env is built).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any, Final

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hdtsil.config import AgentConfig, uses_demo
from hdtsil.embedding import EmbeddingSpec
from hdtsil.state.check import check_stamp, checked_arrays, new_generator, stamp
from tasks import apple_gold
from tasks._vector import NativeVectorState, reseed_sub_envs, step_info
from tasks.registry import TaskOption, TaskSpec, optional_module, register

__all__ = [
    "ACTIONS",
    "BIN_PICKING_OPTIONS",
    "BIN_PICKING_SPEC",
    "ENV_ID",
    "OBS_KEYS",
    "WORKSPACE",
    "BinPickingEnv",
    "BinPickingVectorEnv",
    "draw_start",
    "embedding_of",
    "presets",
    "step_rewards",
]

ENV_ID: Final = "hdtsil/BinPicking-v0"

TIME_LIMIT: Final = 1000
CONTROL_FREQ: Final = 20  # robosuite's default: an agent step is 25 physics steps of 2 ms
MOVE_STEP: Final = 0.05  # metres: the full-scale delta of robosuite's default arm controller
START_HALF: Final = 0.1  # half the side of the start square (metres)
START_CENTRE: Final = (0.1, -0.25)  # (x, y) of PickPlace's left bin (``bin1_pos``)
PICK_REWARD: Final = 0.5
RELEASE_REWARD: Final = -0.5
IN_BIN_REWARD: Final = 1.0

ACTIONS: Final = (
    "forward (+x)",
    "backward (-x)",
    "left (+y)",
    "right (-y)",
    "up (+z)",
    "down (-z)",
    "open / close the gripper",
)
"""The seven actions, as the robot faces (its base looks along +x)."""
TOGGLE: Final = 6
_DIRECTIONS: Final = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0]],
    dtype=np.float64,
)

GRIPPER_DOWN_ROTVEC: Final = (math.pi / math.sqrt(2.0), math.pi / math.sqrt(2.0), 0.0)
"""The end-effector orientation every step holds, as a rotation vector in the world frame: pi
about (1, 1, 0) / sqrt 2, the matrix ((0, 1, 0), (1, 0, 0), (0, 0, -1)): the gripper pointing
straight down, its fingers closing along world y (robosuite's starting pose, within 5
degrees)."""

WORKSPACE: Final = ((-0.25, 0.35), (-0.55, 0.55), (0.775, 1.275))
"""(low, high) of x, y and z in metres, world frame: the embedding's ranges. They cover both
bins (x -0.095 to 0.295, y -0.495 to 0.525, floors at z = 0.8) and the arm's reach above them;
a position outside is clipped to the border. z starts at 0.775 so that the box standing on a
floor (its centre at 0.895) lies in the middle of a 5 cm cell, not on a border."""

OBS_KEYS: Final = (
    ("robot0_joint_pos_sin", 7, 1.0),
    ("robot0_joint_pos_cos", 7, 1.0),
    ("robot0_joint_vel", 7, 100.0),
    ("robot0_gripper_qpos", 2, 0.1),
    ("robot0_eef_pos", 3, 10.0),
    ("robot0_eef_quat", 4, 1.0),
    ("Cereal_pos", 3, 10.0),
    ("Cereal_quat", 4, 1.0),
    ("Cereal_to_robot0_eef_pos", 3, 10.0),
    ("Cereal_to_robot0_eef_quat", 4, 1.0),
)
"""``(observable, width, bound)``: the robosuite observables making the 44-value observation,
in order: the robot state of robosuite's 2020 releases (sin and cos of the 7 joint angles,
joint velocities, the 2 finger positions, end-effector position and quaternion: 30 values) and
the object state (the box's position and quaternion, and both relative to the end-effector:
14 values). Each is clipped to +-bound (rad/s, metres; no motion of this scene comes near
them), the observation space's bounds."""
OBS_DIM: Final = sum(n for _, n, _ in OBS_KEYS)
_OBS_HIGH: Final = np.concatenate([np.full(n, b) for _, n, b in OBS_KEYS]).astype(np.float32)

_WS_LOW: Final = np.array([lo for lo, _ in WORKSPACE] * 2)
_WS_SPAN: Final = np.array([hi - lo for lo, hi in WORKSPACE] * 2)


def draw_start(rng: np.random.Generator, half: float = START_HALF) -> np.ndarray:
    """(x, y) of the box's start: one block of 2 uniforms from ``rng``, uniform over the square
    of side ``2 half`` centred on the left bin."""
    u = rng.random(2)
    return np.asarray(START_CENTRE) + (2.0 * u - 1.0) * half


def embedding_of(
    eef: np.ndarray, obj: np.ndarray, closed: np.ndarray, cumulative: np.ndarray
) -> np.ndarray:
    """(..., 8) float32 ``(arm x, y, z, box x, y, z, gripper, cumulative reward)``: the two
    positions (..., 3) normalised over :data:`WORKSPACE` to [0, 1] (clipped), the gripper 1
    when it is commanded closed, 0 when open, and the episode's cumulative reward."""
    loc = (np.concatenate([eef, obj], axis=-1) - _WS_LOW) / _WS_SPAN
    np.clip(loc, 0.0, 1.0, out=loc)
    closed = np.asarray(closed, dtype=np.float64)[..., None]
    cumulative = np.asarray(cumulative, dtype=np.float64)[..., None]
    return np.concatenate([loc, closed, cumulative], axis=-1).astype(np.float32)


def step_rewards(held_before: np.ndarray, held_now: np.ndarray, in_bin: np.ndarray) -> np.ndarray:
    """C.5's reward of a step, (...,) float64: +0.5 when the box becomes held, -0.5 when it
    stops being held, +1 when it lies in its compartment after the step; nothing else."""
    held_before, held_now = np.asarray(held_before, bool), np.asarray(held_now, bool)
    return (
        PICK_REWARD * (held_now & ~held_before)
        + RELEASE_REWARD * (held_before & ~held_now)
        + IN_BIN_REWARD * np.asarray(in_bin, bool)
    )


# -- the simulator --------------------------------------------------------------------------------


class _QuietRobosuite(logging.Filter):
    """Keeps robosuite's notices (a missing private macro file, optional robot models, each
    controller file it loads) off the console; its errors still show."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


def _robosuite() -> Any:
    """robosuite (the ``robots`` extra), imported when the first env is built."""
    logger = logging.getLogger("robosuite_logs")  # robosuite's own logger
    if not any(isinstance(f, _QuietRobosuite) for f in logger.filters):
        logger.addFilter(_QuietRobosuite())
    try:
        return optional_module("robosuite", "robots", "the bin-picking task's envs")
    except ImportError as exc:
        raise ImportError(
            f"{exc}, and robosuite itself without its dependencies: pip install --no-deps "
            "robosuite==1.5.2 (or HDTSIL_ROBOTS=1 bash scripts/setup.sh: .venv-robots)"
        ) from exc


def _mujoco() -> Any:
    return optional_module("mujoco", "robots", "the bin-picking task's envs")


class _Sim:
    """One robosuite ``PickPlaceCereal`` with the Panda arm: robosuite's reset, step, contacts
    and success check, the box placed and the arm driven as :class:`BinPickingEnv` says, and
    the exact state (MuJoCo's integration state and the gripper's command ramp)."""

    def __init__(self, move_step: float) -> None:
        rs = _robosuite()
        self.mj = _mujoco()
        config = rs.load_composite_controller_config(controller="BASIC", robot="Panda")
        # an absolute world-frame target each step: current position + the move, the fixed
        # orientation (robosuite's delta mode would let the orientation drift)
        config["body_parts"]["right"].update(input_type="absolute", input_ref_frame="world")
        self.env = env = rs.make(
            "PickPlaceCereal", robots="Panda", controller_configs=config,
            initialization_noise=None, has_renderer=False, has_offscreen_renderer=False,
            use_camera_obs=False, use_object_obs=True, reward_shaping=False,
            control_freq=CONTROL_FREQ, horizon=TIME_LIMIT, ignore_done=True, hard_reset=False,
            seed=0,
        )  # fmt: skip
        env.reset()
        self.move_step = float(move_step)
        self.robot = robot = env.robots[0]
        self.gripper = robot.gripper["right"]
        self.cereal = cereal = env.objects[env.object_id]
        self.model, self.data = env.sim.model._model, env.sim.data._data
        name2id = env.sim.model.geom_name2id
        self.box_geoms = np.array([name2id(g) for g in cereal.contact_geoms])
        self.gripper_geoms = np.array([name2id(g) for g in self.gripper.contact_geoms])
        self.eef_site = robot.eef_site_id["right"]
        self.box_body = env.obj_body_id[cereal.name]
        self._box_pose = (f"{cereal.name}_pos", f"{cereal.name}_quat")
        self.rest_z = float(env.bin1_pos[2] - cereal.bottom_offset[2])
        self.state_spec = self.mj.mjtState.mjSTATE_INTEGRATION
        self.state_size = int(self.mj.mj_stateSize(self.model, self.state_spec))
        self._command = np.zeros(7)
        self._command[3:6] = GRIPPER_DOWN_ROTVEC

    def reset(self, xy: np.ndarray) -> None:
        """robosuite's reset (the arm at its initial joints, the gripper's ramp at 0), then the
        box upright at ``xy`` on the left bin's floor, unrotated (its 3 cm side between the
        fingers)."""
        env = self.env
        env.reset()
        qpos = np.array([xy[0], xy[1], self.rest_z, 1.0, 0.0, 0.0, 0.0])
        env.sim.data.set_joint_qpos(self.cereal.joints[0], qpos)
        env.sim.forward()

    def step(self, action: int, closed: bool) -> None:
        """One robosuite step: the target the end-effector's position plus the action's move,
        the orientation :data:`GRIPPER_DOWN_ROTVEC`, the gripper command +1 (close) or -1."""
        cmd = self._command
        cmd[:3] = self.data.site_xpos[self.eef_site] + self.move_step * _DIRECTIONS[action]
        cmd[6] = 1.0 if closed else -1.0
        self.env.step(cmd)
        # robosuite's split physics steps leave positions and velocities of bodies and sites
        # one physics step behind the joints; bring them to the state the step arrived at
        self.mj.mj_forward(self.model, self.data)

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The (44,) float32 observation from robosuite's observables, computed now (robosuite
        samples them at the start of a step), and the end-effector's and box's positions."""
        env = self.env
        # the box's pose first: robosuite computes its pose relative to the end-effector from
        # the cached one, and lists that observable before the box's own pose
        for name in self._box_pose:
            env._observables[name].update(env.model_timestep, env._obs_cache, force=True)
        obs = env._get_observations(force_update=True)
        vec = np.concatenate([obs[k] for k, _, _ in OBS_KEYS]).astype(np.float32)
        np.clip(vec, -_OBS_HIGH, _OBS_HIGH, out=vec)
        return vec, np.array(obs["robot0_eef_pos"]), np.array(obs["Cereal_pos"])

    def held(self) -> bool:
        """The box touches the gripper and nothing else (lifted, in the gripper's hold)."""
        n = self.data.ncon
        if n == 0:
            return False
        pairs = self.data.contact.geom[:n]
        mine = np.isin(pairs, self.box_geoms)
        touching = mine.any(axis=1)
        other = np.where(mine[:, 0], pairs[:, 1], pairs[:, 0])[touching]
        by_gripper = np.isin(other, self.gripper_geoms)
        return bool(by_gripper.size and by_gripper.all())

    def in_bin(self) -> bool:
        """robosuite's own success test of the box: its centre inside its compartment of the
        right bin and below z = 0.9 (standing on the floor), the end-effector more than
        atanh(0.4) / 10 = 4.2 cm from it."""
        return bool(self.env._check_success())

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        out = np.zeros(self.state_size)
        self.mj.mj_getState(self.model, self.data, out, self.state_spec)
        return out, np.array(self.gripper.current_action, dtype=np.float64)

    def set_state(self, physics: np.ndarray, ramp: np.ndarray) -> None:
        self.mj.mj_setState(self.model, self.data, np.asarray(physics), self.state_spec)
        self.mj.mj_forward(self.model, self.data)
        self.gripper.current_action = np.array(ramp, dtype=np.float64)
        for controller in self.robot.part_controllers.values():
            controller.new_update = True  # their cached kinematics are recomputed next step

    def versions(self) -> dict[str, str]:
        rs = _robosuite()
        return {"robosuite": rs.__version__, "mujoco": self.mj.__version__}

    def close(self) -> None:
        self.env.close()


def _check_options(time_limit: Any, move_step: Any, start_half: Any) -> tuple[int, float, float]:
    if isinstance(time_limit, bool) or not isinstance(time_limit, int | np.integer):
        raise ValueError(f"time_limit must be a positive integer, got {time_limit!r}")
    if time_limit < 1:
        raise ValueError(f"time_limit must be a positive integer, got {time_limit!r}")
    for name, v, lo, hi in (
        ("move_step", move_step, 0.005, 0.1),
        ("start_half", start_half, 0.0, 0.15),
    ):
        if isinstance(v, bool) or not isinstance(v, int | float | np.floating) or not lo <= v <= hi:
            raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {v!r}")
    return int(time_limit), float(move_step), float(start_half)


def _spaces() -> tuple[spaces.Discrete, spaces.Box]:
    return spaces.Discrete(len(ACTIONS)), spaces.Box(-_OBS_HIGH, _OBS_HIGH, dtype=np.float32)


class BinPickingEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Bin picking with the Panda arm on robosuite's ``PickPlaceCereal``: the spec.

    Scene
        robosuite's bins arena: the left bin (centre (0.1, -0.25), floor z = 0.8) holds the
        cereal box (15 cm tall, 10 x 3 cm) at the start; the right bin (centre (0.1, 0.28)) is
        split into four compartments, the box's is robosuite's (x from -0.095 to 0.1, y from
        0.28 to 0.525). The other three PickPlace objects are out of the scene (robosuite's
        single-object mode).

    Actions
        ``Discrete(7)``: 0 forward (+x), 1 backward (-x), 2 left (+y), 3 right (-y), 4 up (+z),
        5 down (-z): robosuite's operational-space controller (OSC_POSE, its default gains) is
        given the target the end-effector's position plus ``move_step`` (0.05 m) along the
        axis, the orientation the gripper pointing straight down, for one agent step (1/20 s,
        25 physics steps); once moving, the arm covers about 1.2 cm a step. 6 toggles the
        gripper's command between open and closed (the arm's target is then where it is);
        robosuite's Panda gripper ramps its fingers over about 10 steps. The gripper starts
        commanded open.

    Rewards (C.5), after every step
        +0.5 when the box becomes held (it touches the gripper and nothing else: lifted by the
        fingers), -0.5 when a held box stops being held (opened, dropped or set down), +1 while
        the box is in its compartment by robosuite's own success test (its centre inside the
        compartment and below z = 0.9, i.e. standing on the floor, the end-effector over 4.2 cm
        from its centre). Nothing else.

    Start and episode
        The box upright and unrotated (its 3 cm side between the fingers) at a position
        uniform in a square of side ``2 start_half`` (0.2 m) centred on the left bin, one block
        of 2 uniforms from the env's generator per reset; the arm at robosuite's initial joints
        without noise. Never terminated; truncated after ``time_limit`` steps (1,000), which
        the learner bootstraps.

    Observations
        ``Box((44,), float32)``: robosuite's observables :data:`OBS_KEYS` (sin, cos of the
        joint angles, joint velocities, finger positions, end-effector position and quaternion;
        the box's position and quaternion, and both relative to the end-effector), read after
        the step.

    Info
        ``info["embedding"]``: float32 ``(arm x, y, z, box x, y, z, gripper, cumulative
        reward)``, positions normalised over :data:`WORKSPACE`, the gripper 1 when commanded
        closed (cells: ``BIN_PICKING_SPEC``). ``info["held"]``, ``info["in_bin"]``: the two
        tests of the rewards.

    Version history
        v0: initial version.

    Args:
        time_limit: steps per episode.
        move_step: the end-effector target's offset per move, metres.
        start_half: half the side of the start square, metres (0: always the bin's centre).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        time_limit: int = TIME_LIMIT,
        move_step: float = MOVE_STEP,
        start_half: float = START_HALF,
    ) -> None:
        self.time_limit, self.move_step, self.start_half = _check_options(
            time_limit, move_step, start_half
        )
        self._sim = _Sim(self.move_step)
        self.action_space, self.observation_space = _spaces()
        self._closed = False
        self._held = False
        self._t = 0
        self._cum = 0.0
        self._started = False

    @property
    def robosuite_env(self) -> Any:
        """The robosuite env holding the arm and the box (the simulator's own state)."""
        return self._sim.env

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._sim.reset(draw_start(self.np_random, self.start_half))
        self._closed = self._held = False
        self._t, self._cum = 0, 0.0
        self._started = True
        obs, info = self._observe()
        info.update(held=False, in_bin=False)
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("BinPickingEnv.step: call reset() first")
        if not self.action_space.contains(np.int64(action) if np.ndim(action) == 0 else action):
            raise ValueError(f"BinPickingEnv.step: action must be in 0..6, got {action!r}")
        a = int(action)
        self._closed ^= a == TOGGLE
        self._sim.step(a, self._closed)
        held, in_bin = self._sim.held(), self._sim.in_bin()
        reward = float(step_rewards(self._held, held, in_bin))
        self._held = held
        self._t += 1
        self._cum += reward
        truncated = self._t >= self.time_limit
        obs, info = self._observe()
        info.update(held=held, in_bin=in_bin)
        return obs, reward, False, truncated, info

    def _observe(self) -> tuple[np.ndarray, dict[str, Any]]:
        obs, eef, obj = self._sim.observe()
        return obs, {"embedding": embedding_of(eef, obj, self._closed, self._cum)}

    # -- checkpoints -----------------------------------------------------------------------------
    _STATE_KIND = "BinPickingEnv"
    _STATE_VERSION = 1

    def _layout(self) -> dict[str, Any]:
        return {
            "time_limit": self.time_limit, "move_step": self.move_step,
            "start_half": self.start_half, **self._sim.versions(),
        }  # fmt: skip

    def state_dict(self) -> dict[str, Any]:
        """Everything that changes as the env steps, as plain data: MuJoCo's integration
        state, the gripper's command ramp, the episode's counters, the generator."""
        physics, ramp = self._sim.get_state()
        return stamp(
            self._STATE_KIND, self._STATE_VERSION, config=self._layout(),
            arrays={
                "physics": physics, "ramp": ramp, "closed": np.array(self._closed),
                "held": np.array(self._held), "t": np.array(self._t, dtype=np.int64),
                "cum": np.array(self._cum),
            },
            rng=self.np_random.bit_generator.state, started=self._started,
        )  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into an env built with the same arguments; every check
        is made before anything changes (a ValueError names the field)."""
        check_stamp(state, self._STATE_KIND, self._STATE_VERSION, "env state")
        if state.get("config") != self._layout():
            raise ValueError(f"env state: built with {state.get('config')}, this env with "
                             f"{self._layout()}")  # fmt: skip
        shapes = {
            "physics": ((self._sim.state_size,), np.float64), "ramp": ((2,), np.float64),
            "closed": ((), np.bool_), "held": ((), np.bool_), "t": ((), np.int64),
            "cum": ((), np.float64),
        }  # fmt: skip
        a = checked_arrays(state["arrays"], shapes, "env state")
        rng = new_generator(state["rng"], "env state: rng")
        self._sim.set_state(a["physics"], a["ramp"])
        self._closed, self._held = bool(a["closed"]), bool(a["held"])
        self._t, self._cum = int(a["t"]), float(a["cum"])
        self._np_random = rng
        self._started = bool(state["started"])

    def close(self) -> None:
        sim = self.__dict__.pop("_sim", None)
        if sim is not None:
            sim.close()


class BinPickingVectorEnv(NativeVectorState, VectorEnv):
    """N bin-picking arms, one robosuite env each, stepped in turn in one process; same-step
    autoreset.

    Sub-env i, seeded with ``seed + i``, gives the transitions of :class:`BinPickingEnv`
    seeded with ``seed + i`` and reset after every episode. ``step`` returns ``(obs, rewards
    float64 (N,), terminated, truncated, info)``; for an env whose episode ended, ``obs`` is
    already the first observation of its next episode, and ``info`` holds ``embedding``,
    ``final_embedding``, ``final_obs``, ``held``, ``in_bin`` (of the step), ``episode_return``
    and ``episode_length``. Its checkpoint state holds each env's MuJoCo integration state
    (``mj_getState``), gripper ramp, counters and generator.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        time_limit: int = TIME_LIMIT,
        move_step: float = MOVE_STEP,
        start_half: float = START_HALF,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = n = int(num_envs)
        self.time_limit, self.move_step, self.start_half = _check_options(
            time_limit, move_step, start_half
        )
        self.max_episode_steps = self.time_limit
        self._sims = [_Sim(self.move_step) for _ in range(n)]
        self.single_action_space, self.single_observation_space = _spaces()
        self.action_space = batch_space(self.single_action_space, n)
        self.observation_space = batch_space(self.single_observation_space, n)
        self._rngs: list[np.random.Generator] | None = None
        self._closed = np.zeros(n, dtype=bool)
        self._held = np.zeros(n, dtype=bool)
        self._t = np.zeros(n, dtype=np.int64)
        self._cum = np.zeros(n)
        self._physics = np.zeros((n, self._sims[0].state_size))
        self._ramp = np.zeros((n, 2))
        self._started = False

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        self._rngs, _ = reseed_sub_envs(self._rngs, seed, self.num_envs)
        everyone = np.arange(self.num_envs)
        self._start_episodes(everyone)
        self._started = True
        obs, embedding = self._observe(everyone)
        return obs, {"embedding": embedding}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("BinPickingVectorEnv.step: call reset() first")
        n = self.num_envs
        a = np.asarray(actions)
        if a.shape != (n,) or a.dtype.kind not in "iu" or ((a < 0) | (a >= len(ACTIONS))).any():
            raise ValueError(
                f"BinPickingVectorEnv.step: actions must be ({n},) integers in 0..6, got "
                f"shape {a.shape}, dtype {a.dtype}"
            )
        self._closed ^= a == TOGGLE
        held = np.zeros(n, dtype=bool)
        in_bin = np.zeros(n, dtype=bool)
        for i, (sim, act) in enumerate(zip(self._sims, a.tolist(), strict=True)):
            sim.step(act, bool(self._closed[i]))
            held[i], in_bin[i] = sim.held(), sim.in_bin()
        reward = step_rewards(self._held, held, in_bin)
        self._held[:] = held
        self._t += 1
        self._cum += reward
        terminated = np.zeros(n, dtype=bool)
        truncated = self._t >= self.time_limit
        everyone = np.arange(n)
        final_obs, final_embedding = self._observe(everyone)
        ended = np.flatnonzero(truncated)
        episode_return = np.where(truncated, self._cum, 0.0)
        episode_length = np.where(truncated, self._t, 0)
        obs, embedding = final_obs.copy(), final_embedding.copy()
        if ended.size:
            self._start_episodes(ended)
            obs[ended], embedding[ended] = self._observe(ended)
        info = step_info(
            embedding, final_embedding, final_obs, episode_return, episode_length,
            held=held, in_bin=in_bin,
        )  # fmt: skip
        return obs, reward, terminated, truncated, info

    def close(self, **kwargs: Any) -> None:
        for sim in self.__dict__.pop("_sims", []):
            sim.close()

    # -- checkpoints (NativeVectorState: state_dict, load_state_dict) ---------------------------
    _STATE_KIND = "BinPickingVectorEnv"
    _STATE_ARRAYS = ("_closed", "_held", "_t", "_cum", "_physics", "_ramp")

    def _layout(self) -> dict[str, Any]:
        return {
            "num_envs": self.num_envs, "time_limit": self.time_limit,
            "move_step": self.move_step, "start_half": self.start_half,
            **self._sims[0].versions(),
        }  # fmt: skip

    def _before_state(self) -> dict[str, Any]:
        for i, sim in enumerate(self._sims):
            self._physics[i], self._ramp[i] = sim.get_state()
        return {}

    def _after_state(self, extra: dict[str, Any]) -> None:
        for i, sim in enumerate(self._sims):
            sim.set_state(self._physics[i], self._ramp[i])

    # -- internals -------------------------------------------------------------------------------
    def _start_episodes(self, envs: np.ndarray) -> None:
        assert self._rngs is not None
        for i in envs.tolist():
            self._sims[i].reset(draw_start(self._rngs[i], self.start_half))
        self._closed[envs] = False
        self._held[envs] = False
        self._t[envs] = 0
        self._cum[envs] = 0.0

    def _observe(self, envs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.empty((len(envs), OBS_DIM), dtype=np.float32)
        eef = np.empty((len(envs), 3))
        obj = np.empty((len(envs), 3))
        for k, i in enumerate(envs.tolist()):
            obs[k], eef[k], obj[k] = self._sims[i].observe()
        return obs, embedding_of(eef, obj, self._closed[envs], self._cum[envs])


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="tasks.bin_picking:BinPickingEnv",
        vector_entry_point="tasks.bin_picking:BinPickingVectorEnv",
    )


# -- the family: its task and its agent presets ---------------------------------------------------
BIN_PICKING_SPEC = EmbeddingSpec(
    dim=8,
    location_dims=(0, 1, 2, 3, 4, 5),
    delta=0.1,
    net_scale=(1.0,) * 7 + (0.01,),
)
"""``(arm x, y, z, box x, y, z, gripper, cumulative reward)``: the positions normalised by the
env over :data:`WORKSPACE`, cells of 0.1 per dimension (C.5's δ: 6 x 11 x 5 cm), the gripper
and the reward exact; the network sees the reward / 100 (it grows by 1 a step once the box is
in its compartment)."""

BIN_PICKING_OPTIONS: Final = (
    TaskOption("time_limit", int, TIME_LIMIT, "steps per episode (C.5: 1,000)", low=1),
    TaskOption(
        "move_step", float, MOVE_STEP, "end-effector target offset per move, metres",
        low=0.005, high=0.1,
    ),
    TaskOption(
        "start_half", float, START_HALF, "half the side of the box's start square, metres",
        low=0.0, high=0.15,
    ),
)  # fmt: skip


def presets(algo: str) -> AgentConfig:
    """Bin picking (Appendix C.5, Table 1): lr 2.5e-4, m = Δt = 40, J = 10 while SL accuracy
    < 0.75 (else 1), top-10, f(r) = r, PPO+EXP λ = 10, and the buffer's highly-random-initial
    mode (Alg. 4-5).

    The paper's values: lr 2.5e-4, m = Δt = 40 (``imitation``: "a longer part of the
    demonstration ... and the imitation reward more generously"), adaptive J (Apple-Gold's
    ``sl``), K = 10 (``buffer.top_k``), the identity reward transform, λ = 10 (Table 1's pick
    from {5, 10, 20, 50} for the robot tasks; not searched here), and for the methods that
    follow demonstrations DTSIL's buffer keyed by (start cell, end cell), concatenating
    rewarding episodes onto other starts' trajectories (``buffer.random_initial``, Alg. 4-5).
    This project's choices: the MLP encoder over the 44-value observation; exploitation only
    among a start's trajectories with its best total (``buffer.exploit_gap = 0``, as on the
    navigation task: each start holds many 0-reward entries); the 1,000-step truncation
    bootstrapped (the task is not time-limit terminal: the in-bin reward is paid every step,
    and the observation holds no clock); the other numbers (32 envs x 128 steps, the release's
    exploitation schedule, SL's batches) Apple-Gold's.
    """
    demo = uses_demo(algo)
    base = apple_gold.presets(algo)
    return replace(
        base,
        ppo=replace(base.ppo, lr=2.5e-4),
        net=replace(base.net, encoder="mlp", use_demo=demo),
        imitation=replace(base.imitation, part_len=40, lookahead=40, reward_fn="identity"),
        buffer=replace(base.buffer, top_k=10, random_initial=demo, exploit_gap=0.0),
        exploration=replace(base.exploration, coef=10.0),
    )


def _make_env(**kw: Any) -> BinPickingEnv:
    return BinPickingEnv(**kw)


def _make_vector_env(num_envs: int, **kw: Any) -> BinPickingVectorEnv:
    return BinPickingVectorEnv(num_envs, **kw)


register(
    TaskSpec(
        name="bin_picking",
        description="robosuite PickPlaceCereal, Panda arm, 7 discrete actions: the cereal from "
        "a random start in the left bin into its compartment (1,000-step limit, bootstrapped)",
        family="bin_picking",
        embedding_spec=BIN_PICKING_SPEC,
        env_factory=_make_env,
        vector_env_factory=_make_vector_env,
        options=BIN_PICKING_OPTIONS,
        time_limit_terminal=False,
        default_algo="dtsil",
        fps=CONTROL_FREQ,
        presets=presets,
    )
)
