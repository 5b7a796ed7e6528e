"""LeRobot datasets: a run's buffer trajectories out, a dataset's episodes in as seed demos.

:func:`export_buffer` / :func:`export_run` (one LeRobot episode per stored trajectory),
:func:`read_episodes` / :func:`seed_buffer` (episodes through the buffer's ordinary update) and
:func:`train_act` (the check that an export trains). Runs in the LeRobot environment
(``bash scripts/setup_lerobot.sh``); datasets go through LeRobot's own API, never the hub
(``HF_HUB_OFFLINE`` is set before LeRobot is imported). Features and rules: docs/lerobot.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

import tasks
from hdtsil.buffer import BufferEntry, Episode, TrajectoryBuffer
from hdtsil.buffer.fileformat import _spec_to_dict
from hdtsil.config import ConfigError, load_json
from hdtsil.state.rundir import BUFFER_FILE, CONFIG_FILE

__all__ = [
    "FORMAT",
    "LeRobotError",
    "ExportSummary",
    "export_buffer",
    "export_run",
    "is_buffer_export",
    "read_episodes",
    "seed_buffer",
    "select_entries",
    "train_act",
]

FORMAT = "hdtsil-lerobot"
VERSION = 1
META_FILE = "meta/hdtsil.json"
STATE = "observation.state"
NEXT_STATE = "next.observation.state"
ENV_STATE = "observation.environment_state"
IMAGE = "observation.image"
ACTION = "action"
REWARD = "next.reward"
DONE = "next.done"
SETUP_HINT = (
    "LeRobot is not installed in this environment: build its own with "
    "`bash scripts/setup_lerobot.sh` and run with .venv-lerobot/bin/python"
)


class LeRobotError(ValueError):
    """A dataset that cannot be written or read; the message names the directory and field."""


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """LeRobot logs its choice of video decoder (unused here: frames are images) on the root
    logger, and its statistics histogram the bool ``next.done`` as uint8 with a warning."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
            # LeRobot's (1,)-shaped scalar features, converted by datasets with float(array)
            warnings.filterwarnings(
                "ignore", "Conversion of an array with ndim > 0", DeprecationWarning
            )
            yield
    finally:
        root.setLevel(level)


def _lerobot_dataset() -> Any:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # datasets are local directories, never fetched
    try:
        with _quiet():
            import datasets
            from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as exc:
        raise LeRobotError(f"{SETUP_HINT} ({exc})") from None
    datasets.disable_progress_bars()
    return LeRobotDataset


# ----------------------------------------------------------------------------- export


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_buffer` wrote."""

    out: str
    episodes: int
    frames: int
    images: bool
    """Whether ``observation.image`` was written."""
    image_note: str
    """Why not, when it was not ("" otherwise)."""
    fps: int
    tasks: tuple[str, ...]


def select_entries(buffer: TrajectoryBuffer, top: int | None = None) -> list[BufferEntry]:
    """The buffer's entries in the order their trajectories were stored (so that seeding an
    empty buffer with all of them rebuilds the same entries), or its ``top`` best (highest
    total reward, then shortest, then stored first); entries of length 0 (a start state
    alone) are left out."""
    entries = [e for e in buffer.entries("stored") if e.demo.length > 0]
    if top is None:
        return entries
    if isinstance(top, bool) or not isinstance(top, int) or top < 1:
        raise LeRobotError(f"top must be an int >= 1, got {top!r}")
    order = sorted(
        range(len(entries)),
        key=lambda i: (-entries[i].demo.total_reward, entries[i].demo.length, i),
    )
    return [entries[i] for i in order[:top]]


def _rgb(obs: np.ndarray) -> np.ndarray | None:
    """An observation as an (H, W, 3) uint8 image, or None when it is not an image: HWC with 3
    channels as is, a gray HW image repeated, a channel-first stack (k, H, W) as its newest
    (last) frame."""
    o = np.asarray(obs)
    if o.dtype != np.uint8:
        return None
    if o.ndim == 3 and o.shape[2] == 3:
        return o
    if o.ndim == 2:
        return np.repeat(o[:, :, None], 3, axis=2)
    if o.ndim == 3 and o.shape[0] in (1, 2, 4) and o.shape[1] > 4 and o.shape[2] > 4:
        return np.repeat(o[-1][:, :, None], 3, axis=2)
    return None


def _task_string(task: Any, group_dims: Sequence[int], e0: np.ndarray) -> str:
    if group_dims and getattr(task, "structure_ids", ()):
        sid = ",".join(str(int(round(float(e0[d])))) for d in group_dims)
        return f"{task.name}: maze structure {sid}"
    return str(task.description)


def _action_info(task: Any) -> dict[str, Any]:
    env = task.make_env()
    try:
        space = env.action_space
    finally:
        env.close()
    if isinstance(space, spaces.Discrete):
        return {"kind": "discrete", "n": int(space.n)}
    if isinstance(space, spaces.Box):
        return {
            "kind": "continuous",
            "shape": [int(v) for v in space.shape],
            "low": np.asarray(space.low, np.float64).ravel().tolist(),
            "high": np.asarray(space.high, np.float64).ravel().tolist(),
        }
    raise LeRobotError(f"task {task.name!r}: action space {space} is neither Discrete nor Box")


def _features(
    dim: int, action: dict[str, Any], image_shape: tuple[int, ...] | None, env_state: bool
) -> dict:
    names = [f"e{i}" for i in range(dim)]
    feats: dict[str, dict[str, Any]] = {
        STATE: {"dtype": "float32", "shape": (dim,), "names": names},
        NEXT_STATE: {"dtype": "float32", "shape": (dim,), "names": names},
        REWARD: {"dtype": "float32", "shape": (1,), "names": None},
        DONE: {"dtype": "bool", "shape": (1,), "names": None},
    }
    if action["kind"] == "discrete":
        feats[ACTION] = {"dtype": "int64", "shape": (1,), "names": ["action"]}
    else:
        (a_dim,) = action["shape"]
        feats[ACTION] = {
            "dtype": "float32",
            "shape": (a_dim,),
            "names": [f"a{i}" for i in range(a_dim)],
        }
    if env_state:
        feats[ENV_STATE] = {"dtype": "float32", "shape": (dim,), "names": names}
    if image_shape is not None:
        feats[IMAGE] = {
            "dtype": "image",
            "shape": tuple(image_shape),
            "names": ["height", "width", "channels"],
        }
    return feats


def _images(entries: Sequence[BufferEntry]) -> tuple[list[np.ndarray | None], str]:
    """Each entry's frames as RGB images (T+1, H, W, 3), all or none; why none."""
    if not entries:
        return [], "no trajectories"
    out: list[np.ndarray | None] = []
    shape = None
    for e in entries:
        obs = e.demo.obs
        if obs is None:
            return [None] * len(entries), "the buffer kept no observations for some trajectories"
        first = _rgb(obs[0])
        if first is None:
            return [None] * len(entries), (
                f"the observations ({obs.shape[1:]} {obs.dtype}) are not images"
            )
        frames = np.stack([_rgb(o) for o in obs])
        if shape is None:
            shape = frames.shape[1:]
        elif frames.shape[1:] != shape:
            return [None] * len(entries), "the observations differ in shape"
        out.append(frames)
    return out, ""


def export_buffer(
    buffer: TrajectoryBuffer,
    task: Any,
    out: str | os.PathLike[str],
    *,
    top: int | None = None,
    repo_id: str | None = None,
    fps: int | None = None,
    env_state: bool = False,
    source: dict[str, Any] | None = None,
) -> ExportSummary:
    """Write the buffer's trajectories (all, or the ``top`` best) to a new LeRobot dataset at
    ``out``. Written into a temporary sibling directory and renamed at the end: ``out`` is
    either the whole dataset or absent. ``out`` must not exist. ``env_state``: the embedding
    also as ``observation.environment_state`` (what LeRobot's ACT and diffusion policies
    accept in place of an image)."""
    task = tasks.resolve(task)
    ref = task.embedding_spec  # a run may set its own cell size: dimensions must agree
    if (buffer.spec.dim, buffer.spec.location_dims) != (ref.dim, ref.location_dims):
        raise LeRobotError(
            f"the buffer's embeddings ({buffer.spec.dim} dimensions, locations "
            f"{buffer.spec.location_dims}) are not task {task.name!r}'s ({ref.dim}, "
            f"{ref.location_dims})"
        )
    out = Path(out)
    if out.exists():
        raise LeRobotError(f"{out}: exists; give a new directory (--out) or remove it")
    LeRobotDataset = _lerobot_dataset()
    entries = select_entries(buffer, top)
    if not entries:
        raise LeRobotError(
            "the buffer holds no trajectory with at least one step: nothing to export"
        )
    images, image_note = _images(entries)
    has_images = images[0] is not None
    action = _action_info(task)
    fps = int(task.fps if fps is None else fps)
    if fps < 1:
        raise LeRobotError(f"fps must be >= 1, got {fps}")
    repo_id = repo_id or f"local/{out.name}"
    feats = _features(
        buffer.spec.dim, action, images[0].shape[1:] if has_images else None, env_state
    )
    group_dims = buffer.config.group_dims
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    out.parent.mkdir(parents=True, exist_ok=True)
    tasks_used: list[str] = []
    episodes_meta: list[dict[str, Any]] = []
    frames = 0
    try:
        with _quiet():
            ds = LeRobotDataset.create(repo_id, fps=fps, features=feats, root=tmp, use_videos=False)
            for k, (entry, imgs) in enumerate(zip(entries, images, strict=True)):
                d = entry.demo
                emb = np.asarray(d.embeddings, np.float32)
                acts = np.asarray(d.actions)
                rews = np.asarray(d.rewards, np.float32)
                text = _task_string(task, group_dims, emb[0])
                if text not in tasks_used:
                    tasks_used.append(text)
                for t in range(d.length):
                    frame: dict[str, Any] = {
                        STATE: emb[t],
                        NEXT_STATE: emb[t + 1],
                        **({ENV_STATE: emb[t]} if env_state else {}),
                        REWARD: rews[t : t + 1],
                        DONE: np.array([t == d.length - 1]),
                        "task": text,
                    }
                    if action["kind"] == "discrete":
                        frame[ACTION] = np.array([int(acts[t])], dtype=np.int64)
                    else:
                        frame[ACTION] = np.asarray(acts[t], np.float32).reshape(-1)
                    if imgs is not None:
                        frame[IMAGE] = imgs[t]
                    ds.add_frame(frame)
                ds.save_episode()
                frames += d.length
                episodes_meta.append(
                    {
                        "episode_index": k,
                        "cell": list(entry.key),
                        "start_cell": None if entry.start_key is None else list(entry.start_key),
                        "visits": int(entry.visits),
                        "total_reward": float(d.total_reward),
                        "length": int(d.length),
                    }
                )
            ds.finalize()
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "task": task.name,
            "family": task.family,
            "embedding_spec": _spec_to_dict(buffer.spec),  # as the buffer file states it
            "action": action,
            "fps": fps,
            "images": has_images,
            "env_state": env_state,
            "image_note": image_note,
            "selection": "all" if top is None else f"top {top}",
            "source": source or {},
            "episodes": episodes_meta,
        }
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1) + "\n")
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportSummary(str(out), len(entries), frames, has_images, image_note, fps,
                         tuple(tasks_used))  # fmt: skip


def export_run(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    top: int | None = None,
    repo_id: str | None = None,
    fps: int | None = None,
    env_state: bool = False,
) -> ExportSummary:
    """:func:`export_buffer` of a run directory's buffer file, for the task of its config."""
    run = Path(run_dir)
    cfg_path = run / CONFIG_FILE
    buf_path = run / BUFFER_FILE
    for p in (cfg_path, buf_path):
        if not p.is_file():
            raise LeRobotError(f"{run}: not a run directory with a buffer ({p.name} is missing)")
    try:
        cfg = load_json(cfg_path.read_text(encoding="utf-8"), str(cfg_path))
    except (ConfigError, UnicodeDecodeError) as exc:
        raise LeRobotError(f"{cfg_path}: {exc}") from None
    buffer = TrajectoryBuffer.load(buf_path)
    source = {"run": str(run.resolve()), "algo": cfg.agent.algo, "seed": cfg.seed,
              "total_steps": cfg.total_steps}  # fmt: skip
    return export_buffer(
        buffer, cfg.task, out, top=top, repo_id=repo_id, fps=fps, env_state=env_state,
        source=source,
    )  # fmt: skip


# ----------------------------------------------------------------------------- import


def _column(table: Any, name: str) -> np.ndarray:
    """One column of an arrow table as a numpy array."""
    return np.asarray(table.column(name).to_pylist())


def read_episodes(path: str | os.PathLike[str], task: Any) -> list[Episode]:
    """The episodes of the LeRobot dataset at ``path`` as buffer episodes of ``task`` (its
    embedding width and action space checked); :class:`LeRobotError` names the directory,
    the episode and the field of anything that does not fit."""
    task = tasks.resolve(task)
    root = Path(path)
    LeRobotDataset = _lerobot_dataset()
    if not (root / "meta" / "info.json").is_file():
        raise LeRobotError(f"{root}: not a LeRobot dataset (meta/info.json is missing)")
    try:
        with _quiet():
            ds = LeRobotDataset(f"local/{root.name}", root=root)
    except Exception as exc:  # LeRobot's own errors on a malformed dataset
        raise LeRobotError(
            f"{root}: LeRobot cannot load it ({type(exc).__name__}: {exc})"
        ) from None
    feats = ds.meta.features
    dim = task.embedding_spec.dim
    for name in (STATE, ACTION, REWARD):
        if name not in feats:
            raise LeRobotError(f"{root}: feature {name!r} is missing (features: {sorted(feats)})")
    if tuple(feats[STATE]["shape"]) != (dim,):
        raise LeRobotError(
            f"{root}: {STATE} has shape {tuple(feats[STATE]['shape'])}; task {task.name!r} "
            f"has {dim}-dimensional embeddings"
        )
    action = _action_info(task)
    table = ds.hf_dataset.with_format(None).data  # the arrow table, no image decoding
    cols = {name: _column(table, name) for name in (STATE, ACTION, REWARD, "episode_index",
                                                    "frame_index")}  # fmt: skip
    if NEXT_STATE in feats:
        cols[NEXT_STATE] = _column(table, NEXT_STATE)
    episodes: list[Episode] = []
    ep_index = cols["episode_index"].astype(np.int64).reshape(-1)
    for ep in np.unique(ep_index):
        rows = np.flatnonzero(ep_index == ep)
        where = f"{root}: episode {int(ep)}"
        fi = cols["frame_index"].reshape(-1)[rows]
        if not np.array_equal(fi, np.arange(len(rows))):
            raise LeRobotError(f"{where}: frame_index is not 0 .. {len(rows) - 1} in order")
        states = np.asarray(cols[STATE][rows].tolist(), np.float32).reshape(len(rows), dim)
        acts = np.asarray(cols[ACTION][rows].tolist())
        rews = np.asarray(cols[REWARD][rows].tolist(), np.float32).reshape(len(rows))
        if NEXT_STATE in cols:
            last = np.asarray(cols[NEXT_STATE][rows[-1]], np.float32).reshape(1, dim)
            emb = np.concatenate([states, last])
        else:  # the end state is unknown: the last frame is the last state
            emb, acts, rews = states, acts[:-1], rews[:-1]
        for name, arr in ((STATE, emb), (REWARD, rews)):
            if not np.isfinite(arr).all():
                raise LeRobotError(f"{where}: {name} holds a non-finite value")
        acts = _check_actions(acts, action, where)
        episodes.append(Episode(embeddings=emb, actions=acts, rewards=rews))
    return episodes


def _check_actions(acts: np.ndarray, action: dict[str, Any], where: str) -> np.ndarray:
    if action["kind"] == "discrete":
        a = np.asarray(acts, np.float64).reshape(len(acts), -1)
        if a.shape[1] != 1:
            raise LeRobotError(f"{where}: {ACTION} has {a.shape[1]} values per frame; the task's "
                               "actions are one integer")  # fmt: skip
        a = a[:, 0]
        bad = ~np.isfinite(a) | (a != np.round(a)) | (a < 0) | (a >= action["n"])
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            raise LeRobotError(f"{where}, frame {t}: {ACTION} {float(a[t])!r} is not an integer in "
                               f"[0, {action['n']})")  # fmt: skip
        return a.astype(np.int64)
    shape = tuple(action["shape"])
    a = np.asarray(acts, np.float32).reshape(len(acts), -1)
    if a.shape[1:] != shape:
        raise LeRobotError(f"{where}: {ACTION} has shape {a.shape[1:]}, the task's is {shape}")
    if not np.isfinite(a).all():
        raise LeRobotError(f"{where}: {ACTION} holds a non-finite value")
    return a


def is_buffer_export(path: str | os.PathLike[str]) -> bool:
    """Whether the dataset at ``path`` is a buffer export of hdtsil (``meta/hdtsil.json``)."""
    meta = Path(path) / META_FILE
    if not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text(encoding="utf-8")).get("format") == FORMAT
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return False


def seed_buffer(
    buffer: TrajectoryBuffer,
    path: str | os.PathLike[str],
    task: Any,
    graft: bool | None = None,
) -> int:
    """Add the dataset's episodes to ``buffer`` (its ordinary update: Alg. 3, and Alg. 5's
    grafts in random-initial mode); returns their number. Nothing is added when any episode is
    refused. ``graft`` (default: not for an hdtsil buffer export, whose trajectories already
    include their grafts, so that re-seeding rebuilds the exported buffer; yes otherwise)."""
    episodes = read_episodes(path, task)
    if graft is None:
        graft = not is_buffer_export(path)
    buffer.add_episodes(episodes, graft=graft)
    return len(episodes)


def train_act(
    path: str | os.PathLike[str],
    steps: int,
    batch_size: int = 16,
    lr: float = 1e-4,
    **act_options: Any,
) -> list[float]:
    """``steps`` updates of a LeRobot ACT policy on the dataset at ``path``, from scratch on
    the CPU (no pretrained backbone: nothing is downloaded); returns the losses. Inputs: the
    state with the images where the dataset has them, else with the environment state
    (``--env-state``); one action per step (chunk of 1; a discrete action as its index).
    ``act_options`` go to ``ACTConfig`` (e.g. ``dim_model``). A check that an export trains,
    not a tuned recipe: LeRobot's own training script is the tool for real training."""
    LeRobotDataset = _lerobot_dataset()
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    root = Path(path)
    with _quiet():
        ds = LeRobotDataset(f"local/{root.name}", root=root)
    feats = dataset_to_policy_features(ds.meta.features)
    second = IMAGE if IMAGE in feats else ENV_STATE
    if second not in feats:
        raise LeRobotError(
            f"{root}: ACT needs an image or an environment state; export with --env-state"
        )
    options = {"chunk_size": 1, "n_action_steps": 1, "use_vae": False, **act_options}
    cfg = ACTConfig(
        input_features={k: feats[k] for k in (STATE, second)},
        output_features={k: f for k, f in feats.items() if f.type is FeatureType.ACTION},
        pretrained_backbone_weights=None,
        device="cpu",
        **options,
    )
    policy = ACTPolicy(cfg)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, drop_last=True)
    if len(loader) == 0:
        raise LeRobotError(f"{root}: fewer frames ({ds.num_frames}) than one batch ({batch_size})")
    losses: list[float] = []
    while len(losses) < steps:
        for batch in loader:
            batch = {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}
            a = batch[ACTION].float()
            batch[ACTION] = a.reshape(a.shape[0], 1, -1)
            batch["action_is_pad"] = torch.zeros(a.shape[0], 1, dtype=torch.bool)
            loss, _ = policy.forward(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if len(losses) == steps:
                break
    return losses


def _summary_line(s: ExportSummary) -> str:
    img = "with images" if s.images else f"no images ({s.image_note})"
    return (f"{s.out}: {s.episodes} episodes, {s.frames} frames, {img}, fps {s.fps}, "
            f"{len(s.tasks)} task string(s)")  # fmt: skip
