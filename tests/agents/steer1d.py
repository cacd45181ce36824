"""A tiny batched steering task that every learning agent must solve in seconds.

B copies of x <- x + 0.2 u + noise: u = clip(action, -1, 1) for continuous agents, or one of
``tiles`` for discrete ones; reward -x^2; leaving |x| <= 1.5 gives -10 and terminates;
episodes truncate after 50 steps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from kerb.agents.base import Agent


class Steer1D:
    """The task for ``num_envs`` copies (continuous when ``tiles`` is None)."""

    def __init__(self, num_envs: int, seed: int, tiles: np.ndarray | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.b = num_envs
        self.tiles = tiles
        self.single_observation_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        if tiles is None:
            self.single_action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        else:
            self.single_action_space = gym.spaces.Discrete(len(tiles))
        self.x = self.rng.uniform(-1.0, 1.0, num_envs)
        self.t = np.zeros(num_envs, dtype=np.int64)

    def obs(self) -> np.ndarray:
        return self.x[:, None].astype(np.float32)

    def step(self, a: np.ndarray) -> tuple[np.ndarray, ...]:
        """(next obs after resets, reward, terminated, truncated, true final obs)."""
        u = np.clip(a[:, 0], -1.0, 1.0) if self.tiles is None else self.tiles[a]
        self.x = self.x + 0.2 * u + 0.02 * self.rng.standard_normal(self.b)
        self.t += 1
        term = np.abs(self.x) > 1.5
        reward = np.where(term, -10.0, -(self.x**2))
        trunc = (self.t >= 50) & ~term
        final = self.obs()
        done = term | trunc
        self.x[done] = self.rng.uniform(-1.0, 1.0, int(done.sum()))
        self.t[done] = 0
        return self.obs(), reward, term, trunc, final


def run(agent: Agent, env: Steer1D, steps: int) -> list[np.ndarray]:
    """Train ``agent`` for ``steps`` vector steps; the actions it took."""
    actions = []
    obs = env.obs()
    for _ in range(steps):
        a = agent.act(obs, explore=True)
        actions.append(a)
        nobs, r, te, tr, final = env.step(a)
        agent.observe(obs, a, r, final, te, tr)
        agent.update()
        obs = nobs
    return actions


def evaluate(
    act: Callable[[np.ndarray], np.ndarray], num_envs: int = 64, tiles: np.ndarray | None = None
) -> float:
    """Mean return of ``act`` over one 50-step episode of ``num_envs`` copies."""
    env = Steer1D(num_envs, seed=123, tiles=tiles)
    total, alive = np.zeros(num_envs), np.ones(num_envs, dtype=bool)
    obs = env.obs()
    for _ in range(50):
        obs, r, te, tr, _ = env.step(act(obs))
        total += r * alive
        alive &= ~(te | tr)
    return float(total.mean())


def interrupted_run(
    make: Callable[[Any], tuple[Agent, Steer1D]], cfg: Any, other_seed: int
) -> tuple[Agent, Agent, np.ndarray, np.ndarray]:
    """Train 400 steps straight, and 200 + 200 with a save/load (through safetensors bytes) into
    a fresh agent built with another seed in between; (straight agent, resumed agent, the
    straight run's actions, the interrupted run's actions)."""
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    straight, env1 = make(cfg)
    acts_straight = run(straight, env1, 400)
    first, env2 = make(cfg)
    acts_first = run(first, env2, 200)
    state = st_load(st_save(first.state_dict()))
    buffer = {k: v.copy() for k, v in first.buffer_state().items()}
    fresh, _ = make(dataclasses.replace(cfg, seed=other_seed))
    fresh.load_state_dict(state)
    fresh.load_buffer_state(buffer)
    acts_second = run(fresh, env2, 200)
    return straight, fresh, np.stack(acts_straight), np.stack(acts_first + acts_second)
