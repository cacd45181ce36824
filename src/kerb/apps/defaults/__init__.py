"""The tuned default configuration of every (algorithm, env id) pair: one YAML file per env id
beside this module (as rl-baselines3-zoo keeps its hyperparameters), read by ``kerb train``,
the demo, ``kerb reproduce paper`` and the benchmarks. It is also the one table of step
budgets.

A file ``<name>.yaml`` holds the pairs of ``kerb/<name>``: ``recommended`` (the algorithm
``kerb train --env E`` uses without ``--algo``) and, per algorithm, ``steps``, ``train``,
``env`` and ``agent`` (the keys of :func:`kerb.train.config.make_run_config`'s base) and
``evidence``: the committed result file that measured the configuration (absent where none
has been shown to drive) and ``search``: the record of the ``kerb tune`` search that chose it
(absent where it was chosen by hand).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import yaml

from kerb.errors import ConfigError

SECTIONS = ("steps", "train", "env", "agent", "evidence", "search")


@dataclass(frozen=True)
class Tuned:
    """The tuned default of one (algorithm, env id) pair."""

    algo: str
    env_id: str
    steps: int
    """Training budget [env steps]."""
    train: dict[str, Any]
    env: dict[str, Any]
    agent: dict[str, Any]
    evidence: str | None
    """The committed result file that measured this configuration, if any."""
    search: str | None = None
    """The record of the ``kerb tune`` search that chose this configuration, if any."""

    @property
    def base(self) -> dict[str, Any]:
        """The base of :func:`kerb.train.config.make_run_config`."""
        return {"steps": self.steps, "train": self.train, "env": self.env, "agent": self.agent}


def _file_name(env_id: str) -> str:
    return env_id.removeprefix("kerb/") + ".yaml"


@cache
def _table(env_id: str) -> dict[str, Any] | None:
    path = resources.files(__package__) / _file_name(env_id)
    if not path.is_file():
        return None
    doc = yaml.safe_load(path.read_text())
    if not isinstance(doc, dict) or not isinstance(doc.get("algos"), dict):
        raise ConfigError(f"tuned defaults {_file_name(env_id)}: no 'algos' mapping")
    for algo, entry in doc["algos"].items():
        unknown = sorted(set(entry) - set(SECTIONS))
        if unknown or "steps" not in entry:
            raise ConfigError(
                f"tuned defaults {_file_name(env_id)}, {algo}: needs steps, may have "
                f"{', '.join(SECTIONS)}; got {sorted(entry)}"
            )
    if doc.get("recommended") not in doc["algos"]:
        raise ConfigError(f"tuned defaults {_file_name(env_id)}: recommended names no algorithm")
    return doc


def algos_for(env_id: str) -> list[str]:
    """The algorithms with a tuned default on ``env_id``."""
    table = _table(env_id)
    return sorted(table["algos"]) if table else []


def recommended(env_id: str) -> str:
    """The algorithm ``kerb train --env E`` uses without ``--algo``."""
    table = _table(env_id)
    if table is None:
        raise ConfigError(f"no tuned defaults for {env_id}: pass --algo and --steps")
    return str(table["recommended"])


def tuned(algo: str, env_id: str) -> Tuned | None:
    """The tuned default of ``algo`` on ``env_id`` (None where the table has none)."""
    table = _table(env_id)
    entry = (table or {}).get("algos", {}).get(algo)
    if entry is None:
        return None
    return Tuned(
        algo=algo,
        env_id=env_id,
        steps=int(entry["steps"]),
        train=dict(entry.get("train") or {}),
        env=dict(entry.get("env") or {}),
        agent=dict(entry.get("agent") or {}),
        evidence=entry.get("evidence"),
        search=entry.get("search"),
    )


def steps(algo: str, env_id: str) -> int:
    """The tuned budget of ``algo`` on ``env_id`` (ConfigError where the table has none)."""
    entry = tuned(algo, env_id)
    if entry is None:
        have = ", ".join(algos_for(env_id)) or "none"
        raise ConfigError(
            f"no tuned default for --algo {algo} on {env_id} (tuned there: {have}); pass --steps N"
        )
    return entry.steps
