"""Algorithm names -> (config class, agent factory), and agents built from ``key=value``
overrides. An agent factory is an agent class or a function with its signature,
``(obs_space, action_space, config, num_envs) -> Agent`` (``ddac`` picks the feed-forward or the
recurrent DDAC by ``net``).

``kerb train --algo NAME key=value ...`` goes through :func:`make_agent`: each override is
converted to its config field's type (int, float, bool, str, ``X | None``, tuples written as
``256,256``) and applied to the frozen default config, whose ``__post_init__`` then validates
the values.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import gymnasium as gym

from kerb.agents.base import Agent
from kerb.agents.dagger import BCAgent, CloningConfig, DAggerAgent, DAggerConfig
from kerb.agents.ddac import DDACAgent, DDACConfig
from kerb.agents.dqn import DQNAgent, DQNConfig
from kerb.agents.drqn import DARQNAgent, DARQNConfig, DRQNAgent, DRQNConfig
from kerb.agents.recurrent_ddac import RecurrentDDACAgent
from kerb.agents.tabular import QLearningAgent, QLearningConfig

AgentFactory = Callable[..., Agent]
"""An agent class, or a function with its signature: (obs_space, action_space, config,
num_envs) -> Agent."""


def ddac_agent(
    obs_space: gym.Space,
    action_space: gym.Space,
    config: DDACConfig | None = None,
    num_envs: int = 1,
) -> DDACAgent | RecurrentDDACAgent:
    """``--algo ddac``: :class:`DDACAgent` for a feed-forward ``net`` (mlp, fusion, cnn),
    :class:`RecurrentDDACAgent` for a recurrent one (lstm, gru, soft_attention)."""
    cfg = config or DDACConfig()
    if cfg.actor_spec.recurrent:
        return RecurrentDDACAgent(obs_space, action_space, cfg, num_envs)
    return DDACAgent(obs_space, action_space, cfg, num_envs)


ALGOS: dict[str, tuple[type, AgentFactory]] = {
    "qlearning": (QLearningConfig, QLearningAgent),
    "dqn": (DQNConfig, DQNAgent),
    "ddac": (DDACConfig, ddac_agent),
    "drqn": (DRQNConfig, DRQNAgent),
    "darqn": (DARQNConfig, DARQNAgent),
    "bc": (CloningConfig, BCAgent),
    "dagger": (DAggerConfig, DAggerAgent),
}
"""Every algorithm ``kerb train --algo`` knows; :func:`register_algo` adds more."""


def register_algo(name: str, config_cls: type, agent_cls: AgentFactory) -> None:
    """Add an algorithm under ``name``; the config class must be a dataclass, ``agent_cls`` an
    agent class or factory function (see :data:`AgentFactory`)."""
    if not dataclasses.is_dataclass(config_cls):
        raise TypeError(f"the config of {name!r} must be a dataclass, got {config_cls!r}")
    if name in ALGOS and ALGOS[name] != (config_cls, agent_cls):
        raise ValueError(f"algorithm {name!r} is already registered")
    ALGOS[name] = (config_cls, agent_cls)


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}
_NONE = {"none", "null", ""}


def _convert(value: Any, tp: Any, key: str) -> Any:
    """``value`` (usually a string) converted to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if type(None) in args and (
            value is None or (isinstance(value, str) and value.strip().lower() in _NONE)
        ):
            return None
        errors = []
        for a in inner:
            try:
                return _convert(value, a, key)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError("; ".join(errors))
    if origin is tuple:
        if isinstance(value, str):
            text = value.strip().strip("()[]")
            parts = [p.strip() for p in text.split(",") if p.strip()] if text else []
        elif isinstance(value, Iterable):
            parts = list(value)
        else:
            raise ValueError(f"{key}: expected a comma-separated list, got {value!r}")
        item_type = args[0] if args else str
        if (len(args) == 2 and args[1] is Ellipsis) or len(args) == 1:
            return tuple(_convert(p, item_type, key) for p in parts)
        if len(parts) != len(args):
            raise ValueError(f"{key}: expected {len(args)} comma-separated values, got {value!r}")
        return tuple(_convert(p, a, key) for p, a in zip(parts, args, strict=True))
    if tp is bool:
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in _TRUE:
            return True
        if text in _FALSE:
            return False
        raise ValueError(f"{key}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ValueError(f"{key}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        text = str(value).strip().replace("_", "")
        try:
            return int(text)
        except ValueError:
            try:
                f = float(text)
            except ValueError:
                f = float("nan")
            if f == f and f.is_integer():
                return int(f)
            raise ValueError(f"{key}: expected an integer, got {value!r}") from None
    if tp is float:
        if isinstance(value, bool):
            raise ValueError(f"{key}: expected a number, got {value!r}")
        try:
            return float(str(value).strip().replace("_", ""))
        except ValueError:
            raise ValueError(f"{key}: expected a number, got {value!r}") from None
    if tp is str:
        return str(value)
    raise ValueError(f"{key}: fields of type {tp!r} cannot be set from the command line")


def config_fields(config_cls: type) -> dict[str, Any]:
    """Field name -> resolved type annotation of a config dataclass."""
    hints = typing.get_type_hints(config_cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(config_cls) if f.init}


def make_config(algo: str, overrides: Mapping[str, Any] | None = None) -> Any:
    """The default config of ``algo`` with ``overrides`` applied; an unknown algorithm or key
    or an unconvertible or invalid value raises ValueError naming it."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of {', '.join(sorted(ALGOS))}")
    config_cls, _ = ALGOS[algo]
    return config_from_overrides(config_cls, algo, overrides)


def config_from_overrides(
    config_cls: type, name: str, overrides: Mapping[str, Any] | None = None
) -> Any:
    """``config_cls()`` with ``overrides`` converted to its field types (``name`` in errors)."""
    algo = name
    types_ = config_fields(config_cls)
    parsed: dict[str, Any] = {}
    for key, value in (overrides or {}).items():
        if key not in types_:
            raise ValueError(f"unknown {algo} option {key!r}; options: {', '.join(sorted(types_))}")
        try:
            parsed[key] = _convert(value, types_[key], key)
        except ValueError as e:
            raise ValueError(f"bad value for {algo} option {key}={value!r}: {e}") from None
    try:
        return config_cls(**parsed)
    except (ValueError, TypeError) as e:
        raise ValueError(f"invalid {algo} config: {e}") from None


def parse_overrides(items: Iterable[str]) -> dict[str, str]:
    """``["lr=1e-3", "hidden=64,64"]`` -> ``{"lr": "1e-3", "hidden": "64,64"}``."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"override {item!r} is not of the form key=value")
        out[key.strip()] = value.strip()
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
    return agent_cls(obs_space, action_space, config, num_envs)
