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
    drawn once per seeded reset and shared by all sub-environments.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int, **kwargs: Any) -> None:
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.config = TaskConfig.from_kwargs(**kwargs)
        self.task = DrivingTask(self.config, num_envs=self.num_envs)
        self.single_observation_space = observation_space(self.task)
        self.single_action_space = action_space(self.task)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._all = np.arange(self.num_envs, dtype=np.int64)
        self.steps_on_track = 0
        """Vector steps since the current procedural track was drawn (``new_track_every``)."""
        self.phase_s = {"sim": 0.0, "observation": 0.0}
        """Seconds spent in ``step`` advancing the world and its rewards (``sim``) and building
        observations and infos (``observation``: resets of ended episodes included)."""

    @property
    def world(self):  # noqa: ANN201
        return self.task.world

    def scr_sensors(self) -> np.ndarray:
        """Raw SCR sensor rows (num_envs, 79) of the ego cars."""
        return self.task.world.sensors[self.task.ego]

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if isinstance(seed, list | tuple):
            seed = seed[0] if seed else None
        super().reset(seed=seed)
        if seed is not None or not hasattr(self, "_seeded"):
            self._seeded = True
            self.task.reseed(int(self.np_random.integers(2**63)))
        envs = self._all
        if options and "reset_mask" in options:
            envs = np.flatnonzero(np.asarray(options["reset_mask"], dtype=bool))
        if envs.size == self.num_envs:
            self.steps_on_track = 0
        self.task.reset_envs(envs)
        return self.task.observe(), self.task.info()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        t0 = time.perf_counter()
        a = self.task.check_actions(actions)
        res = self.task.step(a)
        t1 = time.perf_counter()
        info = self.task.info()
        terminated = res.terminated.copy()
        truncated = res.truncated.copy()
        self.steps_on_track += 1
        rotate = 0 < self.config.new_track_every <= self.steps_on_track
        if rotate:
            truncated |= ~terminated
        reward = res.reward.copy()
        info["reward_terms"] = {k: v.copy() for k, v in res.terms.items()}
        done = terminated | truncated
        if done.any():
            ended = np.flatnonzero(done)
            final_obs = self.task.observe()
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            info["final_info"] = {k: v.copy() for k, v in info.items() if k != "final_obs"}
            info["_final_info"] = done.copy()
            if rotate:
                self.task.new_track()
                self.steps_on_track = 0
            self.task.reset_envs(ended)
            fresh = self.task.info()
            for k, v in fresh.items():
                info[k] = np.where(done, v, info[k]) if k in info else v
        obs = self.task.observe()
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
    probe = make_vec(env_id, 1, **kwargs)
    try:
        return probe.single_observation_space, probe.single_action_space
    finally:
        probe.close()
