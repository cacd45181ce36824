"""Many learnt cars on one track as a PettingZoo ``ParallelEnv``: one agent per car.

Every car reads its own SCR observation (the ``traffic`` keys by default: lane keeping's 29
values and the 36 sectors of the opponents sensor, which sees the other cars, learnt or
scripted), gets its own reward from the same terms as the single-car task, and ends on its own:
leaving the road terminates it; with ``off_track="reset"`` it is put back on the road instead
(standing, where no car is near) and drives on as the same agent, the step's off-track penalty
in its reward and ``info["respawned"]`` True. A car that is removed is parked far off the
track, out of the others' way. All agents are truncated together after ``max_steps`` steps.

``num_scripted`` scripted opponents may share the track (the mixed mode); they start on the
grid behind the learnt cars and drive at the ``opponent_speed_kmh`` range.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from kerb.envs.core import DrivingTask, TaskConfig
from kerb.envs.driving_env import action_space, observation_space
from kerb.sim import car as car_model
from kerb.sim import render as sim_render

OFF_TRACK_MODES = ("remove", "reset")
PARK_OFFSET_M = 5000.0
"""A removed car is parked this far [m] beyond the track's bounding box, standing."""


class MultiCarParallelEnv(ParallelEnv):
    """``num_cars`` learnt cars (agents ``car_0`` ...) and ``num_scripted`` scripted ones on one
    track; see the module docstring. ``kwargs`` are :class:`~kerb.envs.core.TaskConfig` keys."""

    metadata = {"name": "kerb_multicar_v0", "render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        num_cars: int = 8,
        *,
        num_scripted: int = 0,
        off_track: str = "remove",
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        if off_track not in OFF_TRACK_MODES:
            raise ValueError(f"off_track must be one of {', '.join(OFF_TRACK_MODES)}, got "
                             f"{off_track!r}")  # fmt: skip
        if int(num_cars) != num_cars or num_cars < 1:
            raise ValueError(f"num_cars must be a positive integer, got {num_cars!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        kwargs.setdefault("start", "start_line")
        kwargs.setdefault("obs_keys", "traffic")
        self.config = TaskConfig.from_kwargs(
            **{**kwargs, "learnt_cars": int(num_cars), "num_opponents": int(num_scripted)}
        )
        self.task = DrivingTask(self.config, num_envs=int(num_cars))
        self.off_track = off_track
        self.render_mode = render_mode
        self.possible_agents = [f"car_{i}" for i in range(int(num_cars))]
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self._obs_space = observation_space(self.task)
        self._act_space = action_space(self.task)
        self._idle = np.zeros(self.task.action_dim)
        if self.config.pedal:
            self._idle[1] = -1.0  # a parked car brakes
        self._rng = np.random.default_rng()
        self._seeded = False
        self._t = 0
        self._scene: sim_render.SceneRenderer | None = None
        self._scene_track = None

    def observation_space(self, agent: str) -> gym.Space:
        """Every agent's observation space (one object, the same on every call)."""
        return self._obs_space

    def action_space(self, agent: str) -> gym.Space:
        """Every agent's action space (one object, the same on every call)."""
        return self._act_space

    # --- episodes -------------------------------------------------------------------------

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None or not self._seeded:
            self._seeded = True
            self._rng = np.random.default_rng(seed)
            self.task.reseed(int(self._rng.integers(2**63)))
        self.task.reset_envs(np.arange(self.task.num_envs))
        self.agents = list(self.possible_agents)
        self._actions = np.tile(self._idle, (self.task.num_envs, 1))
        self._t = 0
        return self._observations(), self._infos()

    def step(
        self, actions: dict[str, np.ndarray]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        if not self.agents:
            raise RuntimeError("step() after every agent is done: call reset()")
        a = self._actions
        for agent in self.agents:
            if agent not in actions:
                raise ValueError(f"no action for {agent}: every live agent acts each step")
            a[self.agent_index[agent]] = np.asarray(actions[agent], dtype=np.float64).ravel()
        result = self.task.step(self.task.check_actions(a))
        self._t += 1
        horizon = self._t >= self.config.max_steps
        w = self.task.world
        rewards: dict[str, float] = {}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        respawned: list[str] = []
        for ag in self.agents:
            i = self.agent_index[ag]
            rewards[ag] = float(result.reward[i])
            term, trunc = bool(result.terminated[i]), bool(result.truncated[i])
            finished = self.config.max_laps is not None and (
                w.best_laps[self.task.ego[i]] >= self.config.max_laps
            )
            if horizon:
                term, trunc = term, not term
            elif (term or trunc) and not finished and self.off_track == "reset":
                respawned.append(ag)
                term = trunc = False
            terminations[ag], truncations[ag] = term, trunc
        if respawned:
            self.task.reset_envs(np.array([self.agent_index[ag] for ag in respawned]))
        obs = self._observations()
        infos = self._infos(set(respawned))
        done = [ag for ag in self.agents if terminations[ag] or truncations[ag]]
        if done:
            self._park(np.array([self.agent_index[ag] for ag in done]))
        self.agents = [ag for ag in self.agents if ag not in done]
        return obs, rewards, terminations, truncations, infos

    def _park(self, envs: np.ndarray) -> None:
        """Move the cars of ``envs`` far off the track, standing, braking."""
        w = self.task.world
        cars = self.task.ego[envs]
        xy = self.task.track.pose(np.zeros(1), np.zeros(1))
        x0 = float(np.max(np.abs(w.state[:, car_model.X]))) + PARK_OFFSET_M
        for k, car in enumerate(cars):
            w.state[car, :] = 0.0
            w.state[car, car_model.X] = x0 + 20.0 * k
            w.state[car, car_model.Y] = float(xy[1][0])
        self._actions[envs] = self._idle

    # --- views ----------------------------------------------------------------------------

    def _observations(self) -> dict[str, np.ndarray]:
        obs = self.task.observe()
        return {ag: obs[self.agent_index[ag]] for ag in self.agents}

    def _infos(self, respawned: set[str] | None = None) -> dict[str, dict[str, Any]]:
        out = {}
        for ag in self.agents:
            info = self.task.info(self.agent_index[ag])
            info["respawned"] = ag in (respawned or ())
            out[ag] = info
        return out

    def state(self) -> np.ndarray:
        """Every car's pose and speed (N, 4): x, y [m], yaw [rad], forward speed [m/s]."""
        st = self.task.world.state
        cols = [car_model.X, car_model.Y, car_model.YAW, car_model.VX]
        return st[:, cols].astype(np.float32)

    def render(self) -> np.ndarray | None:
        """The whole track with every car (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        if self._scene is None or self._scene_track is not self.task.track:
            self._scene = sim_render.SceneRenderer(self.task.track)
            self._scene_track = self.task.track
        w = self.task.world
        st = w.state
        return self._scene.draw(
            st[:, car_model.X], st[:, car_model.Y], st[:, car_model.YAW], trail=None,
            car_length=w.params.length_m, car_width=w.params.width_m,
        )  # fmt: skip

    def close(self) -> None:
        self.agents = []
