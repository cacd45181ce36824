"""``kerb/TorcsSCR-v0``: the lane-keeping task over any SCR server (real TORCS, ``kerb serve``).

Observations, rewards and episode ends are those of the embedded envs, computed from the
server's sensor message: the observation is :class:`~kerb.envs.observations.ObservationSpec`
applied to the parsed 79-value row, and the reward terms and termination rules are the same
compiled kernel (:func:`kerb.envs.step_kernel.task_outcome`, on a batch of one). What the
server does not send is derived from what it does: a lap is counted when ``curLapTime`` restarts
after a lap time was recorded (``lastLapTime`` > 0), and a collision is a ``damage`` increase.

``reset()`` identifies with the server (or, during an episode, asks for a restart with
``meta 1`` and identifies again); ``step()`` sends one reply and reads the next sensors. A
``***shutdown***`` (race over) ends the episode as truncated, and the next ``reset()``
reconnects. A server that does not answer raises :class:`kerb.scr.client.SCRConnectionError`,
naming host and port, after ``connect_timeout_s`` (handshake) or ``reply_timeout_s`` (a step).
"""

from __future__ import annotations

import contextlib
from typing import Any

import gymnasium as gym
import numpy as np

from kerb.envs.core import TaskConfig
from kerb.envs.observations import ObservationSpec
from kerb.envs.rewards import TERMS, RewardSpec
from kerb.envs.step_kernel import first_bad_action, task_outcome
from kerb.scr import codec
from kerb.scr.client import SCRClient, SCRConnectionError
from kerb.sim import car as car_model
from kerb.sim.scr_fields import COL, DEFAULT_TRACK_ANGLES_DEG, N_SENSORS

CLIENT_OPTIONS: tuple[str, ...] = (
    "obs_keys",
    "reward",
    "reward_weights",
    "pedal",
    "gear",
    "max_steps",
    "max_laps",
    "no_progress_steps",
    "min_progress_m",
    "terminate_off_track",
    "backward_speed_kmh",
    "speed_limit_kmh",
    "terminate_on_collision",
    "terminate_on_stall",
    "track_angles_deg",
)
"""The :class:`~kerb.envs.core.TaskConfig` options this env takes; the others (track, start,
noise, opponents, pixels, ...) belong to the server."""

NO_FOCUS_DEG = 360.0
"""Focus direction sent when no focus reading is wanted (outside [-90, 90])."""
DT_S = 0.02
"""Simulated time per SCR step [s]."""


class TorcsSCREnv(gym.Env):
    """Lane keeping over the SCR protocol (see the module docstring).

    ``host``, ``port``: the server. ``connect_timeout_s`` bounds the handshake (and the wait
    for the first sensors), ``reply_timeout_s`` each step's wait [s]. ``focus_deg``: the focus
    direction to ask for [deg], None for no focus reading. The other keywords are the
    :data:`CLIENT_OPTIONS` of the embedded envs. With ``gear="auto"`` the env shifts on the
    client side from the ``rpm`` sensor (up above 8200, down below 5000 rpm, at most every
    0.5 s); a server with its own automatic gearbox (``kerb serve --auto-gear``) ignores it.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 3001,
        connect_timeout_s: float = 10.0,
        reply_timeout_s: float = 10.0,
        init_retry_s: float = 1.0,
        client_id: str = codec.DEFAULT_ID,
        focus_deg: float | None = None,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"kerb/TorcsSCR-v0 does not render, got render_mode={render_mode!r}")
        server_side = sorted(k for k in kwargs if k not in CLIENT_OPTIONS)
        if server_side:
            known = set(TaskConfig.__dataclass_fields__)
            bad = [k for k in server_side if k not in known]
            if bad:
                raise TypeError(
                    f"unknown kerb/TorcsSCR-v0 option(s) {', '.join(bad)}; "
                    f"options: host, port, connect_timeout_s, reply_timeout_s, init_retry_s, "
                    f"client_id, focus_deg, {', '.join(CLIENT_OPTIONS)}"
                )
            raise TypeError(
                f"option(s) {', '.join(server_side)} are the SCR server's to set "
                "(e.g. kerb serve --track T), not kerb/TorcsSCR-v0's"
            )
        self.config = TaskConfig.from_kwargs(**kwargs)
        cfg = self.config
        self.focus_deg = NO_FOCUS_DEG if focus_deg is None else float(focus_deg)
        self.client = SCRClient(
            host,
            port,
            client_id=client_id,
            angles=cfg.track_angles_deg or DEFAULT_TRACK_ANGLES_DEG,
            connect_timeout_s=connect_timeout_s,
            reply_timeout_s=reply_timeout_s,
            init_retry_s=init_retry_s,
        )
        self.obs_spec = ObservationSpec.from_keys(cfg.obs_keys)
        self.reward_spec = RewardSpec.from_weights(dict(cfg.reward_weights), cfg.reward)
        self.manual_gear = cfg.gear == "manual"
        names, low, high = (
            (["steer", "pedal"], [-1.0, -1.0], [1.0, 1.0])
            if cfg.pedal
            else (["steer", "accel", "brake"], [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0])
        )
        if self.manual_gear:
            names, low, high = [*names, "gear"], [*low, -1.0], [*high, 6.0]
        self.action_names = names
        self._low = np.array(low, dtype=np.float64)
        self._high = np.array(high, dtype=np.float64)
        self.action_space = gym.spaces.Box(
            self._low.astype(np.float32), self._high.astype(np.float32), dtype=np.float32
        )
        self.observation_space = gym.spaces.Box(
            np.minimum(self.obs_spec.low, 0.0), self.obs_spec.high, dtype=np.float32
        )
        self._weights = self.reward_spec.vector
        self._limits = np.array(
            [
                np.inf if cfg.speed_limit_kmh is None else cfg.speed_limit_kmh / 3.6,
                cfg.backward_speed_kmh / 3.6,
                cfg.min_progress_m,
                cfg.no_progress_steps,
                cfg.max_steps,
                0 if cfg.max_laps is None else cfg.max_laps,
            ],
            dtype=np.float64,
        )
        self._flags = np.array(
            [cfg.terminate_off_track, cfg.terminate_on_collision, cfg.terminate_on_stall]
        )
        self._car = car_model.CarParams()
        self._rows = np.zeros((1, N_SENSORS))
        self._ego = np.zeros(1, dtype=np.int64)
        self._obs = np.zeros((1, self.obs_spec.size), dtype=np.float32)
        self._running = False
        self._reset_counters()
        self.last_report: codec.ParseReport | None = None
        """What the parser found in the last sensor message."""

    # --- episode bookkeeping -----------------------------------------------------------------

    def _reset_counters(self) -> None:
        self._collided = np.zeros(1, dtype=np.bool_)
        self._dist = np.zeros(1)
        self._laps = np.zeros(1, dtype=np.int64)
        self._prev_steer = np.zeros(1)
        self._progress_mark = np.zeros(1)
        self._no_progress = np.zeros(1, dtype=np.int64)
        self._steps = np.zeros(1, dtype=np.int64)
        self._collisions = np.zeros(1, dtype=np.int64)
        self._terms = np.zeros((1, len(TERMS)))
        self._reward = np.zeros(1)
        self._terminated = np.zeros(1, dtype=np.bool_)
        self._truncated = np.zeros(1, dtype=np.bool_)
        self._gear = 1
        self._since_shift_s = self._car.shift_hold_s

    def scr_sensors(self) -> np.ndarray:
        """The last sensor row (79,) received from the server."""
        return self._rows[0].copy()

    def _observe(self) -> np.ndarray:
        return self.obs_spec.build(self._rows, self._obs)[0].copy()

    def _info(self) -> dict[str, Any]:
        row = self._rows[0]
        pos = float(row[COL["trackPos"]])
        return {
            "laps": int(self._laps[0]),
            "lap_time_s": float(row[COL["lastLapTime"]]),
            "cur_lap_time_s": float(row[COL["curLapTime"]]),
            "dist_raced_m": float(row[COL["distRaced"]]),
            "dist_from_start_m": float(row[COL["distFromStart"]]),
            "track_pos": pos,
            "speed_kmh": float(row[COL["speedX"]]),
            "angle": float(row[COL["angle"]]),
            "off_track": abs(pos) > 1.0,
            "collision": bool(self._collided[0]),
            "collisions": int(self._collisions[0]),
            "damage": float(row[COL["damage"]]),
            "steps": int(self._steps[0]),
        }

    def _first_sensors(self) -> None:
        timeout = self.client.connect_timeout_s
        while True:
            msg = self.client.read(timeout)
            if msg.kind == "sensors":
                self._rows[0] = msg.row
                self.last_report = msg.report
                return
            if msg.kind != "identified":
                raise SCRConnectionError(
                    f"the SCR server at {self.client.where} sent ***{msg.kind}*** instead of "
                    "the first sensors"
                )

    # --- gymnasium API -----------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if self._running and self.client.identified:
            wait = min(self.client.reply_timeout_s, self.client.connect_timeout_s)
            self.client.restart(wait)
        self._running = False
        self.client.identify()
        self._first_sensors()
        self._running = True
        self._reset_counters()
        row = self._rows[0]
        self._dist[0] = row[COL["distRaced"]]
        self._prev_damage = float(row[COL["damage"]])
        self._prev_cur_lap = float(row[COL["curLapTime"]])
        self._gear = max(1, int(round(row[COL["gear"]])))
        return self._observe(), self._info()

    def _check_action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != self._low.shape:
            raise ValueError(
                f"action must have shape ({self._low.size},) [{', '.join(self.action_names)}], "
                f"got {np.shape(action)}"
            )
        code, _, comp = first_bad_action(a.reshape(1, -1), self._low, self._high)
        if code == 1:
            raise ValueError(f"action contains NaN or inf: {a.tolist()}")
        if code == 2:
            raise ValueError(
                f"action {self.action_names[comp]} = {a[comp]} is out of range "
                f"[{self._low[comp]}, {self._high[comp]}]"
            )
        return np.clip(a, self._low, self._high)

    def _auto_gear(self) -> int:
        """Client-side automatic gearbox from the rpm sensor. Before the start (``curLapTime``
        < 0, when TORCS holds the car in neutral and its engine revs freely) it stays in first."""
        p = self._car
        g = self._gear
        self._since_shift_s += DT_S
        rpm = float(self._rows[0, COL["rpm"]])
        new = g
        if float(self._rows[0, COL["curLapTime"]]) < 0.0 or g < 1:
            new = 1
        elif self._since_shift_s >= p.shift_hold_s:
            if g < len(p.gear_ratios) and rpm > p.upshift_rpm:
                new = g + 1
            elif g > 1 and rpm < p.downshift_rpm:
                new = g - 1
        if new != g:
            self._since_shift_s = 0.0
        self._gear = new
        return new

    def _actions(self, a: np.ndarray) -> codec.Actions:
        steer = float(a[0])
        if self.config.pedal:
            accel, brake = max(float(a[1]), 0.0), max(-float(a[1]), 0.0)
        else:
            accel, brake = float(a[1]), float(a[2])
        gear = int(np.rint(a[-1])) if self.manual_gear else self._auto_gear()
        return codec.Actions(accel, brake, gear, steer, 0.0, self.focus_deg, 0)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Send ``action`` and read the next sensors. When the server answers
        ``***shutdown***`` or ``***restart***`` instead, the episode ends as truncated with
        reward 0, the previous observation and ``info["scr_event"]`` naming the message."""
        if not self._running:
            raise RuntimeError("call reset() before step() (the episode ended or never started)")
        acts = self._actions(self._check_action(action))
        self.client.send_actions(acts)
        while True:
            msg = self.client.read()
            if msg.kind != "identified":
                break
        if msg.kind in ("shutdown", "restart"):
            self._running = False
            if msg.kind == "shutdown":
                self.client.close()
            info = self._info()
            info["scr_event"] = msg.kind
            info["reward_terms"] = {name: 0.0 for name in TERMS}
            return self._observe(), 0.0, False, True, info
        self._rows[0] = msg.row
        self.last_report = msg.report
        row = self._rows[0]
        damage = float(row[COL["damage"]])
        self._collided[0] = damage > self._prev_damage
        self._prev_damage = damage
        cur_lap = float(row[COL["curLapTime"]])
        if cur_lap < self._prev_cur_lap and row[COL["lastLapTime"]] > 0.0:
            self._laps[0] += 1
        self._prev_cur_lap = cur_lap
        self._dist[0] = row[COL["distRaced"]]
        # The steering the server applied: the value as sent (3 decimals).
        steer = np.array([float(f"{acts.steer:.{codec.ACTION_DECIMALS}f}")])
        task_outcome(
            self._rows, self._ego, self._collided, self._dist, self._laps, steer,
            self._prev_steer, self._progress_mark, self._no_progress, self._steps,
            self._collisions, self._weights, self._limits, self._flags, self._terms,
            self._reward, self._terminated, self._truncated,
        )  # fmt: skip
        info = self._info()
        info["reward_terms"] = {name: float(self._terms[0, j]) for j, name in enumerate(TERMS)}
        return (
            self._observe(),
            float(self._reward[0]),
            bool(self._terminated[0]),
            bool(self._truncated[0]),
            info,
        )

    def close(self) -> None:
        """Give the car back (``meta 1`` when an episode runs) and close the socket."""
        if self._running and self.client.identified:
            with contextlib.suppress(SCRConnectionError):
                self.client.send_actions(codec.Actions(meta=1))
        self._running = False
        self.client.close()
        super().close()
