"""The search spaces of ``kerb tune`` (``search_spaces.yaml`` beside this module): one
distribution per ``kerb train`` override key, drawn through an Optuna trial."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import yaml

from kerb.errors import ConfigError

SPACE_FILE = "search_spaces.yaml"
KINDS = ("log_uniform", "uniform", "int", "choice")


@dataclass(frozen=True)
class Param:
    """One searched key: ``kind`` is one of :data:`KINDS`; ``values`` the (low, high) bounds or
    the choices."""

    key: str
    """The ``kerb train`` override key (``lr``, ``env.initial_speed_kmh``, ``num_envs``)."""
    kind: str
    values: tuple[Any, ...]

    def suggest(self, trial: Any) -> Any:
        """Draw this key's value through the Optuna ``trial`` (the value, not its text)."""
        if self.kind == "choice":
            # Optuna's categorical values are scalars: lists travel as their JSON text.
            texts = [_choice_text(v) for v in self.values]
            return _from_choice_text(trial.suggest_categorical(self.key, texts))
        low, high = self.values
        if self.kind == "int":
            return trial.suggest_int(self.key, int(low), int(high))
        log = self.kind == "log_uniform"
        return trial.suggest_float(self.key, float(low), float(high), log=log)

    def optuna_value(self, value: Any) -> Any:
        """``value`` as this key's Optuna parameter (for an enqueued trial); ConfigError when it
        is not a point of the space."""
        if self.kind == "choice":
            text = _choice_text(value)
            if text not in [_choice_text(v) for v in self.values]:
                raise ConfigError(f"{self.key}={text} is not one of the choices {self.values}")
            return text
        low, high = self.values
        if not low <= value <= high:
            raise ConfigError(f"{self.key}={value} is outside the searched range [{low}, {high}]")
        return int(value) if self.kind == "int" else float(value)


def _choice_text(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return json.dumps(list(value), separators=(",", ":"))
    return value


def _from_choice_text(value: Any) -> Any:
    if isinstance(value, str) and value.startswith("["):
        return json.loads(value)
    return value


def override_text(value: Any) -> str:
    """A value as the text of a ``key=value`` override (``[64,64]``, ``true``, ``0.001``)."""
    if isinstance(value, str):
        return value
    return json.dumps(list(value) if isinstance(value, tuple) else value, separators=(",", ":"))


def _param(algo: str, key: str, spec: Any) -> Param:
    where = f"{SPACE_FILE}, {algo}.{key}"
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in KINDS:
        raise ConfigError(f"{where}: give one of {', '.join(KINDS)} as {{kind: values}}")
    kind, values = next(iter(spec.items()))
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{where}: {kind} needs a list of values")
    if kind == "choice":
        return Param(key, kind, tuple(values))
    if len(values) != 2 or not all(isinstance(v, int | float) for v in values):
        raise ConfigError(f"{where}: {kind} needs [LOW, HIGH]")
    low, high = values
    if not low < high or (kind == "log_uniform" and low <= 0) or not math.isfinite(high):
        raise ConfigError(f"{where}: needs LOW < HIGH (and LOW > 0 on a log scale)")
    return Param(key, kind, (low, high))


@cache
def _spaces() -> dict[str, tuple[Param, ...]]:
    doc = yaml.safe_load((resources.files(__package__) / SPACE_FILE).read_text())
    if not isinstance(doc, dict):
        raise ConfigError(f"{SPACE_FILE}: expected a mapping of algorithm to keys")
    return {
        algo: tuple(_param(algo, key, spec) for key, spec in (keys or {}).items())
        for algo, keys in doc.items()
    }


def searched_algos() -> list[str]:
    """The algorithms with a search space."""
    return sorted(_spaces())


def space(algo: str) -> tuple[Param, ...]:
    """The searched keys of ``algo`` (ConfigError naming the algorithms that have a space)."""
    spaces = _spaces()
    if algo not in spaces:
        raise ConfigError(
            f"kerb tune has no search space for --algo {algo}; it has one for "
            f"{', '.join(sorted(spaces))} (add one to kerb/apps/tune/{SPACE_FILE})"
        )
    return spaces[algo]


def sample(params: tuple[Param, ...], trial: Any) -> dict[str, str]:
    """One point of the space drawn through ``trial``, as ``kerb train`` override texts."""
    return {p.key: override_text(p.suggest(trial)) for p in params}
