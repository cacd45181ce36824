"""Sequence replay for recurrent agents (DRQN, DARQN, recurrent DDAC), R2D2-style.

Each of the ``num_envs`` sub-environment streams owns ``capacity // num_envs`` slots of a
circular, time-ordered store laid out (slots, num_envs, ...): one :meth:`SequenceReplay.add`
writes one vector step, the same slot for every stream. A sampled window is ``T = burn_in +
seq_len`` consecutive steps of one stream, drawn uniformly over every window that lies entirely
inside the held (written, not yet overwritten) part of its stream. Windows may cross episode
boundaries; ``starts`` marks the steps that begin an episode, where the learner's core resets
its state (the contract of :mod:`kerb.nets.recurrent`).

Two ways to start a window (Kapturowski et al. 2019, R2D2):

- ``"zero"``: from the zero state; ``init_state`` is zeros (N, ``state_size``).
- ``"stored"``: from the recurrent state the actor had at the window's first step, stored with
  every transition; the first ``burn_in`` steps only warm that state up.

In both modes ``mask`` is 0 on the ``burn_in`` steps and 1 on the ``seq_len`` learning steps.
As in :class:`kerb.buffers.replay.ReplayBuffer`, ``next_obs`` is the true next observation (the
final one when an episode ended) and only ``terminated`` cuts the bootstrap; ``done``
(terminated or truncated) is there for n-step returns that must stop at any episode end.

Memory: the two observation arrays dominate, ``2 * capacity * obs_size * itemsize`` bytes, plus
``capacity * state_size * 4`` bytes of stored states in stored mode (1e6 x 29 float32 obs and
512 float32 states: 232 MB + 2.05 GB); the arrays come from ``np.zeros``, whose pages the OS
only commits when a step is first written to them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from kerb.rng import generator_state_array, set_generator_state_array

MODES = ("zero", "stored")
"""The ways a sampled window's recurrent state is initialised."""

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "starts")
_COUNTERS = ("capacity", "num_envs", "pos", "size", "next_start", "rng")


class SequenceReplay:
    """A circular per-stream store of vector steps, sampled as fixed-length windows.

    Args:
        capacity: total transitions kept over all streams; each stream gets
            ``capacity // num_envs`` slots, the oldest overwritten first.
        num_envs: number of sub-environment streams E written together by :meth:`add`.
        obs_shape: shape of one observation.
        obs_dtype: dtype observations are stored in (float32 sensors, uint8 pixels).
        action_shape: shape of one action: () for tile indices, (A,) for continuous actions.
        action_dtype: int64 for tile indices, float32 for continuous actions.
        state_size: size S of the recurrent state (B, S); >= 1 in stored mode, and the width of
            the zero ``init_state`` in zero mode (0 allowed there).
        seq_len: learning steps per window (>= 1).
        burn_in: warm-up steps before them (>= 0), masked out of the loss.
        mode: ``"zero"`` or ``"stored"`` (see the module docstring).
        seed: seed of the sampling Generator.
    """

    def __init__(
        self,
        capacity: int,
        num_envs: int,
        obs_shape: Sequence[int],
        obs_dtype: np.dtype | type = np.float32,
        action_shape: Sequence[int] = (),
        action_dtype: np.dtype | type = np.int64,
        state_size: int = 0,
        seq_len: int = 16,
        burn_in: int = 0,
        mode: str = "zero",
        seed: int = 0,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown sequence replay mode {mode!r}; choose one of {MODES}")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if int(seq_len) < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len}")
        if int(burn_in) < 0:
            raise ValueError(f"burn_in must be >= 0, got {burn_in}")
        if int(state_size) < 0:
            raise ValueError(f"state_size must be >= 0, got {state_size}")
        if mode == "stored" and int(state_size) < 1:
            raise ValueError("stored mode keeps the recurrent state: it needs state_size >= 1")
        if any(int(d) < 0 for d in obs_shape) or any(int(d) < 0 for d in action_shape):
            raise ValueError(
                f"shapes must have non-negative sizes, got obs {tuple(obs_shape)}, "
                f"action {tuple(action_shape)}"
            )
        self.capacity = int(capacity)
        self.num_envs = int(num_envs)
        self.slots = self.capacity // self.num_envs
        """Steps held per stream."""
        self.seq_len = int(seq_len)
        self.burn_in = int(burn_in)
        self.window = self.burn_in + self.seq_len
        """Steps per sampled window, T = burn_in + seq_len."""
        if self.slots < 1:
            raise ValueError(
                f"capacity {capacity} gives no slot to each of {num_envs} streams; "
                f"need capacity >= num_envs"
            )
        if self.window > self.slots:
            raise ValueError(
                f"a window of burn_in + seq_len = {self.burn_in} + {self.seq_len} = "
                f"{self.window} steps is longer than the {self.slots} slots per stream "
                f"(capacity {capacity} // num_envs {num_envs})"
            )
        self.mode = mode
        self.state_size = int(state_size)
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.action_shape = tuple(int(d) for d in action_shape)
        self.obs_dtype = np.dtype(obs_dtype)
        self.action_dtype = np.dtype(action_dtype)
        lead = (self.slots, self.num_envs)
        self.obs = np.zeros((*lead, *self.obs_shape), dtype=self.obs_dtype)
        self.next_obs = np.zeros((*lead, *self.obs_shape), dtype=self.obs_dtype)
        self.action = np.zeros((*lead, *self.action_shape), dtype=self.action_dtype)
        self.reward = np.zeros(lead, dtype=np.float32)
        self.terminated = np.zeros(lead, dtype=np.bool_)
        self.truncated = np.zeros(lead, dtype=np.bool_)
        self.starts = np.zeros(lead, dtype=np.bool_)
        self.state: np.ndarray | None = (
            np.zeros((*lead, self.state_size), dtype=np.float32) if mode == "stored" else None
        )
        """Stored recurrent states (slots, E, S) float32, stored mode only."""
        self.rng = np.random.default_rng(seed)
        self.pos = 0
        """Slot the next vector step is written to."""
        self.size = 0
        """Steps held per stream (<= slots)."""
        self.next_start = np.ones(self.num_envs, dtype=np.bool_)
        """(E,) whether each stream's next step begins an episode."""

    def _fields(self) -> tuple[str, ...]:
        return (*_FIELDS, "state") if self.state is not None else _FIELDS

    def __len__(self) -> int:
        return self.size * self.num_envs

    @property
    def nbytes(self) -> int:
        """Bytes of the preallocated arrays."""
        return sum(getattr(self, f).nbytes for f in self._fields())

    @property
    def num_windows(self) -> int:
        """Number of distinct windows :meth:`sample` draws from, over all streams."""
        return self.num_envs * max(0, self.size - self.window + 1)

    def _check(
        self, name: str, value: object, shape: tuple[int, ...], dtype: np.dtype
    ) -> np.ndarray:
        arr = np.asarray(value)
        if arr.shape != shape:
            raise ValueError(f"{name} has shape {arr.shape}, need {shape}")
        if dtype == np.bool_:
            if arr.dtype != np.bool_ and not (
                arr.dtype.kind in "iuf" and np.all((arr == 0) | (arr == 1))
            ):
                raise ValueError(f"{name} must be bool (or 0/1), got dtype {arr.dtype}")
            return arr.astype(np.bool_, copy=False)
        if arr.dtype.kind not in "biuf" or not np.can_cast(arr.dtype, dtype, "same_kind"):
            raise ValueError(f"{name} has dtype {arr.dtype}, which does not cast to {dtype}")
        return arr

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        state: np.ndarray | None = None,
    ) -> None:
        """Append one vector step for all E streams.

        Args:
            obs: (E, *obs_shape) observations the actor acted on.
            action: (E, *action_shape) actions taken.
            reward: (E,) rewards.
            next_obs: (E, *obs_shape) true next observations (the final one where an episode
                ended, not the auto-reset one).
            terminated: (E,) bool, the episode ended in a terminal state (no bootstrap).
            truncated: (E,) bool, the episode was cut by a time limit (bootstrap kept).
            state: (E, S) recurrent state the actor fed to its core with ``obs``; required in
                stored mode, ignored in zero mode. Rows where ``obs`` begins an episode are
                stored as zeros whatever was passed (the core resets them there).
        """
        e = self.num_envs
        obs = self._check("obs", obs, (e, *self.obs_shape), self.obs_dtype)
        next_obs = self._check("next_obs", next_obs, (e, *self.obs_shape), self.obs_dtype)
        action = self._check("action", action, (e, *self.action_shape), self.action_dtype)
        reward = self._check("reward", reward, (e,), np.dtype(np.float32))
        terminated = self._check("terminated", terminated, (e,), np.dtype(np.bool_))
        truncated = self._check("truncated", truncated, (e,), np.dtype(np.bool_))
        if self.state is not None:
            if state is None:
                raise ValueError("stored mode needs the actor's recurrent state in add()")
            state = self._check("state", state, (e, self.state_size), np.dtype(np.float32))
        p = self.pos
        self.obs[p] = obs
        self.next_obs[p] = next_obs
        self.action[p] = action
        self.reward[p] = reward
        self.terminated[p] = terminated
        self.truncated[p] = truncated
        self.starts[p] = self.next_start
        if self.state is not None:
            self.state[p] = np.where(self.next_start[:, None], 0.0, state)
        self.next_start = terminated | truncated
        self.pos = (p + 1) % self.slots
        self.size = min(self.size + 1, self.slots)

    def can_sample(self, batch_size: int) -> bool:
        """Whether at least ``batch_size`` distinct windows are held: the gate for starting to
        learn, so that a first batch is not a few windows repeated. :meth:`sample` itself only
        needs one window (it draws with replacement)."""
        return int(batch_size) >= 1 and self.num_windows >= int(batch_size)

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """``batch_size`` = N windows of T = burn_in + seq_len steps, drawn uniformly with
        replacement over all valid windows of all streams; needs at least one window.

        Returns time-major numpy arrays: obs, next_obs (T, N, *obs_shape); action
        (T, N, *action_shape); reward, terminated, done (T, N) float32 (done: terminated or
        truncated); starts (T, N) bool (the step begins an episode); mask (T, N) float32 (0 on
        the burn-in steps, 1 on the learning steps); init_state (N, S) float32 (zeros in zero
        mode, the stored state of each window's first step in stored mode); in stored mode also
        states (T, N, S), the stored state of every step.
        """
        n = int(batch_size)
        if n < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if self.num_windows == 0:
            raise ValueError(
                f"no window of {self.window} steps to sample yet: {self.size} steps held per "
                f"stream, a window needs {self.window}"
            )
        draw = self.rng.integers(0, self.num_windows, size=n)
        env = draw % self.num_envs
        offset = draw // self.num_envs
        oldest = (self.pos - self.size) % self.slots
        t_idx = (oldest + offset[None, :] + np.arange(self.window)[:, None]) % self.slots
        e_idx = env[None, :]
        mask = np.ones((self.window, n), dtype=np.float32)
        mask[: self.burn_in] = 0.0
        extra: dict[str, np.ndarray] = {}
        if self.state is not None:
            init_state = self.state[t_idx[0], env]
            extra["states"] = self.state[t_idx, e_idx]
        else:
            init_state = np.zeros((n, self.state_size), dtype=np.float32)
        terminated = self.terminated[t_idx, e_idx]
        return {
            "obs": self.obs[t_idx, e_idx],
            "action": self.action[t_idx, e_idx],
            "reward": self.reward[t_idx, e_idx],
            "next_obs": self.next_obs[t_idx, e_idx],
            "terminated": terminated.astype(np.float32),
            "done": (terminated | self.truncated[t_idx, e_idx]).astype(np.float32),
            "starts": self.starts[t_idx, e_idx],
            "mask": mask,
            "init_state": init_state,
            **extra,
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """The held slots in storage order (slots [0, size) of every per-step array), the
        capacity, stream count, write position, size, pending episode starts and the sampling
        Generator's state, as plain arrays (safetensors-ready)."""
        out = {f: getattr(self, f)[: self.size].copy() for f in self._fields()}
        out["capacity"] = np.asarray(self.capacity, dtype=np.int64)
        out["num_envs"] = np.asarray(self.num_envs, dtype=np.int64)
        out["pos"] = np.asarray(self.pos, dtype=np.int64)
        out["size"] = np.asarray(self.size, dtype=np.int64)
        out["next_start"] = self.next_start.copy()
        out["rng"] = generator_state_array(self.rng)
        return out

    def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict`; a missing or unexpected key, or a mismatched capacity,
        stream count, shape or dtype raises ValueError naming the key. Nothing changes on
        error."""
        expected = (*self._fields(), *_COUNTERS)
        for key in expected:
            if key not in state:
                raise ValueError(f"sequence replay state has no entry {key!r}")
        extra = sorted(set(state) - set(expected))
        if extra:
            raise ValueError(
                f"sequence replay state has unexpected entries {extra} (saved in another mode?)"
            )
        for key, mine in (("capacity", self.capacity), ("num_envs", self.num_envs)):
            if int(state[key]) != mine:
                raise ValueError(f"sequence replay state has {key!r} {int(state[key])}, not {mine}")
        size, pos = int(state["size"]), int(state["pos"])
        if not (0 <= size <= self.slots and 0 <= pos < self.slots):
            raise ValueError(
                f"sequence replay state has inconsistent 'size' {size} / 'pos' {pos} "
                f"for {self.slots} slots"
            )
        if size < self.slots and pos != size:
            raise ValueError(f"sequence replay state has 'pos' {pos} != 'size' {size} before wrap")
        next_start = np.asarray(state["next_start"])
        if next_start.shape != (self.num_envs,) or next_start.dtype != np.bool_:
            raise ValueError(
                f"sequence replay entry 'next_start' has shape {next_start.shape} dtype "
                f"{next_start.dtype}, need ({self.num_envs},) bool"
            )
        rng = np.asarray(state["rng"])
        if rng.shape != (6,) or rng.dtype.kind not in "iu":
            raise ValueError(
                f"sequence replay entry 'rng' has shape {rng.shape} dtype {rng.dtype}, "
                f"need (6,) uint64"
            )
        for f in self._fields():
            arr = np.asarray(state[f])
            dest = getattr(self, f)
            if arr.shape != (size, *dest.shape[1:]):
                raise ValueError(
                    f"sequence replay entry {f!r} has shape {arr.shape}, "
                    f"need {(size, *dest.shape[1:])}"
                )
            if arr.dtype != dest.dtype:
                raise ValueError(
                    f"sequence replay entry {f!r} has dtype {arr.dtype}, need {dest.dtype}"
                )
        set_generator_state_array(self.rng, rng)
        for f in self._fields():
            dest = getattr(self, f)
            dest[:size] = state[f]
            dest[size:] = 0
        self.size, self.pos = size, pos
        self.next_start = next_start.copy()
