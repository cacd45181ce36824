"""The single Gymnasium environment over a one-group world."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from kerb.envs.core import DrivingTask, TaskConfig
from kerb.sim import car as car_model
from kerb.sim import render as sim_render


def observation_space(task: DrivingTask) -> gym.spaces.Space:
    """The single-env observation space of a task."""
    if task.config.pixels:
        shape = (task.ego_view.height_px, task.ego_view.width_px, 3)
        return gym.spaces.Box(0, 255, shape=shape, dtype=np.uint8)
    low = np.minimum(task.obs_spec.low, 0.0)
    return gym.spaces.Box(low, task.obs_spec.high, dtype=np.float32)


def action_space(task: DrivingTask) -> gym.spaces.Box:
    """[steer, accel, brake] (+ gear in manual mode), steer +1 = full left."""
    return gym.spaces.Box(task.action_low, task.action_high, dtype=np.float32)


class DrivingEnv(gym.Env):
    """Lane keeping (and its pixel, flicker and traffic variants) on the embedded simulator.

    Keywords are those of :class:`kerb.envs.core.TaskConfig`, e.g. ``track="g-track-1"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = TaskConfig.from_kwargs(**kwargs)
        if self.config.learnt_cars > 1:
            raise ValueError(
                f"learnt_cars={self.config.learnt_cars}: one gymnasium env drives one car; "
                "several learnt cars are a PettingZoo env (kerb.make_parallel) or a vector env "
                "of learnt_cars sub-environments per track (kerb.make_vec)"
            )
        self.render_mode = render_mode
        self.task = DrivingTask(self.config, num_envs=1)
        self.observation_space = observation_space(self.task)
        self.action_space = action_space(self.task)
        self._trail: list[tuple[float, float]] = []
        self._scene: sim_render.SceneRenderer | None = None
        self._scene_track = None

    @property
    def world(self):  # noqa: ANN201
        """The simulator world under this env (one group)."""
        return self.task.world

    @property
    def track(self):  # noqa: ANN201
        return self.task.track

    def scr_sensors(self) -> np.ndarray:
        """The ego car's raw SCR sensor row (79,), as an SCR server would send it."""
        return self.task.world.sensors[self.task.ego[0]].copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None or not hasattr(self, "_seeded"):
            self._seeded = True
            self.task.reseed(int(self.np_random.integers(2**63)))
        elif self.config.track == "random":
            self.task.reseed(int(self.task.rng.integers(2**63)))
        self.task.reset_envs(np.zeros(1, dtype=np.int64))
        self._trail = []
        return self.task.observe()[0], self.task.info(0)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = self.task.check_actions(action)
        res = self.task.step(a)
        info = self.task.info(0)
        info["reward_terms"] = {k: float(v[0]) for k, v in res.terms.items()}
        if self.render_mode is not None:
            st = self.task.world.state
            self._trail.append((float(st[0, car_model.X]), float(st[0, car_model.Y])))
        return (
            self.task.observe()[0],
            float(res.reward[0]),
            bool(res.terminated[0]),
            bool(res.truncated[0]),
            info,
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        return render_scene(self)


def render_scene(env: DrivingEnv) -> np.ndarray:
    """A frame (H, W, 3) uint8: the chase camera, or the whole track with every car."""
    w = env.task.world
    st = w.state
    x, y, yaw = st[:, car_model.X], st[:, car_model.Y], st[:, car_model.YAW]
    if env.config.render_view == "scene":
        if env._scene is None or env._scene_track is not env.task.track:
            env._scene = sim_render.SceneRenderer(env.task.track)
            env._scene_track = env.task.track
        trail = np.asarray(env._trail, dtype=np.float64).reshape(-1, 2)
        return env._scene.draw(
            x, y, yaw, trail=trail if len(trail) > 1 else None,
            car_length=w.params.length_m, car_width=w.params.width_m,
        )  # fmt: skip
    return sim_render.render_chase(
        env.task.track.table, w.piece, x, y, yaw, w.group_start, 0, w.params.length_m,
        w.params.width_m,
    )  # fmt: skip
