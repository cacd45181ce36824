"""A population of PPO learners in one batched world, chosen and copied at each evaluation.

``population=K`` splits the ``num_envs`` cars into K equal blocks; member ``k`` (its own
networks, optimiser, observation and reward statistics and random generators; member 0 keeps
the config's seed, member k > 0 the sub-stream ``POPULATION_STREAM + k`` of it) drives block
``k`` and learns from it alone. Nothing loops over cars: a vector step is K batched forward
passes.

At each evaluation the training loop scores every member on the validation track
(:meth:`PPOPopulation.select_member`), and :meth:`PPOPopulation.exploit` makes the best one the
population's policy (what ``kerb eval``, ``kerb export`` and the best checkpoint use) and has
every member that scored lower copy it: networks, optimiser and observation and reward
statistics, keeping its own generators and its cars' running returns. A copy waits for the end
of the rollout being collected, so no rollout mixes two policies' samples; a pending copy is
part of the state dict, so a run killed in between resumes exactly. This is population-based
training's exploit step by truncation selection, without its hyper-parameter perturbation:
only the members' own sampling noise sets a copy apart from its source again.

Why: PPO's spread between seeds on lane keeping (some seeds learn to crawl through tight bends
and never unlearn it) outlasted every single-learner change tried; K learners whose losers
restart from the best one give a seed K draws instead of one. Measured on the two slow seeds
with K = 2 (the README's learning section): both faster, neither fast enough; after one copy
the members drive almost alike.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from kerb import rng
from kerb.agents.ppo import PPOAgent, PPOConfig, ppo_agent
from kerb.errors import ConfigError

POPULATION_STREAM = 1000
"""Member k > 0 is seeded by ``derive_seed(seed, POPULATION_STREAM + k)``."""
KEPT_ON_COPY = ("rng", "torch_rng", "discounted")
"""State entries a member keeps when it copies another: its generators and its own cars'
running discounted returns."""


def member_seed(seed: int, k: int) -> int:
    """The seed of member ``k`` of a population seeded with ``seed`` (member 0: ``seed``)."""
    return int(seed) if k == 0 else rng.derive_seed(seed, POPULATION_STREAM + k)


def _prefix(k: int) -> str:
    return f"member{k}."


def _joined(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Member k's entries under ``member<k>.``, in one flat dict."""
    return {_prefix(k) + key: v for k, part in enumerate(parts) for key, v in part.items()}


def _member_entries(state: dict[str, Any], k: int) -> dict[str, Any]:
    """Member k's entries of a :func:`_joined` dict, without their prefix."""
    prefix = _prefix(k)
    return {key[len(prefix) :]: v for key, v in state.items() if key.startswith(prefix)}


class PPOPopulation:
    """K PPO learners over K blocks of the batch (see the module docstring).

    Args:
        obs_space, action_space: one sub-environment's spaces (as :class:`PPOAgent`).
        config: the hyper-parameters, ``population`` = K >= 2.
        num_envs: B, a multiple of K; each member drives B / K cars.
    """

    algo: ClassVar[str] = "ppo"

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: PPOConfig,
        num_envs: int = 1,
    ) -> None:
        k = config.population
        if k < 2:
            raise ConfigError(f"PPOPopulation needs population >= 2, got {k}")
        if num_envs % k:
            raise ConfigError(
                f"population={k} splits the cars into {k} equal blocks: num_envs={num_envs} "
                f"is not a multiple of {k}"
            )
        self.config = config
        self.num_envs = int(num_envs)
        self.block = self.num_envs // k
        self.members: list[PPOAgent] = [
            ppo_agent(
                obs_space,
                action_space,
                dataclasses.replace(config, seed=member_seed(config.seed, i), population=1),
                self.block,
            )
            for i in range(k)
        ]
        self.discrete = self.members[0].discrete
        self.device = self.members[0].device
        self.current = 0
        """The member whose policy is the population's (the best at the last evaluation)."""
        self.copy_from = [-1] * k
        """Member i copies member ``copy_from[i]`` at the end of the current rollout (-1: no)."""

    @property
    def population(self) -> int:
        """K, the number of members."""
        return len(self.members)

    def _blocks(self, x: np.ndarray) -> list[np.ndarray]:
        return [x[i * self.block : (i + 1) * self.block] for i in range(self.population)]

    # --- acting and observing -------------------------------------------------------------

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """While exploring (training, B observations): each member acts for its block.
        Otherwise (evaluation, any batch): the current member acts for every observation."""
        if not explore:
            return self.members[self.current].act(obs, explore=False)
        if len(obs) != self.num_envs:
            raise ValueError(f"a population of {self.num_envs} cars got {len(obs)} observations")
        blocks = self._blocks(obs)
        parts = [m.act(blocks[i], explore=True) for i, m in enumerate(self.members)]
        return np.concatenate(parts)

    def start_episodes(self, starts: np.ndarray) -> None:
        """Feed-forward members keep nothing between steps."""

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Each member records its block of the step."""
        arrays = (obs, actions, rewards, next_obs, terminated, truncated)
        blocks = [self._blocks(np.asarray(x)) for x in arrays]
        for i, member in enumerate(self.members):
            member.observe(*(block[i] for block in blocks))

    # --- learning -------------------------------------------------------------------------

    def update(self) -> dict[str, float]:
        """Every member's PPO epochs over its complete rollout, then the copies
        :meth:`exploit` scheduled; metrics averaged over the members (updates summed)."""
        results = [m.update() for m in self.members]
        if not results[0]:
            return {}
        self._apply_copies()
        out = {key: float(np.mean([r[key] for r in results])) for key in results[0]}
        out["charts/updates"] = float(sum(r["charts/updates"] for r in results))
        return out

    def select_member(self, k: int) -> None:
        """Make member ``k`` the population's policy (``act`` without exploring, ``policy``)."""
        if not 0 <= k < self.population:
            raise ValueError(f"member {k} does not exist in a population of {self.population}")
        self.current = int(k)

    def exploit(self, scores: list[list[float]]) -> int:
        """Given each member's evaluation score (higher is better, compared as lists), make
        the best member current and have every member that scored lower copy it at the end of
        the rollout; the best member's index."""
        if len(scores) != self.population:
            raise ValueError(f"need {self.population} scores, got {len(scores)}")
        best = max(range(self.population), key=lambda i: scores[i])
        self.select_member(best)
        for i, score in enumerate(scores):
            self.copy_from[i] = best if score < scores[best] else -1
        if self.members[0].t == 0:
            self._apply_copies()
        return best

    def _apply_copies(self) -> None:
        states = {src: self.members[src].state_dict() for src in set(self.copy_from) if src >= 0}
        for i, src in enumerate(self.copy_from):
            if src < 0:
                continue
            member = self.members[i]
            state = dict(states[src])
            own = member.state_dict()
            state.update({key: own[key] for key in KEPT_ON_COPY})
            member.load_state_dict(state)
        self.copy_from = [-1] * self.population

    # --- evaluation, export ---------------------------------------------------------------

    def policy(self) -> nn.Module:
        """The current member's deterministic policy."""
        return self.members[self.current].policy()

    # --- state ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every member's state under ``member<k>.``, the current member and pending copies."""
        state = _joined([member.state_dict() for member in self.members])
        state["population.current"] = torch.tensor([self.current], dtype=torch.int64)
        state["population.copy_from"] = torch.tensor(self.copy_from, dtype=torch.int64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; ValueError naming a missing or misshapen entry (a
        checkpoint of another population size among them)."""
        k = self.population
        for key, shape in (("population.current", (1,)), ("population.copy_from", (k,))):
            if key not in state:
                raise ValueError(f"the state lacks {key!r} (not a population of {k} members?)")
            if tuple(state[key].shape) != shape:
                raise ValueError(
                    f"state entry {key!r} has shape {tuple(state[key].shape)}, need {shape} "
                    f"(a population of {k} members)"
                )
        current = int(state["population.current"][0])
        copy_from = [int(v) for v in state["population.copy_from"]]
        if not 0 <= current < k or any(not -1 <= v < k for v in copy_from):
            raise ValueError(f"population entries out of range: {current}, {copy_from}")
        for i, member in enumerate(self.members):
            member.load_state_dict(_member_entries(state, i))
        self.current, self.copy_from = current, copy_from

    def buffer_state(self) -> dict[str, np.ndarray]:
        """Every member's partial rollout under ``member<k>.``."""
        return _joined([member.buffer_state() for member in self.members])

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        for i, member in enumerate(self.members):
            member.load_buffer_state(_member_entries(state, i))

    def __repr__(self) -> str:
        return f"PPOPopulation(members={self.population}, each={self.members[0]!r})"
