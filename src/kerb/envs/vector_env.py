"""A natively batched Gymnasium vector env: one world, one group of cars per sub-environment."""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from kerb.envs.core import DrivingTask, TaskConfig
from kerb.envs.driving_env import action_space, observation_space


class DrivingVectorEnv(VectorEnv):
    """``num_envs`` copies of a kerb driving env stepped together by the simulator's kernels.

    Sub-environments that end are reset in the same step (``AutoresetMode.SAME_STEP``): the
    returned observation is the new episode's first one, and the ended episode's last
    observation and info are in ``info["final_obs"]`` / ``info["final_info"]``, with the masks
    ``info["_final_obs"]`` / ``info["_final_info"]``. A procedural track (``track="random"``) is
    drawn once per seeded reset and shared by all sub-environments, or by each of
    ``tracks_at_once`` equal shares of them (one task and world per share, in order).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int, **kwargs: Any) -> None:
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.config = TaskConfig.from_kwargs(**kwargs)
        k = self.config.tracks_at_once
        cars = self.config.learnt_cars
        if self.num_envs % cars:
            raise ValueError(
                f"num_envs={num_envs} must be a multiple of learnt_cars={cars} (every learnt "
                "car is a sub-environment)"
            )
        if k * cars > self.num_envs:
            raise ValueError(f"tracks_at_once={k} needs at least as many envs (groups of "
                             f"{cars} learnt car(s)), got {num_envs}")  # fmt: skip
        groups = self.num_envs // cars
        sizes = [len(part) * cars for part in np.array_split(np.arange(groups), k)]
        self.tasks = [DrivingTask(self.config, num_envs=size) for size in sizes]
        """One task (and world) per procedural track driven at once."""
        self.task = self.tasks[0]
        self._bounds = np.cumsum([0, *sizes])
        self.single_observation_space = observation_space(self.task)
        self.single_action_space = action_space(self.task)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._all = np.arange(self.num_envs, dtype=np.int64)
        self.steps_on_track = 0
        """Vector steps since the current procedural track was drawn (``new_track_every``;
        with several tracks at once: since the last full reset)."""
        self.phase_s = {"sim": 0.0, "observation": 0.0}
        """Seconds spent in ``step`` advancing the world and its rewards (``sim``) and building
        observations and infos (``observation``: resets of ended episodes included)."""

    @property
    def world(self):  # noqa: ANN201
        return self.task.world

    def _concat(self, parts: list[Any]) -> Any:
        """One batch of the tasks' batches (arrays, or dicts of them, in task order)."""
        if len(parts) == 1:
            return parts[0]
        if isinstance(parts[0], dict):
            return {key: self._concat([p[key] for p in parts]) for key in parts[0]}
        return np.concatenate(parts)

    def _split(self, envs: np.ndarray) -> list[np.ndarray]:
        """Indices ``envs`` (sorted) as each task's local indices."""
        b = self._bounds
        return [envs[(envs >= b[i]) & (envs < b[i + 1])] - b[i] for i in range(len(self.tasks))]

    def scr_sensors(self) -> np.ndarray:
        """Raw SCR sensor rows (num_envs, 79) of the ego cars."""
        return self._concat([t.world.sensors[t.ego] for t in self.tasks])

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if isinstance(seed, list | tuple):
            seed = seed[0] if seed else None
        super().reset(seed=seed)
        if seed is not None or not hasattr(self, "_seeded"):
            self._seeded = True
            for task in self.tasks:
                task.reseed(int(self.np_random.integers(2**63)))
        envs = self._all
        if options and "reset_mask" in options:
            envs = np.flatnonzero(np.asarray(options["reset_mask"], dtype=bool))
        if envs.size == self.num_envs:
            self.steps_on_track = 0
        for task, local in zip(self.tasks, self._split(envs), strict=True):
            task.reset_envs(local)
        return self._observe(), self._info()

    def _observe(self) -> np.ndarray:
        return self._concat([t.observe() for t in self.tasks])

    def _info(self) -> dict[str, Any]:
        return self._concat([t.info() for t in self.tasks])

    def _rotating(self) -> list[bool]:
        """Which tasks draw a new track after this step: task i every ``new_track_every``
        steps, task i's redraws ``i / tracks_at_once`` of that period after task 0's."""
        every = self.config.new_track_every
        if not every:
            return [False] * len(self.tasks)
        if len(self.tasks) == 1:
            return [self.steps_on_track >= every]
        k, n = len(self.tasks), self.steps_on_track
        offsets = [i * every // k for i in range(k)]
        return [n > off and (n - off) % every == 0 for off in offsets]

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        t0 = time.perf_counter()
        if len(self.tasks) == 1:
            results = [self.task.step(self.task.check_actions(actions))]
        else:
            a = np.asarray(actions)
            if a.shape[:1] != (self.num_envs,):
                raise ValueError(f"actions must have {self.num_envs} rows, got shape {a.shape}")
            b = self._bounds
            results = [
                task.step(task.check_actions(a[b[i] : b[i + 1]]))
                for i, task in enumerate(self.tasks)
            ]
        t1 = time.perf_counter()
        info = self._info()
        terminated = self._concat([r.terminated for r in results]).copy()
        truncated = self._concat([r.truncated for r in results]).copy()
        self.steps_on_track += 1
        rotating = self._rotating()
        b = self._bounds
        for i, rotate in enumerate(rotating):
            if rotate:
                part = slice(b[i], b[i + 1])
                truncated[part] |= ~terminated[part]
        reward = self._concat([r.reward for r in results]).copy()
        info["reward_terms"] = {
            k: self._concat([r.terms[k] for r in results]).copy() for k in results[0].terms
        }
        done = terminated | truncated
        if done.any():
            final_obs = self._observe()
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            info["final_info"] = {k: v.copy() for k, v in info.items() if k != "final_obs"}
            info["_final_info"] = done.copy()
            for task, rotate, local in zip(
                self.tasks, rotating, self._split(np.flatnonzero(done)), strict=True
            ):
                if rotate:
                    task.new_track()
                task.reset_envs(local)
            if len(self.tasks) == 1 and rotating[0]:
                self.steps_on_track = 0
            fresh = self._info()
            for k, v in fresh.items():
                info[k] = np.where(done, v, info[k]) if k in info else v
        obs = self._observe()
        self.phase_s["sim"] += t1 - t0
        self.phase_s["observation"] += time.perf_counter() - t1
        return obs, reward, terminated, truncated, info


def make_vec(env_id: str, num_envs: int = 1, **kwargs: Any) -> DrivingVectorEnv:
    """A natively batched vector env of a registered kerb env id (``kerb/LaneKeeping-v0``, ...)."""
    spec = gym.spec(env_id)
    if not spec.id.startswith("kerb/"):
        raise ValueError(f"kerb.make_vec builds kerb envs only, got {env_id!r}")
    merged = {**spec.kwargs, **kwargs}
    return DrivingVectorEnv(num_envs, **merged)


def env_spaces(env_id: str, **kwargs: Any) -> tuple[gym.Space, gym.Space]:
    """The (observation, action) spaces of one sub-environment of ``env_id`` with ``kwargs``:
    what an agent for that env is built for."""
    # One group is enough to know the spaces (on one track, however many at once).
    cars = int({**gym.spec(env_id).kwargs, **kwargs}.get("learnt_cars", 1))
    probe = make_vec(env_id, cars, **{**kwargs, "tracks_at_once": 1})
    try:
        return probe.single_observation_space, probe.single_action_space
    finally:
        probe.close()
