"""Run configuration: :class:`TrainConfig`, ``key=value`` overrides, ``config.yaml`` and the agent
it describes.

Overrides on the command line are split three ways: ``env.KEY=VALUE`` goes to the environment
(:class:`kerb.envs.core.TaskConfig` keywords), a key naming a :class:`TrainConfig` field goes to
the loop, and everything else is handed, still as strings, to the agent registry.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass, replace
from enum import Enum
from functools import cache
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

import gymnasium as gym
import numpy as np
import yaml

from kerb.agents.base import Agent
from kerb.fileio import atomic_write_text
from kerb.sim.layouts import HELD_OUT_TRACK

CONFIG_FILE = "config.yaml"
ENV_PREFIX = "env."

DEFAULT_STEPS: dict[str, dict[str, int]] = {
    "dqn": {
        "kerb/LaneKeeping-v0": 780_000,
        "kerb/LaneKeepingPixels-v0": 500_000,
        "kerb/Traffic-v0": 500_000,
        "kerb/LaneKeepingFlicker-v0": 500_000,
    },
    "drqn": {
        "kerb/LaneKeeping-v0": 400_000,
        "kerb/LaneKeepingPixels-v0": 400_000,
        "kerb/Traffic-v0": 400_000,
        "kerb/LaneKeepingFlicker-v0": 400_000,
    },
    "darqn": {
        "kerb/LaneKeeping-v0": 400_000,
        "kerb/LaneKeepingPixels-v0": 400_000,
        "kerb/Traffic-v0": 400_000,
        "kerb/LaneKeepingFlicker-v0": 400_000,
    },
    "dagger": {
        "kerb/LaneKeeping-v0": 160_000,
        "kerb/LaneKeepingPixels-v0": 160_000,
        "kerb/Traffic-v0": 160_000,
        "kerb/LaneKeepingFlicker-v0": 160_000,
    },
    "bc": {
        "kerb/LaneKeeping-v0": 160_000,
        "kerb/LaneKeepingPixels-v0": 160_000,
        "kerb/Traffic-v0": 160_000,
        "kerb/LaneKeepingFlicker-v0": 160_000,
    },
    "ddac": {
        "kerb/LaneKeeping-v0": 450_000,
        "kerb/LaneKeepingPixels-v0": 400_000,
        "kerb/Traffic-v0": 400_000,
        "kerb/LaneKeepingFlicker-v0": 400_000,
    },
}
"""Default training budget [env steps] of ``kerb train`` without ``--steps``, per algorithm and
env id: for lane keeping the budgets of the measured benchmarks (README, "Learning to drive")."""


class ConfigError(ValueError):
    """A malformed override, an unknown key or an unreadable ``config.yaml``."""


@dataclass(frozen=True)
class TrainConfig:
    """What the training loop does (the agent's own options live in its config)."""

    algo: str
    """Algorithm name of the agent registry (``kerb train --algo``)."""
    env_id: str = "kerb/LaneKeeping-v0"
    """Gymnasium id of the kerb environment to train on."""
    steps: int = 100_000
    """Training budget in environment steps, summed over sub-environments."""
    seed: int = 0
    """Seed of the environments, the agent and the global random generators."""
    num_envs: int = 1
    """Sub-environments stepped together by the vector env."""
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    """Environment keywords (``env.KEY=VALUE`` overrides) as sorted (key, value) pairs."""
    eval_every: int = 10_000
    """Evaluate every this many env steps and at the end (0: never)."""
    eval_episodes: int = 1
    """Deterministic episodes per evaluation."""
    eval_track: str = HELD_OUT_TRACK
    """Track of the evaluations (default: the held-out built-in layout)."""
    eval_max_laps: int = 3
    """Laps after which an evaluation episode ends."""
    keep_best: bool = False
    """Keep ``checkpoints/best``: the agent of the best evaluation so far (most laps, then the
    highest return). Evaluate on a validation track then, not on a held-out one."""
    checkpoint_every: int = 0
    """Checkpoint every this many env steps (0: by wall time only)."""
    checkpoint_every_s: float = 60.0
    """Checkpoint when this much wall time has passed since the last one [s] (0: never)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk (the oldest are removed)."""
    log_every: int = 1_000
    """Write loss means and throughput every this many env steps."""
    time_limit_s: float = 0.0
    """Stop (with a final evaluation and checkpoint) after this much training wall time [s],
    counted over resumed sessions too (0: no limit, only ``steps``)."""
    torch_threads: int = 1
    """``torch.set_num_threads`` for the run (0: leave torch's default)."""

    def __post_init__(self) -> None:
        checks = {
            "steps": self.steps >= 1,
            "num_envs": self.num_envs >= 1,
            "eval_every": self.eval_every >= 0,
            "eval_episodes": self.eval_episodes >= 1,
            "eval_max_laps": self.eval_max_laps >= 1,
            "checkpoint_every": self.checkpoint_every >= 0,
            "checkpoint_every_s": math.isfinite(self.checkpoint_every_s)
            and self.checkpoint_every_s >= 0,
            "keep_checkpoints": self.keep_checkpoints >= 1,
            "log_every": self.log_every >= 1,
            "torch_threads": self.torch_threads >= 0,
            "time_limit_s": math.isfinite(self.time_limit_s) and self.time_limit_s >= 0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            values = ", ".join(f"{n}={getattr(self, n)!r}" for n in bad)
            raise ConfigError(f"invalid train config value(s): {values}")
        if not self.algo:
            raise ConfigError("algo must be a non-empty algorithm name")

    @property
    def env_options(self) -> dict[str, Any]:
        """``env_kwargs`` as a dict (the keywords of ``kerb.make_vec``)."""
        return dict(self.env_kwargs)


TRAIN_KEYS = frozenset(f.name for f in fields(TrainConfig)) - {"env_kwargs"}
"""Override keys that go to :class:`TrainConfig`."""


# --- values -------------------------------------------------------------------------------


@cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _is_union(hint: Any) -> bool:
    return get_origin(hint) in (Union, types.UnionType)


_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}
_NONE = {"none", "null", "~"}


def parse_value(text: str, hint: Any) -> Any:
    """``text`` from a ``key=value`` override as a value of type ``hint`` (ValueError if not)."""
    if _is_union(hint):
        args = get_args(hint)
        if type(None) in args and text.strip().lower() in _NONE:
            return None
        errors = []
        for arg in sorted((a for a in args if a is not type(None)), key=lambda a: a is str):
            try:
                return parse_value(text, arg)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError("; ".join(errors))
    if hint is bool:
        low = text.strip().lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ValueError(f"expected true or false, got {text!r}")
    if hint is int:
        try:
            return int(text.replace("_", ""))
        except ValueError:
            as_float = float(text)
            if as_float.is_integer():
                return int(as_float)
            raise ValueError(f"expected an integer, got {text!r}") from None
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"expected a number, got {text!r}") from None
    if hint is str:
        return text
    try:
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ValueError(f"cannot read {text!r} as YAML: {err}") from None
    return coerce(loaded, hint)


def coerce(obj: Any, hint: Any) -> Any:
    """A YAML-loaded ``obj`` checked against and converted to type ``hint`` (lists become
    tuples, a mapping becomes (key, value) pairs where pairs are expected)."""
    if hint is Any:
        return _freeze(obj)
    if _is_union(hint):
        args = get_args(hint)
        if obj is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return coerce(obj, arg)
            except ValueError as err:
                errors.append(str(err))
        raise ValueError("; ".join(errors))
    origin = get_origin(hint)
    if origin in (tuple, list, Sequence):
        args = get_args(hint)
        if isinstance(obj, Mapping):
            obj = list(obj.items())
        if isinstance(obj, str) or not isinstance(obj, Sequence):
            raise ValueError(f"expected a list, got {obj!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            items = tuple(coerce(x, args[0]) for x in obj)
        elif args:
            if len(args) != len(obj):
                raise ValueError(f"expected {len(args)} items, got {obj!r}")
            items = tuple(coerce(x, a) for x, a in zip(obj, args, strict=True))
        else:
            items = tuple(_freeze(x) for x in obj)
        return items if origin is not list else list(items)
    if hint is bool:
        if isinstance(obj, bool):
            return obj
        raise ValueError(f"expected true or false, got {obj!r}")
    if hint is int:
        if isinstance(obj, int) and not isinstance(obj, bool):
            return obj
        if isinstance(obj, float) and obj.is_integer():
            return int(obj)
        raise ValueError(f"expected an integer, got {obj!r}")
    if hint is float:
        if isinstance(obj, int | float) and not isinstance(obj, bool):
            return float(obj)
        raise ValueError(f"expected a number, got {obj!r}")
    if hint is str:
        if isinstance(obj, str):
            return obj
        if isinstance(obj, int | float) and not isinstance(obj, bool):
            return str(obj)
        raise ValueError(f"expected a string, got {obj!r}")
    return _freeze(obj)


def _freeze(obj: Any) -> Any:
    if isinstance(obj, list | tuple):
        return tuple(_freeze(x) for x in obj)
    if isinstance(obj, Mapping):
        return tuple((str(k), _freeze(v)) for k, v in obj.items())
    return obj


def to_plain(obj: Any) -> Any:
    """``obj`` (dataclasses, tuples, enums, paths, numpy scalars) as plain YAML/JSON data."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_plain(x) for x in obj]
    if isinstance(obj, Enum):
        return to_plain(obj.value)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise ConfigError(f"cannot write {type(obj).__name__} value {obj!r} to {CONFIG_FILE}")


# --- environment keywords -----------------------------------------------------------------


def _task_config_cls() -> type:
    from kerb.envs.core import TaskConfig

    return TaskConfig


def env_spec_kwargs(env_id: str) -> dict[str, Any]:
    """The keywords a registered kerb env id fixes (e.g. ``pixels=True``)."""
    import kerb  # noqa: F401  (registers the ids)

    try:
        spec = gym.spec(env_id)
    except gym.error.Error as err:
        kerb_ids = sorted(i for i in gym.registry if i.startswith("kerb/"))
        raise ConfigError(f"unknown env id {env_id!r}; kerb ids: {', '.join(kerb_ids)}") from err
    if not spec.id.startswith("kerb/"):
        raise ConfigError(f"kerb trains on kerb envs only, got {env_id!r}")
    return dict(spec.kwargs)


def check_env_kwargs(env_id: str, env_kwargs: Mapping[str, Any]) -> None:
    """Raise ConfigError naming unknown or malformed env keywords of ``env_id`` (a one-env
    vector env is built to check them all, the track included)."""
    import kerb
    from kerb.sim.track import TrackError

    merged = {**env_spec_kwargs(env_id), **env_kwargs}
    try:
        _task_config_cls().from_kwargs(**merged)
        kerb.make_vec(env_id, 1, **env_kwargs).close()
    except (TypeError, ValueError, TrackError) as err:
        raise ConfigError(f"env options of {env_id}: {err}") from None


def parse_env_value(key: str, text: str) -> Any:
    """The value of an ``env.KEY=VALUE`` override, typed by the env option ``key``."""
    cls = _task_config_cls()
    hints = _hints(cls)
    if key not in hints:
        raise ConfigError(
            f"unknown env option {key!r} (in env.{key}=...); "
            f"env options: {', '.join(sorted(hints))}"
        )
    try:
        return parse_value(text, hints[key])
    except ValueError as err:
        raise ConfigError(f"env.{key}={text}: {err}") from None


# --- overrides ----------------------------------------------------------------------------


def split_overrides(
    pairs: Sequence[str],
) -> tuple[dict[str, Any], dict[str, Any], dict[str, str]]:
    """Split ``key=value`` strings into (train fields, env keywords, agent overrides).

    Train fields and env keywords come back typed; agent overrides stay strings for the agent
    registry to parse. A key given twice, a missing ``=`` or an unknown env option is an error.
    """
    train: dict[str, Any] = {}
    env: dict[str, Any] = {}
    agent: dict[str, str] = {}
    seen: set[str] = set()
    hints = _hints(TrainConfig)
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {pair!r} is not of the form key=value")
        if key in seen:
            raise ConfigError(f"override key {key!r} is given twice")
        seen.add(key)
        if key.startswith(ENV_PREFIX):
            name = key[len(ENV_PREFIX) :]
            env[name] = parse_env_value(name, text)
        elif key == "env_kwargs":
            raise ConfigError("set env options one by one with env.KEY=VALUE, not env_kwargs=")
        elif key in TRAIN_KEYS:
            try:
                train[key] = parse_value(text, hints[key])
            except ValueError as err:
                raise ConfigError(f"{key}={text}: {err}") from None
        else:
            agent[key] = text
    return train, env, agent


def make_train_config(
    algo: str, env_id: str, train: Mapping[str, Any], env: Mapping[str, Any]
) -> TrainConfig:
    """A checked :class:`TrainConfig` from typed train fields and env keywords."""
    check_env_kwargs(env_id, env)
    fields_ = {"algo": algo, "env_id": env_id, **train}
    fields_["env_kwargs"] = tuple(sorted(env.items()))
    try:
        return TrainConfig(**fields_)
    except TypeError as err:
        raise ConfigError(str(err)) from None


def default_steps(algo: str, env_id: str) -> int:
    """The default budget of ``algo`` on ``env_id`` (``DEFAULT_STEPS``), or ConfigError."""
    table = DEFAULT_STEPS.get(algo, {})
    if env_id not in table:
        raise ConfigError(f"no default step budget for --algo {algo} on {env_id}; pass --steps N")
    return table[env_id]


# --- config.yaml --------------------------------------------------------------------------


@dataclass(frozen=True)
class RunConfig:
    """What ``config.yaml`` holds."""

    train: TrainConfig
    """The loop's config."""
    agent_overrides: dict[str, str]
    """The agent overrides as given (the registry rebuilds the agent config from them)."""
    agent: dict[str, Any]
    """The agent config the overrides gave, as plain data (for reading and for checks)."""


def write_run_config(
    run_dir: str | Path,
    cfg: TrainConfig,
    agent_overrides: Mapping[str, str],
    agent_config: Any,
) -> Path:
    """Write ``config.yaml`` (train config + agent config as plain YAML) atomically."""
    import kerb

    train = to_plain(cfg)
    train["env_kwargs"] = {k: to_plain(v) for k, v in cfg.env_kwargs}
    doc = {
        "kerb_version": kerb.__version__,
        "train": train,
        "agent_overrides": dict(agent_overrides),
        "agent": to_plain(agent_config) if agent_config is not None else {},
    }
    text = "# kerb run: kerb train --resume DIR, kerb eval DIR and kerb render DIR read this.\n"
    text += yaml.safe_dump(doc, sort_keys=False, default_flow_style=False)
    return atomic_write_text(Path(run_dir) / CONFIG_FILE, text)


def read_run_config(run_dir: str | Path) -> RunConfig:
    """Read ``config.yaml`` of a run directory (FileNotFoundError / ConfigError if unusable)."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: {run_dir} is not a kerb run directory")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path} is not valid YAML: {err}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("train"), dict):
        raise ConfigError(f"{path} has no 'train' section")
    raw = dict(doc["train"])
    hints = _hints(TrainConfig)
    names = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise ConfigError(f"{path}: unknown train key(s) {', '.join(unknown)}")
    env_raw = raw.pop("env_kwargs", None) or {}
    if not isinstance(env_raw, dict):
        raise ConfigError(f"{path}: train.env_kwargs must be a mapping, got {env_raw!r}")
    typed: dict[str, Any] = {}
    try:
        for key, value in raw.items():
            typed[key] = coerce(value, hints[key])
        env_hints = _hints(_task_config_cls())
        env = {
            k: coerce(v, env_hints[k]) if k in env_hints else _freeze(v) for k, v in env_raw.items()
        }
    except ValueError as err:
        raise ConfigError(f"{path}: {err}") from None
    if "algo" not in typed:
        raise ConfigError(f"{path}: train.algo is missing")
    try:
        cfg = make_train_config(typed.pop("algo"), typed.pop("env_id", "kerb/LaneKeeping-v0"),
                                typed, env)  # fmt: skip
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    overrides = doc.get("agent_overrides") or {}
    agent = doc.get("agent") or {}
    if not isinstance(overrides, dict) or not isinstance(agent, dict):
        raise ConfigError(f"{path}: agent_overrides and agent must be mappings")
    return RunConfig(cfg, {str(k): str(v) for k, v in overrides.items()}, agent)


def with_steps(cfg: TrainConfig, steps: int) -> TrainConfig:
    """``cfg`` with another step budget."""
    return replace(cfg, steps=steps)


# --- agents -------------------------------------------------------------------------------

AgentFactory = Callable[[str, gym.Space, gym.Space, int, dict[str, str]], Agent]
"""Builds an agent: (algo, single obs space, single action space, num_envs, overrides) -> agent.
The default is :func:`kerb.agents.registry.make_agent`."""


def registry_factory(
    algo: str,
    obs_space: gym.Space,
    action_space: gym.Space,
    num_envs: int,
    overrides: dict[str, str],
) -> Agent:
    """:func:`kerb.agents.registry.make_agent` (imported on first use)."""
    from kerb.agents.registry import make_agent

    return make_agent(algo, obs_space, action_space, num_envs, overrides)


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's global and torch's global random generators."""
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (code that still draws from the global)
    torch.manual_seed(seed)


def _registry_seed_field(algo: str) -> bool:
    from kerb.agents.registry import ALGOS

    entry = ALGOS.get(algo)
    return entry is not None and "seed" in {f.name for f in fields(entry[0])}


def build_agent(
    cfg: TrainConfig,
    overrides: Mapping[str, str],
    obs_space: gym.Space,
    action_space: gym.Space,
    num_envs: int,
    factory: AgentFactory | None = None,
) -> Agent:
    """The agent a run describes. The global generators are seeded from ``cfg.seed`` first, and
    a registry agent whose config has a ``seed`` field gets ``cfg.seed`` unless overridden."""
    opts = dict(overrides)
    seed_everything(cfg.seed)
    if factory is None and "seed" not in opts and _registry_seed_field(cfg.algo):
        opts["seed"] = str(cfg.seed)
    agent = (factory or registry_factory)(cfg.algo, obs_space, action_space, num_envs, opts)
    if not isinstance(agent, Agent):
        raise ConfigError(f"{cfg.algo!r} built a {type(agent).__name__}, not a kerb Agent")
    return agent


def action_tiling(agent: Agent) -> Any:
    """The :class:`~kerb.envs.actions.ActionTiling` of a discrete agent (its config's
    ``tiling`` or the default)."""
    from kerb.envs.actions import ActionTiling

    tiling = getattr(agent.config, "tiling", None)
    return tiling if tiling is not None else ActionTiling()


def saved_agent_overrides(run: RunConfig) -> dict[str, Any]:
    """Overrides that rebuild a saved run's agent config as it was: every field saved in
    ``config.yaml`` (so a later change of kerb's defaults leaves the run's agent unchanged);
    the run's own overrides when it saved no agent config."""
    return dict(run.agent) if run.agent else dict(run.agent_overrides)


def check_agent_config(run: RunConfig, agent: Agent, path: str | Path) -> None:
    """ConfigError when the agent the overrides build now differs from the one saved. A field
    the saved config lacks (added to kerb after the run was written) must hold its default."""
    if not run.agent:
        return
    now = to_plain(agent.config) if agent.config is not None else {}
    defaults = to_plain(type(agent.config)()) if agent.config is not None else {}
    diffs = [
        f"{k}: saved {run.agent.get(k, '(absent)')!r}, now {now.get(k)!r}"
        for k in sorted(set(now) | set(run.agent))
        if run.agent.get(k, defaults.get(k)) != now.get(k)
    ]
    if diffs:
        raise ConfigError(
            f"{Path(path) / CONFIG_FILE}: the agent config rebuilt from agent_overrides differs "
            f"from the saved one ({'; '.join(diffs)})"
        )
