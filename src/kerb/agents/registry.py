"""Algorithm names -> (config class, agent factory), and agents built from ``key=value``
overrides. An agent factory is an agent class or a function with its signature,
``(obs_space, action_space, config, num_envs) -> Agent``. Recurrence is a ``net`` choice:
``dqn`` and ``ddac`` pick the feed-forward or the recurrent agent by it, and ``drqn`` and
``darqn`` are ``dqn`` with a recurrent default net. ``irl`` solves a sequence of RL problems and
has no single agent (its trainer is :mod:`kerb.train.irl_driver`).

``kerb train --algo NAME key=value ...`` types each override by its config field with the one
parser of :mod:`kerb.typed_config` and applies it to the frozen default config, whose
``__post_init__`` then validates the values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym

from kerb.agents.base import Agent
from kerb.agents.dagger import BCAgent, CloningConfig, DAggerAgent, DAggerConfig
from kerb.agents.ddac import DDACConfig
from kerb.agents.dqn import DQNConfig
from kerb.agents.drqn import DARQNConfig, DRQNAgent, DRQNConfig, dqn_agent
from kerb.agents.irl import IRLConfig
from kerb.agents.ppo import PPOConfig, ppo_agent
from kerb.agents.recurrent_ddac import ddac_agent
from kerb.agents.tabular import QLearningAgent, QLearningConfig
from kerb.errors import ConfigError
from kerb.typed_config import build, field_types

AgentFactory = Callable[..., Agent]
"""An agent class, or a function with its signature: (obs_space, action_space, config,
num_envs) -> Agent."""


ALGOS: dict[str, tuple[type, AgentFactory | None]] = {
    "qlearning": (QLearningConfig, QLearningAgent),
    "dqn": (DQNConfig, dqn_agent),
    "ddac": (DDACConfig, ddac_agent),
    "ppo": (PPOConfig, ppo_agent),
    "drqn": (DRQNConfig, DRQNAgent),
    "darqn": (DARQNConfig, DRQNAgent),
    "bc": (CloningConfig, BCAgent),
    "dagger": (DAggerConfig, DAggerAgent),
    "irl": (IRLConfig, None),
}
"""Every algorithm ``kerb train --algo`` knows: name -> (config class, agent factory);
:func:`register_algo` adds more. IRL has no single agent (None): it solves a sequence of RL
problems, and :mod:`kerb.train` runs it with its own driver."""


def register_algo(name: str, config_cls: type, agent_cls: AgentFactory) -> None:
    """Add an algorithm under ``name``; the config class must be a dataclass, ``agent_cls`` an
    agent class or factory function (see :data:`AgentFactory`)."""
    if not dataclasses.is_dataclass(config_cls):
        raise TypeError(f"the config of {name!r} must be a dataclass, got {config_cls!r}")
    if name in ALGOS and ALGOS[name] != (config_cls, agent_cls):
        raise ValueError(f"algorithm {name!r} is already registered")
    ALGOS[name] = (config_cls, agent_cls)


def config_class(algo: str) -> type:
    """The config class of ``algo`` (ConfigError naming the known algorithms)."""
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; choose one of {', '.join(sorted(ALGOS))}")
    return ALGOS[algo][0]


def make_config(
    algo: str, overrides: Mapping[str, Any] | None = None, *, base: Mapping[str, Any] | None = None
) -> Any:
    """The default config of ``algo`` with plain ``base`` values and then ``overrides`` (texts
    parsed by :mod:`kerb.typed_config`, or values; dotted keys for nested configs) applied;
    an unknown algorithm or key or an invalid value raises ConfigError naming it. Settings
    the others force are applied (:func:`build_config` also returns the notes on them)."""
    return build_config(algo, overrides, base=base)[0]


def build_config(
    algo: str, overrides: Mapping[str, Any] | None = None, *, base: Mapping[str, Any] | None = None
) -> tuple[Any, list[str]]:
    """:func:`make_config` and the notes on the settings other ones forced."""
    return build(config_class(algo), overrides, base=base, where=algo)


_FLAT_REGRESSION = ("hidden", "lr", "batch_size", "epochs", "val_fraction", "patience",
                    "weight_decay")  # fmt: skip
"""Fields that DAgger and BC configs of kerb 0.1.0 kept flat (now under ``regression``)."""


def migrate_agent_config(algo: str, agent: dict[str, Any]) -> dict[str, Any]:
    """The plain agent config that kerb 0.1.0 (config format 1) saved, in today's layout."""
    out = dict(agent)
    if algo in ("dagger", "bc") and "regression" in field_types(ALGOS[algo][0]):
        nested = {k: out.pop(k) for k in _FLAT_REGRESSION if k in out}
        if nested:
            out["regression"] = {**dict(out.get("regression") or {}), **nested}
    if isinstance(out.get("warm_start"), bool):
        out["warm_start"] = "nearest" if out["warm_start"] else "none"
    return out


def make_agent(
    algo: str,
    obs_space: gym.Space,
    action_space: gym.Space,
    num_envs: int,
    overrides: Mapping[str, Any] | None = None,
) -> Agent:
    """An agent of ``algo`` for one sub-environment's spaces, acting on ``num_envs`` at once."""
    config = make_config(algo, overrides)
    _, agent_cls = ALGOS[algo]
    if agent_cls is None:
        raise ConfigError(f"--algo {algo} trains many agents, not one: run it with kerb train")
    return agent_cls(obs_space, action_space, config, num_envs)
