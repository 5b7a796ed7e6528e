"""Configs to and from JSON and ``path=value`` command-line overrides, by field annotation.

An override's path is resolved in :class:`RunConfig` first and in :class:`AgentConfig`
otherwise (``task.NAME`` is a task option); the value is converted by the field's annotation
and the dataclass' own checks run on the result. Any problem raises :class:`ConfigError`
naming the field.
"""

from __future__ import annotations

import ast
import inspect
import json
import textwrap
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import fields, is_dataclass, replace
from functools import cache
from typing import Any, Literal, get_args, get_origin

from hdtsil.buffer.schedules import (
    ConstantSchedule,
    ExploitSchedule,
    LinearSchedule,
    schedule_from_dict,
)
from hdtsil.config.scalars import parse_scalar
from hdtsil.config.schema import ConfigError, RunConfig
from hdtsil.state.rundir import PROVENANCE_KEY


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_union(tp: Any) -> bool:
    return get_origin(tp) in (typing.Union, types.UnionType)


def convert(raw: Any, tp: Any, name: str) -> Any:
    """Convert ``raw`` (a string from the command line, or JSON data) to annotation ``tp``."""
    if tp is Any:
        return raw
    if tp is ExploitSchedule:
        return parse_schedule(raw, name)
    origin = get_origin(tp)
    if _is_union(tp):
        args = get_args(tp)
        if type(None) in args and (
            raw is None or (isinstance(raw, str) and raw.lower() in ("none", "null"))
        ):
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert(raw, arg, name)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{name}: {raw!r} fits none of {tp}")
    if origin is Literal:
        options = get_args(tp)
        for opt in options:
            if raw == opt or (isinstance(raw, str) and str(opt) == raw):
                return opt
        raise ConfigError(f"{name} must be one of {list(options)}, got {raw!r}")
    if origin is dict:
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{name} must be a mapping, got {raw!r}")
        return dict(raw)
    if origin in (tuple, list):
        args = get_args(tp)
        items = raw
        if isinstance(raw, str):
            text = raw.strip().strip("()[]")
            items = [s.strip() for s in text.split(",") if s.strip()] if text else []
        if not isinstance(items, list | tuple):
            raise ConfigError(f"{name} must be a sequence, got {raw!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            values = [convert(v, args[0], f"{name}[{i}]") for i, v in enumerate(items)]
        elif args:
            if len(items) != len(args):
                raise ConfigError(f"{name} needs {len(args)} values, got {raw!r}")
            values = [
                convert(v, a, f"{name}[{i}]")
                for i, (v, a) in enumerate(zip(items, args, strict=True))
            ]
        else:
            values = list(items)
        return tuple(values) if origin is tuple else values
    if tp in (bool, int, float, str):
        return parse_scalar(raw, tp, name, ConfigError)
    if is_dataclass(tp):
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{name} is a section ({tp.__name__}); set one of its fields")
        return from_dict(tp, raw, prefix=name)
    raise ConfigError(f"{name}: unsupported field type {tp}")


def parse_schedule(raw: Any, name: str = "schedule") -> ExploitSchedule:
    """An exploitation schedule from ``linear:END``, ``constant:P`` or their JSON dicts."""
    if isinstance(raw, LinearSchedule | ConstantSchedule):
        return raw
    try:
        if isinstance(raw, Mapping):
            return schedule_from_dict(dict(raw))
        if isinstance(raw, str):
            kind, _, arg = raw.partition(":")
            kind = kind.strip().lower()
            if kind == "linear":
                return LinearSchedule(float(arg)) if arg else LinearSchedule()
            if kind == "constant":
                return ConstantSchedule(float(arg)) if arg else ConstantSchedule()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: {exc}") from None
    raise ConfigError(
        f"{name} must be linear:END (p reaches 1 at progress END) or constant:P, got {raw!r}"
    )


def _construct(cls: type, values: Mapping[str, Any], prefix: str) -> Any:
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        where = f" ({prefix})" if prefix else ""
        raise ConfigError(f"{cls.__name__}{where}: {exc}") from exc


def from_dict(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    """Build dataclass ``cls`` from nested JSON-like data; unknown keys are errors."""
    custom = getattr(cls, "from_dict", None)
    if callable(custom):  # e.g. BufferConfig, which knows how to read its schedule
        try:
            return custom(dict(data))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{prefix or cls.__name__}: {exc}") from None
    upgrade = getattr(cls, "upgrade_dict", None)
    if callable(upgrade):  # a section written by an earlier version, read as this one reads it
        data = upgrade(data)
    hints = _hints(cls)
    names = {f.name for f in fields(cls) if f.init}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(
            f"{prefix or cls.__name__}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}"
        )
    values = {k: convert(v, hints[k], f"{prefix}.{k}" if prefix else k) for k, v in data.items()}
    return _construct(cls, values, prefix)


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready nested dict of a dataclass config (tuples become lists)."""
    return json.loads(json.dumps(_plain(cfg)))


RESUMABLE = frozenset(
    {
        "total_steps",
        "checkpoint_every",
        "snapshot_every",
        "log_every",
        "tensorboard",
        "progress",
        "torch_threads",
        "tune_allocator",
        "device",
        "collector_backend",
        "collector_restarts",
        "ray_address",
        "agent.net.cnn_dtype",
    }
)
"""Dotted :class:`RunConfig` fields a resume may change: how the run runs, not what it learns."""


def changed_fields(a: Any, b: Any) -> set[str]:
    """Dotted names of the leaf fields where two configs of the same type differ."""
    da, db = to_dict(a), to_dict(b)

    def walk(x: object, y: object, prefix: str) -> set[str]:
        if isinstance(x, dict) and isinstance(y, dict):
            out: set[str] = set()
            for k in x.keys() | y.keys():
                out |= walk(x.get(k), y.get(k), f"{prefix}{k}.")
            return out
        return set() if x == y else {prefix.rstrip(".")}

    return walk(da, db, "")


def _plain(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        custom = getattr(value, "to_dict", None)
        if callable(custom):
            return custom()
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value) if f.init}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def save_json(cfg: RunConfig, provenance: Mapping[str, Any] | None = None) -> str:
    """The text of ``config.json``; ``provenance`` (which code wrote it,
    :func:`hdtsil.state.rundir.provenance`) is added as a last top-level key."""
    data = to_dict(cfg)
    if provenance is not None:
        data[PROVENANCE_KEY] = dict(provenance)
    return json.dumps(data, indent=2, sort_keys=False) + "\n"


def load_json(text: str, source: str = "config.json") -> RunConfig:
    """Parse ``config.json`` text into a RunConfig, naming ``source`` in errors; its
    provenance, if any, is not part of the config and is ignored."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{source}, line {exc.lineno}: not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a JSON object")
    data.pop(PROVENANCE_KEY, None)
    try:
        return from_dict(RunConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _resolve(cfg: RunConfig, path: list[str]) -> list[str]:
    """The full path from RunConfig: a first component not in RunConfig is looked up in agent;
    ``task.NAME`` is the task option NAME (``task_options``)."""
    if path[0] == "task" and len(path) > 1:
        return ["task_options", *path[1:]]
    run_fields = {f.name for f in fields(RunConfig)}
    if path[0] in run_fields:
        return path
    return ["agent", *path]


def _set(obj: Any, path: list[str], raw: str, full: str) -> Any:
    if isinstance(obj, RunConfig) and path[0] == "task_options" and len(path) > 1:
        if len(path) != 2:
            raise ConfigError(f"{full}: a task option is one name (task.NAME=VALUE)")
        # Checked and converted by the task itself (tasks.TaskSpec.check_options), which
        # knows its options; the raw text is kept until then.
        return replace(obj, task_options={**obj.task_options, path[1]: raw})
    if not is_dataclass(obj):
        raise ConfigError(f"{full}: {'.'.join(path)} is not a section")
    names = {f.name for f in fields(obj) if f.init}
    head = path[0]
    if head not in names:
        raise ConfigError(
            f"{full}: {type(obj).__name__} has no field {head!r}; known: {sorted(names)}"
        )
    if len(path) == 1:
        value = convert(raw, _hints(type(obj))[head], full)
    else:
        value = _set(getattr(obj, head), path[1:], raw, full)
    try:
        return replace(obj, **{head: value})
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{full}: {exc}") from exc


def parse_override(text: str) -> tuple[str, str]:
    """Split ``path=value``; the path is dotted field names."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like path=value (e.g. ppo.lr=1e-4)")
    path, value = text.split("=", 1)
    path = path.strip().removeprefix("--")
    if not path or any(not part.isidentifier() for part in path.split(".")):
        raise ConfigError(f"override {text!r}: {path!r} is not a dotted field path")
    return path, value.strip()


def apply_overrides(cfg: RunConfig, overrides: Iterable[str | tuple[str, str]]) -> RunConfig:
    """Apply ``path=value`` overrides in order (see the module docstring)."""
    for item in overrides:
        path, raw = parse_override(item) if isinstance(item, str) else item
        parts = _resolve(cfg, path.split("."))
        cfg = _set(cfg, parts, raw, ".".join(parts))
    return cfg


def leaf_fields(cls: type = RunConfig, prefix: str = "") -> list[tuple[str, Any, str]]:
    """Every settable leaf as (dotted path, annotation, one-line docstring), for CLIs and docs."""
    out: list[tuple[str, Any, str]] = []
    hints = _hints(cls)
    docs = field_docs(cls)
    for f in fields(cls):
        if not f.init:
            continue
        path = f"{prefix}{f.name}"
        tp = hints[f.name]
        if is_dataclass(tp):
            out.extend(leaf_fields(tp, path + "."))
        else:
            out.append((path, tp, docs.get(f.name, "")))
    return out


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal after each field)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    tree = ast.parse(source)
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs
