"""What every learning agent offers the training loop, evaluation and export.

An agent is one readable file (``dqn.py``, ``ddac.py``, ``tabular.py``, ...) built from shared
leaves (:mod:`kerb.nets`, :mod:`kerb.buffers`, :mod:`kerb.agents.common`, pure losses). The
training loop in :mod:`kerb.train` only talks to this protocol.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import torch


@runtime_checkable
class Agent(Protocol):
    """A learner acting on a batch of ``B`` sub-environments at once.

    Observations are batched arrays (B, ...) as a ``kerb.make_vec`` env returns them; actions are
    (B, A) float32 for continuous agents and (B,) int64 tile indices for discrete ones.
    """

    algo: ClassVar[str]
    """Name used by ``kerb train --algo``."""
    discrete: ClassVar[bool]
    """True when the agent acts with tile indices (the loop wraps the env in TiledVectorActions)."""
    config: Any
    """The agent's frozen dataclass config."""

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Actions for observations (B, ...); ``explore`` adds the exploration policy."""
        ...

    def start_episodes(self, starts: np.ndarray) -> None:
        """Mark the sub-environments (B,) bool whose next observation begins an episode: a
        recurrent agent starts them from the zero state at its next ``act``; feed-forward agents
        keep nothing between steps and ignore it. ``observe`` marks ended episodes itself; the
        training loop and evaluation call this after a reset. (Plain policies handed to
        :func:`kerb.train.evaluate.evaluate` may leave it out.)"""
        ...

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Record one vector step. ``next_obs`` is the true next observation: for a
        sub-environment whose episode ended it is the final observation, not the reset one.
        Truncation does not cut the bootstrap; termination does."""
        ...

    def update(self) -> dict[str, float]:
        """Run the gradient updates due after the last ``observe``; metrics with namespaced keys
        (``losses/critic``, ``charts/epsilon``, ...), empty when no update ran."""
        ...

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor needed to continue training exactly: networks, targets, optimiser state,
        counters and random-generator states, under flat string keys (safetensors-compatible)."""
        ...

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError."""
        ...

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The replay memory as plain arrays (no pickles), for checkpoints."""
        ...

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        ...

    def policy(self) -> torch.nn.Module:
        """The deterministic policy as a module: observations (B, ...) float32 -> actions
        (continuous) or Q-values (discrete), for evaluation, profiling and export."""
        ...
