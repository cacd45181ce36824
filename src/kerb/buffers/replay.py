"""Uniform experience replay over preallocated circular numpy arrays.

A transition is (obs, action, reward, next_obs, terminated). ``next_obs`` is the true next
observation (the final one when an episode ended, not the auto-reset one), and only
``terminated`` is stored: a truncated transition keeps its bootstrap, so it is stored as an
ordinary one. Memory: two observation arrays dominate, ``2 * capacity * obs_size * itemsize``
bytes (1e6 x 29 float32: 232 MB); the arrays come from ``np.zeros``, whose pages the OS only
commits when a transition is first written to them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from kerb.rng import generator_state_array, set_generator_state_array

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class ReplayBuffer:
    """A circular store of ``capacity`` transitions, sampled uniformly with its own Generator.

    Args:
        capacity: number of transitions kept; the oldest are overwritten first.
        obs_shape: shape of one observation.
        obs_dtype: dtype observations are stored in (float32 sensors, uint8 pixels).
        action_shape: shape of one action: () for tile indices, (A,) for continuous actions.
        action_dtype: int64 for tile indices, float32 for continuous actions.
        seed: seed of the sampling Generator.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: Sequence[int],
        obs_dtype: np.dtype | type = np.float32,
        action_shape: Sequence[int] = (),
        action_dtype: np.dtype | type = np.int64,
        seed: int = 0,
    ) -> None:
        if int(capacity) < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.action_shape = tuple(int(d) for d in action_shape)
        self.obs_dtype = np.dtype(obs_dtype)
        self.action_dtype = np.dtype(action_dtype)
        self.obs = np.zeros((self.capacity, *self.obs_shape), dtype=self.obs_dtype)
        self.next_obs = np.zeros((self.capacity, *self.obs_shape), dtype=self.obs_dtype)
        self.action = np.zeros((self.capacity, *self.action_shape), dtype=self.action_dtype)
        self.reward = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.bool_)
        self.rng = np.random.default_rng(seed)
        self.pos = 0
        """Index the next transition is written to."""
        self.size = 0
        """Number of transitions held (<= capacity)."""

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes of the preallocated arrays."""
        return sum(getattr(self, f).nbytes for f in _FIELDS)

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Append B transitions: obs (B, *obs_shape), action (B, *action_shape), reward (B,),
        next_obs (B, *obs_shape) (the true next observations), terminated (B,) bool."""
        b = len(obs)
        if b == 0:
            return
        if obs.shape[1:] != self.obs_shape or next_obs.shape[1:] != self.obs_shape:
            raise ValueError(
                f"observations have shape {obs.shape[1:]} / {next_obs.shape[1:]}, the buffer "
                f"holds {self.obs_shape}"
            )
        action = np.asarray(action)
        if action.shape != (b, *self.action_shape):
            raise ValueError(f"actions have shape {action.shape}, need {(b, *self.action_shape)}")
        if b > self.capacity:
            sl = slice(b - self.capacity, b)
            obs, action, next_obs = obs[sl], action[sl], next_obs[sl]
            reward, terminated = np.asarray(reward)[sl], np.asarray(terminated)[sl]
            self.pos = (self.pos + b - self.capacity) % self.capacity
            b = self.capacity
        end = self.pos + b
        if end <= self.capacity:
            idx: slice | np.ndarray = slice(self.pos, end)
        else:
            idx = np.arange(self.pos, end) % self.capacity
        self.obs[idx] = obs
        self.action[idx] = action
        self.reward[idx] = reward
        self.next_obs[idx] = next_obs
        self.terminated[idx] = terminated
        self.pos = end % self.capacity
        self.size = min(self.size + b, self.capacity)

    def _gather(self, idx: np.ndarray | slice) -> dict[str, torch.Tensor]:
        return {
            "obs": torch.from_numpy(self.obs[idx]),
            "action": torch.from_numpy(self.action[idx]),
            "reward": torch.from_numpy(self.reward[idx]),
            "next_obs": torch.from_numpy(self.next_obs[idx]),
            "terminated": torch.from_numpy(self.terminated[idx].astype(np.float32)),
        }

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """``batch_size`` transitions drawn uniformly with replacement, as torch tensors:
        obs, next_obs (N, *obs_shape), action (N, *action_shape), reward (N,) float32 and
        terminated (N,) float32 (1.0 where the episode terminated)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self._gather(self.rng.integers(0, self.size, size=int(batch_size)))

    def recent(self, n: int) -> dict[str, torch.Tensor]:
        """The ``n`` most recently added transitions (oldest first), same layout as
        :meth:`sample`; no random draw."""
        n = min(int(n), self.size)
        if n == 0:
            raise ValueError("the replay buffer is empty")
        return self._gather(np.arange(self.pos - n, self.pos) % self.capacity)

    def state(self) -> dict[str, np.ndarray]:
        """The held transitions in storage order, the write position and size, and the
        sampling Generator's state, as plain arrays."""
        out = {f: getattr(self, f)[: self.size].copy() for f in _FIELDS}
        out["pos"] = np.asarray(self.pos, dtype=np.int64)
        out["size"] = np.asarray(self.size, dtype=np.int64)
        out["capacity"] = np.asarray(self.capacity, dtype=np.int64)
        out["rng"] = generator_state_array(self.rng)
        return out

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore :meth:`state`; a missing entry or a mismatched capacity, shape or dtype
        raises ValueError."""
        for key in (*_FIELDS, "pos", "size", "capacity", "rng"):
            if key not in state:
                raise ValueError(f"replay state has no entry {key!r}")
        capacity, size, pos = int(state["capacity"]), int(state["size"]), int(state["pos"])
        if capacity != self.capacity:
            raise ValueError(f"replay state has capacity {capacity}, this buffer {self.capacity}")
        if not (0 <= size <= capacity and 0 <= pos < capacity):
            raise ValueError(f"replay state has inconsistent counters size={size}, pos={pos}")
        for f in _FIELDS:
            arr = np.asarray(state[f])
            dest = getattr(self, f)
            if arr.shape != (size, *dest.shape[1:]):
                raise ValueError(
                    f"replay entry {f!r} has shape {arr.shape}, need {(size, *dest.shape[1:])}"
                )
            if arr.dtype != dest.dtype:
                raise ValueError(f"replay entry {f!r} has dtype {arr.dtype}, need {dest.dtype}")
        for f in _FIELDS:
            dest = getattr(self, f)
            dest[:size] = state[f]
            dest[size:] = 0
        self.size, self.pos = size, pos
        set_generator_state_array(self.rng, np.asarray(state["rng"]))
