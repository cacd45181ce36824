"""Tile-coded discrete actions for DQN: a grid of steering x pedal (x gear) values."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorActionWrapper, VectorEnv


@dataclass(frozen=True)
class ActionTiling:
    """The tiles: every combination of a steering value and a pedal value (and a gear).

    A pedal value p > 0 is throttle p, p < 0 is brake -p. Steering +1 is full left.
    """

    steer: tuple[float, ...] = (-0.5, -0.2, -0.07, 0.0, 0.07, 0.2, 0.5)
    pedal: tuple[float, ...] = (-1.0, 0.0, 0.5, 1.0)
    gears: tuple[int, ...] | None = None
    """Gears to tile over in manual mode (None: the automatic gearbox)."""

    def __post_init__(self) -> None:
        if not self.steer or not self.pedal:
            raise ValueError("an action tiling needs at least one steering and one pedal value")
        if any(not -1.0 <= s <= 1.0 for s in self.steer):
            raise ValueError(f"steering tiles must lie in [-1, 1], got {self.steer}")
        if any(not -1.0 <= p <= 1.0 for p in self.pedal):
            raise ValueError(f"pedal tiles must lie in [-1, 1], got {self.pedal}")
        if self.gears is not None and any(g not in range(-1, 7) for g in self.gears):
            raise ValueError(f"gear tiles must be in -1..6, got {self.gears}")

    @property
    def table(self) -> np.ndarray:
        """Continuous action of every tile (n, 3) or (n, 4) with a gear column."""
        gears: Sequence[int | None] = self.gears if self.gears is not None else (None,)
        rows = []
        for g, p, s in itertools.product(gears, self.pedal, self.steer):
            row = [s, max(p, 0.0), max(-p, 0.0)]
            if g is not None:
                row.append(float(g))
            rows.append(row)
        return np.asarray(rows, dtype=np.float32)

    @property
    def n(self) -> int:
        return len(self.steer) * len(self.pedal) * (len(self.gears) if self.gears else 1)


def _check_index(a: np.ndarray, n: int) -> np.ndarray:
    idx = np.asarray(a)
    if not np.issubdtype(idx.dtype, np.integer):
        if not np.all(np.isfinite(idx)) or np.any(idx != np.round(idx)):
            raise ValueError(f"tiled action must be an integer index, got {a!r}")
        idx = idx.astype(np.int64)
    if np.any((idx < 0) | (idx >= n)):
        raise ValueError(f"tiled action index {a!r} is out of range 0..{n - 1}")
    return idx


class TiledActions(gym.ActionWrapper):
    """Discrete(n) actions mapped to the tiles of an :class:`ActionTiling`."""

    def __init__(self, env: gym.Env, tiling: ActionTiling | None = None) -> None:
        super().__init__(env)
        self.tiling = tiling or ActionTiling()
        self._table = self.tiling.table
        if self._table.shape[1] != env.action_space.shape[0]:
            raise ValueError(
                f"tiling gives {self._table.shape[1]}-d actions but the env takes "
                f"{env.action_space.shape[0]} (use gears=... exactly when gear='manual')"
            )
        self.action_space = gym.spaces.Discrete(self.tiling.n)

    def action(self, action: int) -> np.ndarray:
        return self._table[int(_check_index(action, self.tiling.n))]


class TiledVectorActions(VectorActionWrapper):
    """The vector-env counterpart of :class:`TiledActions`."""

    def __init__(self, env: VectorEnv, tiling: ActionTiling | None = None) -> None:
        super().__init__(env)
        self.tiling = tiling or ActionTiling()
        self._table = self.tiling.table
        if self._table.shape[1] != env.single_action_space.shape[0]:
            raise ValueError(
                f"tiling gives {self._table.shape[1]}-d actions but the env takes "
                f"{env.single_action_space.shape[0]} (tiles are [steer, accel, brake] (+ gear "
                "with gears=...): use them without pedal=True)"
            )
        self.single_action_space = gym.spaces.Discrete(self.tiling.n)
        self.action_space = gym.spaces.MultiDiscrete(np.full(env.num_envs, self.tiling.n))

    def actions(self, actions: np.ndarray) -> np.ndarray:
        return self._table[_check_index(actions, self.tiling.n)]
