"""Run configuration: :class:`TrainConfig` (the loop), the env's keywords and the agent's
config, from ``key=value`` overrides, and ``config.yaml``.

Every value goes through the one parser of :mod:`kerb.typed_config`. Overrides are split
three ways: ``env.KEY=VALUE`` goes to the environment (:class:`kerb.envs.core.TaskConfig`
fields), a key naming a :class:`TrainConfig` field to the loop, and every other key to the
agent's config class, which ``--algo`` fixes. ``config.yaml`` holds all three as typed plain
data and reads back to equal configs.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml

from kerb.agents.base import Agent
from kerb.errors import ConfigError, RunDirError
from kerb.fileio import atomic_write_text
from kerb.sim.layouts import HELD_OUT_TRACK
from kerb.typed_config import (
    build,
    field_types,
    split_pairs,
    to_plain,
    typed_overrides,
    validate,
)

__all__ = [
    "CONFIG_FILE",
    "ConfigError",
    "RunConfig",
    "TrainConfig",
    "action_tiling",
    "build_agent",
    "make_agent_config",
    "make_run_config",
    "make_train_config",
    "read_run_config",
    "seed_everything",
    "split_overrides",
    "to_plain",
    "with_steps",
    "write_run_config",
]

CONFIG_FILE = "config.yaml"
ENV_PREFIX = "env."
CONFIG_FORMAT = 3
"""Layout of ``config.yaml``: 2 holds the agent's whole typed config (``agent``); files
without ``config_format`` (kerb 0.1.0) held its overrides as strings beside it; 3 adds
``attention_coords`` (networks of format 2 had no coordinate channels)."""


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
    """Keep ``checkpoints/best``: the agent of the best evaluation so far (most laps, then
    ``best_by``). Evaluate on a validation track then, not on a held-out one."""
    best_by: str = "return"
    """What ranks evaluations with the same laps: ``return`` (the highest mean return) or
    ``speed`` (the fewest off-track episodes, then the highest mean speed, a speed over the
    env's ``speed_limit_kmh`` counting as far below it as it is over). Over a fixed distance
    the lane-keeping return hardly depends on speed, so ``return`` can keep a slow policy."""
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
            raise ConfigError(f"out of range: {values}")
        if self.best_by not in BEST_BY:
            raise ConfigError(f"best_by must be one of {', '.join(BEST_BY)}, got {self.best_by!r}")
        if not self.algo:
            raise ConfigError("algo must be a non-empty algorithm name")

    @property
    def env_options(self) -> dict[str, Any]:
        """``env_kwargs`` as a dict (the keywords of ``kerb.make_vec``)."""
        return dict(self.env_kwargs)


BEST_BY = ("return", "speed")
"""The rankings of evaluations ``best_by`` offers."""

TRAIN_KEYS = frozenset(f.name for f in fields(TrainConfig)) - {"env_kwargs", "algo", "env_id"}
"""Override keys that go to :class:`TrainConfig`."""


# --- environment keywords -----------------------------------------------------------------


def _task_config_cls() -> type:
    from kerb.envs.core import TaskConfig

    return TaskConfig


def kerb_env_ids() -> list[str]:
    """The registered kerb env ids."""
    import kerb  # noqa: F401  (registers the ids)

    return sorted(i for i in gym.registry if i.startswith("kerb/"))


def env_spec_kwargs(env_id: str) -> dict[str, Any]:
    """The keywords a registered kerb env id fixes (e.g. ``pixels=True``); ConfigError naming
    the registered ids for an unknown one."""
    ids = kerb_env_ids()
    if env_id not in ids:
        raise ConfigError(f"unknown env id {env_id!r}; the kerb env ids: {', '.join(ids)}")
    return dict(gym.spec(env_id).kwargs)


def typed_env_kwargs(
    env_id: str, env: Mapping[str, Any], base: Mapping[str, Any] | None = None
) -> tuple[dict[str, Any], list[str]]:
    """``env.KEY`` overrides (texts or values) over ``base`` ones, typed as the env's fields and
    checked together with the keywords ``env_id`` fixes, and the notes on settings they forced
    (:meth:`kerb.envs.core.TaskConfig.implied`: applied unless ``env`` sets them otherwise).
    A one-env vector env is built to check the track too."""
    import kerb
    from kerb.sim.track import TrackError

    cls = _task_config_cls()
    spec = to_plain(env_spec_kwargs(env_id))
    base_values = typed_overrides(cls, base or {}, "env")
    user = typed_overrides(cls, env, "env")
    task, notes = build(cls, env, base={**spec, **base_values}, where=f"env ({env_id})")
    forced = {note.split("=", 1)[0] for note in notes}
    keys = set(base_values) | set(user) | forced
    typed = {k: getattr(task, k) for k in sorted(keys)}
    try:
        kerb.make_vec(env_id, max(1, task.tracks_at_once) * task.learnt_cars, **typed).close()
    except (TypeError, ValueError, TrackError) as err:
        raise ConfigError(f"env options of {env_id}: {err}") from None
    return typed, notes


# --- overrides ----------------------------------------------------------------------------


def split_overrides(
    pairs: Sequence[str] | Mapping[str, str],
) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """Split ``key=value`` strings into (train, env, agent) texts, each still a string for
    the typing step that knows its class. A key given twice or a missing ``=`` is an error."""
    texts = dict(pairs) if isinstance(pairs, Mapping) else split_pairs(pairs)
    train: dict[str, str] = {}
    env: dict[str, str] = {}
    agent: dict[str, str] = {}
    for key, text in texts.items():
        if key.startswith(ENV_PREFIX):
            env[key[len(ENV_PREFIX) :]] = text
        elif key in ("env_kwargs", "env_id", "algo"):
            hint = {"env_kwargs": "env.KEY=VALUE", "env_id": "--env", "algo": "--algo"}[key]
            raise ConfigError(f"set {key} with {hint}, not {key}=")
        elif key in TRAIN_KEYS:
            train[key] = text
        else:
            agent[key] = text
    return train, env, agent


def make_train_config(
    algo: str,
    env_id: str,
    train: Mapping[str, Any],
    env: Mapping[str, Any],
    env_base: Mapping[str, Any] | None = None,
) -> TrainConfig:
    """A checked :class:`TrainConfig` from train fields and env keywords (over ``env_base``
    ones, see :func:`typed_env_kwargs`), each given as text (``"8"``) or as a value (``8``);
    the settings they forced are said on stderr."""
    cfg, notes = _train_config(algo, env_id, train, env, env_base)
    for note in notes:
        print(f"kerb: {note}", file=sys.stderr)
    return cfg


def _train_config(
    algo: str,
    env_id: str,
    train: Mapping[str, Any],
    env: Mapping[str, Any],
    env_base: Mapping[str, Any] | None,
) -> tuple[TrainConfig, list[str]]:
    env_kwargs, notes = typed_env_kwargs(env_id, env, env_base)
    unknown = sorted(set(train) - TRAIN_KEYS)
    if unknown:
        raise ConfigError(
            f"unknown train option(s) {', '.join(unknown)}; "
            f"options: {', '.join(sorted(TRAIN_KEYS))}"
        )
    plain = typed_overrides(TrainConfig, train, "train")
    plain.update(
        algo=algo,
        env_id=env_id,
        env_kwargs=[[k, to_plain(v)] for k, v in sorted(env_kwargs.items())],
    )
    cfg = validate(TrainConfig, plain, "train")
    notes += _fit_tracks_at_once(env_id, env_kwargs, cfg.num_envs, user_set="tracks_at_once" in env)
    # The env values keep the types the env's fields gave them (tuples, not lists).
    return replace(cfg, env_kwargs=tuple(sorted(env_kwargs.items()))), notes


def _fit_tracks_at_once(
    env_id: str, env_kwargs: dict[str, Any], num_envs: int, *, user_set: bool
) -> list[str]:
    """Fewer circuits at once where a tuned ``tracks_at_once`` exceeds the groups of learnt
    cars that ``num_envs`` makes (each circuit needs one): set in ``env_kwargs`` and said, or a
    ConfigError when the user asked for that many."""
    k = int(env_kwargs.get("tracks_at_once", 1))
    cls = _task_config_cls()
    cars = cls.from_kwargs(**{**env_spec_kwargs(env_id), **env_kwargs}).learnt_cars
    groups = max(1, num_envs // cars)
    if k <= groups:
        return []
    if user_set:
        raise ConfigError(
            f"env.tracks_at_once={k} needs num_envs of at least {k * cars} (one group of "
            f"{cars} learnt car(s) per circuit), got num_envs={num_envs}"
        )
    env_kwargs["tracks_at_once"] = groups
    return [f"tracks_at_once={groups}: num_envs={num_envs} drives at most {groups} circuit(s)"]


def with_steps(cfg: TrainConfig, steps: int) -> TrainConfig:
    """``cfg`` with another step budget."""
    return replace(cfg, steps=steps)


# --- agents -------------------------------------------------------------------------------


def agent_config_class(algo: str) -> type:
    """The config class of ``algo`` (ConfigError naming the known algorithms)."""
    from kerb.agents.registry import config_class

    return config_class(algo)


def make_agent_config(
    algo: str,
    overrides: Mapping[str, Any] | None = None,
    *,
    base: Mapping[str, Any] | None = None,
    train: TrainConfig | None = None,
) -> tuple[Any, list[str]]:
    """The agent config of ``algo``: its defaults, then ``base`` (plain values, e.g. a tuned
    default), then ``overrides`` (texts or values, dotted keys for nested configs). With the
    run's ``train`` config, a config with a ``seed`` field takes the run's seed and one with an
    ``obs_keys`` field the env's observation layout, unless set. Returns (config, notes on the
    settings other ones forced). A ``device`` this machine lacks (``cuda`` without CUDA) is a
    ConfigError here, before a run directory is made; ``config.yaml`` read back is not checked
    for it (a run trained on a GPU evaluates anywhere)."""
    from kerb.agents.common import resolve_device
    from kerb.agents.registry import build_config

    cls = agent_config_class(algo)
    fields_ = field_types(cls)
    given = {**(base or {}), **(overrides or {})}
    base = dict(base or {})
    if train is not None and "seed" in fields_ and "seed" not in given:
        base["seed"] = train.seed
    if train is not None and "obs_keys" in fields_ and "obs_keys" not in given:
        base["obs_keys"] = to_plain(env_obs_keys(train))
    config, notes = build_config(algo, overrides, base=base)
    if isinstance(getattr(config, "device", None), str):
        resolve_device(config.device)
    return config, notes


@dataclass(frozen=True)
class RunConfig:
    """What a run is: the loop's config and the agent's (``config.yaml`` holds both)."""

    train: TrainConfig
    """The loop's config."""
    agent: Any
    """The agent's frozen config (its class is the registry's for ``train.algo``)."""
    notes: tuple[str, ...] = ()
    """Settings forced by others when the run was configured (also logged)."""


def make_run_config(
    algo: str,
    env_id: str,
    overrides: Sequence[str] | Mapping[str, str] = (),
    *,
    base: Mapping[str, Any] | None = None,
) -> RunConfig:
    """A run from ``key=value`` overrides on top of ``base``: a plain mapping with optional
    ``train``, ``env`` and ``agent`` sections (a tuned default). Train and env keys merge key
    by key; agent keys go through :func:`make_agent_config`."""
    base = dict(base or {})
    unknown = sorted(set(base) - {"train", "env", "agent", "steps"})
    if unknown:
        raise ConfigError(f"unknown section(s) {', '.join(unknown)} in a run's base config")
    train_t, env_t, agent_t = split_overrides(overrides)
    train = {**dict(base.get("train") or {}), **train_t}
    if "steps" in base and "steps" not in train:
        train["steps"] = base["steps"]
    cfg, env_notes = _train_config(algo, env_id, train, env_t, base.get("env"))
    agent, notes = make_agent_config(algo, agent_t, base=base.get("agent"), train=cfg)
    return RunConfig(cfg, agent, (*env_notes, *notes))


def env_obs_keys(cfg: TrainConfig) -> str | tuple[str, ...]:
    """The observation layout of the run's env (its ``obs_keys``: a preset name or sensor
    names), which the agent's networks read instead of guessing it from the vector's length."""
    values = to_plain({**env_spec_kwargs(cfg.env_id), **cfg.env_options})
    task = validate(_task_config_cls(), values, f"env ({cfg.env_id})")
    return task.obs_keys


# --- config.yaml --------------------------------------------------------------------------


def write_run_config(run_dir: str | Path, run: RunConfig) -> Path:
    """Write ``config.yaml`` (the train config and the agent's as typed plain YAML)
    atomically."""
    import kerb

    train = to_plain(run.train)
    train["env_kwargs"] = {k: to_plain(v) for k, v in run.train.env_kwargs}
    doc = {
        "kerb_version": kerb.__version__,
        "config_format": CONFIG_FORMAT,
        "train": train,
        "agent": to_plain(run.agent) if run.agent is not None else {},
    }
    if run.notes:
        doc["forced"] = list(run.notes)
    text = "# kerb run: kerb train --resume DIR, kerb eval DIR and kerb render DIR read this.\n"
    text += yaml.safe_dump(doc, sort_keys=False, default_flow_style=False)
    return atomic_write_text(Path(run_dir) / CONFIG_FILE, text)


def _migrate_format_1(algo: str, agent: dict[str, Any], cfg: TrainConfig) -> dict[str, Any]:
    """The agent section of a kerb 0.1.0 ``config.yaml`` in today's layout. That kerb saved
    ``obs_keys: auto`` and guessed the layout from the observation's size (the first preset of
    that size): the guess its weights were built with is written out here."""
    from kerb.agents.registry import migrate_agent_config
    from kerb.envs.observations import PRESETS, ObservationSpec
    from kerb.envs.vector_env import env_spaces

    agent = migrate_agent_config(algo, agent)
    if agent.get("obs_keys") == "auto":
        obs_space, _ = env_spaces(cfg.env_id, **cfg.env_options)
        if len(obs_space.shape) == 1:
            size = obs_space.shape[0]
            guess = [p for p in PRESETS if ObservationSpec.from_keys(p).size == size]
            if guess:
                agent["obs_keys"] = guess[0]
    return agent


def _migrate_format_2(algo: str, agent: dict[str, Any]) -> dict[str, Any]:
    """The agent section of a format-2 ``config.yaml`` in today's layout: its soft attention
    had no coordinate channels (``attention_coords: false``, where the agent has the key)."""
    import dataclasses

    fields = {f.name for f in dataclasses.fields(agent_config_class(algo))}
    if "attention_coords" in fields:
        agent.setdefault("attention_coords", False)
    return agent


def read_run_config(run_dir: str | Path) -> RunConfig:
    """Read ``config.yaml`` of a run directory (FileNotFoundError / ConfigError if unusable:
    the message names the file, and the kerb version that wrote it when that version's
    layout cannot be read)."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise RunDirError(f"{path} does not exist: {run_dir} is not a kerb run directory")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path} is not valid YAML: {err}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("train"), dict):
        raise ConfigError(f"{path} has no 'train' section")
    version = str(doc.get("kerb_version", "unknown"))
    layout = doc.get("config_format", 1)
    if not isinstance(layout, int) or layout > CONFIG_FORMAT:
        raise ConfigError(
            f"{path} was written by kerb {version} (config format {layout}); this kerb reads "
            f"formats up to {CONFIG_FORMAT}: upgrade kerb to use this run"
        )
    raw = dict(doc["train"])
    env_raw = raw.pop("env_kwargs", None) or {}
    if not isinstance(env_raw, dict):
        raise ConfigError(f"{path}: train.env_kwargs must be a mapping, got {env_raw!r}")
    if "algo" not in raw:
        raise ConfigError(f"{path}: train.algo is missing")
    algo = str(raw.pop("algo"))
    env_id = str(raw.pop("env_id", "kerb/LaneKeeping-v0"))
    agent_raw = doc.get("agent") or {}
    if not isinstance(agent_raw, dict):
        raise ConfigError(f"{path}: agent must be a mapping")
    try:
        cfg = make_train_config(algo, env_id, raw, env_raw)
        if layout < 2:
            agent_raw = _migrate_format_1(algo, dict(agent_raw), cfg)
        if layout < 3:
            agent_raw = _migrate_format_2(algo, dict(agent_raw))
        agent = validate(agent_config_class(algo), agent_raw, algo)
    except ConfigError as err:
        written = f" (written by kerb {version})" if layout < CONFIG_FORMAT else ""
        raise ConfigError(f"{path}{written}: {err}") from None
    notes = tuple(str(n) for n in doc.get("forced") or ())
    return RunConfig(cfg, agent, notes)


# --- agents -------------------------------------------------------------------------------


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's global and torch's global random generators."""
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (code that still draws from the global)
    torch.manual_seed(seed)


@contextlib.contextmanager
def global_generators_kept() -> Iterator[None]:
    """Python's, numpy's global and torch's global generators are as they were after the block
    (building a second agent, a teacher say, must not move a run's draws)."""
    import random

    import torch

    py_state, np_state = random.getstate(), np.random.get_state()  # noqa: NPY002
    with torch.random.fork_rng(devices=[]):
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)  # noqa: NPY002


def build_agent(cfg: TrainConfig, agent_config: Any, obs_space: gym.Space,
                action_space: gym.Space, num_envs: int) -> Agent:  # fmt: skip
    """The agent of a run: the global generators are seeded from ``cfg.seed`` first."""
    from kerb.agents.registry import ALGOS

    seed_everything(cfg.seed)
    _, factory = ALGOS[cfg.algo]
    if factory is None:
        raise ConfigError(
            f"--algo {cfg.algo} trains many agents, not one: its run directory holds one run "
            "per problem (kerb eval one of them)"
        )
    agent = factory(obs_space, action_space, agent_config, num_envs)
    if not isinstance(agent, Agent):
        raise TypeError(f"{cfg.algo!r} built a {type(agent).__name__}, not a kerb Agent")
    return agent


def action_tiling(agent: Agent) -> Any:
    """The :class:`~kerb.envs.actions.ActionTiling` of a discrete agent (its config's
    ``tiling`` or the default)."""
    from kerb.envs.actions import ActionTiling

    tiling = getattr(agent.config, "tiling", None)
    return tiling if tiling is not None else ActionTiling()
