"""The batched world: N cars on one track, advanced together, with the SCR sensors of every car.

Cars are stored in groups of equal size: group g holds cars ``g * cars_per_group`` to
``(g + 1) * cars_per_group - 1``. Cars of different groups never see or touch each other, so one
world holds the independent copies of a vector environment; car 0 of a group is its ego car.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import prange

from kerb.sim import car as car_model
from kerb.sim import sensors as scr_sensors
from kerb.sim import track as trk
from kerb.sim import traffic
from kerb.sim._jit import PARALLEL_MIN_CARS, serial_and_parallel
from kerb.sim.scr_fields import (
    COL,
    DEFAULT_TRACK_ANGLES_DEG,
    MAX_RANGE_M,
    N_SENSORS,
    SLICES,
)

COL_ANGLE = COL["angle"]
COL_CUR_LAP = COL["curLapTime"]
COL_DAMAGE = COL["damage"]
COL_DIST_FROM_START = COL["distFromStart"]
COL_DIST_RACED = COL["distRaced"]
COL_FUEL = COL["fuel"]
COL_GEAR = COL["gear"]
COL_LAST_LAP = COL["lastLapTime"]
COL_RACE_POS = COL["racePos"]
COL_RPM = COL["rpm"]
COL_SPEED_X = COL["speedX"]
COL_SPEED_Y = COL["speedY"]
COL_SPEED_Z = COL["speedZ"]
COL_TRACK_POS = COL["trackPos"]
COL_SPIN = COL["wheelSpinVel"]
COL_Z = COL["z"]


ACTION_LOW = np.array([-1.0, 0.0, 0.0, -1.0, 0.0])
"""Lower bounds of the world's action columns: steer, accel, brake, gear, clutch."""
ACTION_HIGH = np.array([1.0, 1.0, 1.0, 6.0, 1.0])
"""Upper bounds of the world's action columns."""


@dataclass(frozen=True)
class WorldConfig:
    """Simulation settings shared by every car of a world."""

    dt_s: float = 0.02
    """Control period [s] (50 Hz, as TORCS robots)."""
    substeps: int = 10
    """Physics sub-steps per control period (TORCS: 0.002 s)."""
    track_angles_deg: tuple[float, ...] = DEFAULT_TRACK_ANGLES_DEG
    """Rangefinder angles [deg], SCR convention: positive to the car's right."""
    noisy: bool = False
    """Multiplicative Gaussian sensor noise as TORCS's ``-noisy`` (track, opponents, focus)."""
    offtrack_grip: float = 0.6
    """Tyre grip multiplier off the road (grass)."""
    offtrack_rolling: float = 0.06
    """Extra rolling-resistance coefficient off the road."""
    ride_height_m: float = 0.33
    """The ``z`` sensor: height of the centre of mass above the road [m]."""
    collisions: bool = True
    """Detect and resolve car-to-car contacts (groups with more than one car)."""
    car: car_model.CarParams = field(default_factory=car_model.CarParams)


def _track_update_impl(  # noqa: PLR0913
    table, length, state, piece, s, t, prev_s, dist_raced, laps, best_laps, cur_lap_time,
    last_lap_time, grip, rolling, grade, offtrack_grip, offtrack_rolling, dt, lap_done,
    lap_started,
):  # fmt: skip
    for i in prange(state.shape[0]):
        p, si, ti = trk.locate(table, state[i, car_model.X], state[i, car_model.Y], piece[i])
        ds = si - prev_s[i]
        if ds > 0.5 * length:
            ds -= length
        elif ds < -0.5 * length:
            ds += length
        cur_lap_time[i] += dt
        lap_done[i] = False
        if ds > 0.0 and si < prev_s[i] and not lap_started[i]:
            # A car placed away from the line is on the grid: its first crossing starts lap 1.
            lap_started[i] = True
            cur_lap_time[i] = 0.0
        elif ds > 0.0 and si < prev_s[i]:
            laps[i] += 1
            if laps[i] > best_laps[i]:
                best_laps[i] = laps[i]
                last_lap_time[i] = cur_lap_time[i]
                cur_lap_time[i] = 0.0
                lap_done[i] = True
        elif ds < 0.0 and si > prev_s[i] and lap_started[i]:
            laps[i] -= 1
        dist_raced[i] += ds
        prev_s[i] = si
        piece[i] = p
        s[i] = si
        t[i] = ti
        grade[i] = table[p, trk.GRADE]
        if abs(ti) > 0.5 * table[p, trk.WIDTH]:
            grip[i] = offtrack_grip
            rolling[i] = offtrack_rolling
        else:
            grip[i] = 1.0
            rolling[i] = 0.0


def _fill_scalars_impl(table, state, gear, piece, s, t, dist_raced, cur_lap_time,
                       last_lap_time, damage, group_start, laps, z, out):  # fmt: skip
    n_groups = group_start.shape[0] - 1
    for g in prange(n_groups):
        lo = group_start[g]
        hi = group_start[g + 1]
        for i in range(lo, hi):
            p = piece[i]
            heading = trk.heading_at(table, p, s[i])
            out[i, COL_ANGLE] = trk.wrap_angle(heading - state[i, car_model.YAW])
            out[i, COL_CUR_LAP] = cur_lap_time[i]
            out[i, COL_DAMAGE] = damage[i]
            out[i, COL_DIST_FROM_START] = s[i]
            out[i, COL_DIST_RACED] = dist_raced[i]
            out[i, COL_FUEL] = state[i, car_model.FUEL]
            out[i, COL_GEAR] = gear[i]
            out[i, COL_LAST_LAP] = last_lap_time[i]
            out[i, COL_RPM] = state[i, car_model.RPM]
            out[i, COL_SPEED_X] = state[i, car_model.VX] * 3.6
            out[i, COL_SPEED_Y] = state[i, car_model.VY] * 3.6
            out[i, COL_SPEED_Z] = 0.0
            out[i, COL_TRACK_POS] = 2.0 * t[i] / table[p, trk.WIDTH]
            out[i, COL_SPIN] = state[i, car_model.SPIN_FL]
            out[i, COL_SPIN + 1] = state[i, car_model.SPIN_FR]
            out[i, COL_SPIN + 2] = state[i, car_model.SPIN_RL]
            out[i, COL_SPIN + 3] = state[i, car_model.SPIN_RR]
            out[i, COL_Z] = z
            progress = laps[i] * 1e7 + s[i]
            pos = 1
            for j in range(lo, hi):
                if j != i and laps[j] * 1e7 + s[j] > progress:
                    pos += 1
            out[i, COL_RACE_POS] = pos


_track_update_serial, _track_update_parallel = serial_and_parallel(_track_update_impl)
_fill_scalars_serial, _fill_scalars_parallel = serial_and_parallel(_fill_scalars_impl)


class World:
    """N cars on one track, stepped together at 50 Hz with the full SCR sensor set.

    ``state`` (N, car.N_STATE), ``gear`` (N,) and ``sensors`` (N, 79) are the arrays the kernels
    work on; read sensors by name with :meth:`sensor`. ``num_groups`` independent groups of
    ``cars_per_group`` cars each.
    """

    def __init__(
        self,
        track: trk.Track,
        num_groups: int = 1,
        cars_per_group: int = 1,
        config: WorldConfig | None = None,
        seed: int | None = None,
    ) -> None:
        if num_groups < 1 or cars_per_group < 1:
            raise ValueError(
                f"a world needs at least one group of one car, got {num_groups} x {cars_per_group}"
            )
        self.config = config or WorldConfig()
        if len(self.config.track_angles_deg) != 19:
            raise ValueError(
                f"SCR has 19 rangefinders, got {len(self.config.track_angles_deg)} angles"
            )
        self.track = track
        self.num_groups = num_groups
        self.cars_per_group = cars_per_group
        n = num_groups * cars_per_group
        self.num_cars = n
        self.group_start = np.arange(0, n + 1, cars_per_group, dtype=np.int64)
        self.rng = np.random.default_rng(seed)
        self.params = self.config.car
        self.params_arr = self.params.to_array()
        self.state, self.gear = car_model.make_state(n, self.params)
        self.actions = np.zeros((n, car_model.N_ACTION), dtype=np.float64)
        self.auto_gear = np.ones(n, dtype=np.uint8)
        self.piece = np.zeros(n, dtype=np.int64)
        self.s = np.zeros(n)
        self.t = np.zeros(n)
        self.prev_s = np.zeros(n)
        self.dist_raced = np.zeros(n)
        self.laps = np.zeros(n, dtype=np.int64)
        self.best_laps = np.zeros(n, dtype=np.int64)
        self.lap_done = np.zeros(n, dtype=np.bool_)
        self.lap_started = np.ones(n, dtype=np.bool_)
        self.cur_lap_time = np.zeros(n)
        self.last_lap_time = np.zeros(n)
        self.damage = np.zeros(n)
        self.grip = np.ones(n)
        self.rolling = np.zeros(n)
        self.grade = np.zeros(n)
        """Road grade under each car, rise per metre [-] (the track's, at its piece)."""
        self.collided = np.zeros(n, dtype=np.bool_)
        self.collided_with = np.full(n, -1, dtype=np.int64)
        self.focus_request_deg = np.full(n, 360.0)
        self.focus_next_time = np.zeros(n)
        self.time_s = 0.0
        self.sensors = np.zeros((n, N_SENSORS), dtype=np.float64)
        self.track_angles_rad = scr_sensors.client_angles_to_rad(self.config.track_angles_deg)
        self.sensor_table = scr_sensors.sensor_table(track.table)
        parallel = n >= PARALLEL_MIN_CARS
        self._step_cars = car_model.step_cars_parallel if parallel else car_model.step_cars_serial
        self._track_update = _track_update_parallel if parallel else _track_update_serial
        self._fill_scalars = _fill_scalars_parallel if parallel else _fill_scalars_serial
        self._track_sensors = (
            scr_sensors.track_sensors_parallel if parallel else scr_sensors.track_sensors_serial
        )
        self._opponent_sensors = (
            scr_sensors.opponent_sensors_parallel
            if parallel
            else scr_sensors.opponent_sensors_serial
        )
        self._focus_sensors = (
            scr_sensors.focus_sensors_parallel if parallel else scr_sensors.focus_sensors_serial
        )
        self._track_out = np.empty((n, 19))
        self._opp_out = np.empty((n, 36))
        self._focus_out = np.empty((n, 5))
        self.place(np.arange(n), np.zeros(n), np.zeros(n), np.zeros(n))

    # --- placing cars -------------------------------------------------------------------

    def place(
        self,
        idx: np.ndarray,
        s: np.ndarray,
        t: np.ndarray,
        speed_mps: np.ndarray,
        yaw_offset: np.ndarray | float = 0.0,
    ) -> None:
        """Reset cars ``idx`` to centreline distance ``s`` [m], offset ``t`` [m, + left],
        heading along the track plus ``yaw_offset`` [rad], moving forward at ``speed_mps``.

        A car placed on the start line (s = 0) is timing its first lap; one placed elsewhere is
        on the grid: its first crossing of the line starts lap 1 (laps count full laps only)."""
        idx = np.asarray(idx, dtype=np.int64)
        s = np.broadcast_to(np.asarray(s, dtype=np.float64), idx.shape) % self.track.length
        t = np.broadcast_to(np.asarray(t, dtype=np.float64), idx.shape)
        x, y, h = self.track.pose(s, t)
        yaw = h + np.broadcast_to(np.asarray(yaw_offset, dtype=np.float64), idx.shape)
        speed = np.broadcast_to(np.asarray(speed_mps, dtype=np.float64), idx.shape)
        car_model.place_cars(self.state, self.gear, idx, x, y, yaw, speed, params=self.params)
        self.piece[idx] = self.track.piece_at(s)
        self.s[idx] = s
        self.t[idx] = t
        self.prev_s[idx] = s
        self.dist_raced[idx] = 0.0
        self.laps[idx] = 0
        self.best_laps[idx] = 0
        self.lap_done[idx] = False
        self.lap_started[idx] = s == 0.0
        self.cur_lap_time[idx] = 0.0
        self.last_lap_time[idx] = 0.0
        self.damage[idx] = 0.0
        self.collided[idx] = False
        self.collided_with[idx] = -1
        self.focus_next_time[idx] = 0.0
        self.actions[idx] = 0.0
        half = self.track.table[self.piece[idx], trk.WIDTH] / 2.0
        off = np.abs(t) > half
        self.grip[idx] = np.where(off, self.config.offtrack_grip, 1.0)
        self.rolling[idx] = np.where(off, self.config.offtrack_rolling, 0.0)
        self.grade[idx] = self.track.table[self.piece[idx], trk.GRADE]
        self.compute_sensors(idx)

    def update_grade(self) -> None:
        """Set every car's road grade from the piece it is on (after its state was restored)."""
        self.grade[:] = self.track.table[self.piece, trk.GRADE]

    # --- stepping -----------------------------------------------------------------------

    def step(self, actions: np.ndarray | None = None) -> None:
        """Advance every car by one control period with ``actions`` (N, 5): steer [-1, 1],
        accel [0, 1], brake [0, 1], gear (-1..6, used where ``auto_gear`` is 0), clutch [0, 1]."""
        if actions is not None:
            np.clip(actions, ACTION_LOW, ACTION_HIGH, out=self.actions)
        cfg = self.config
        self._step_cars(
            self.state, self.gear, self.actions, self.grip, self.rolling, self.grade,
            self.auto_gear, self.params_arr, cfg.dt_s, cfg.substeps,
        )  # fmt: skip
        if cfg.collisions and self.cars_per_group > 1:
            self._collide()
        self._track_update(
            self.track.table, self.track.length, self.state, self.piece, self.s, self.t,
            self.prev_s, self.dist_raced, self.laps, self.best_laps, self.cur_lap_time,
            self.last_lap_time, self.grip, self.rolling, self.grade, cfg.offtrack_grip,
            cfg.offtrack_rolling, cfg.dt_s, self.lap_done, self.lap_started,
        )  # fmt: skip
        self.time_s += cfg.dt_s
        self.compute_sensors()

    def _collide(self) -> None:
        st = self.state
        x, y, yaw = st[:, car_model.X], st[:, car_model.Y], st[:, car_model.YAW]
        n_pairs = traffic.detect_collisions(
            x, y, yaw, self.group_start, self.params.length_m, self.params.width_m,
            self.collided, self.collided_with,
        )  # fmt: skip
        if n_pairs == 0:
            return
        c, sn = np.cos(yaw), np.sin(yaw)
        vx = st[:, car_model.VX] * c - st[:, car_model.VY] * sn
        vy = st[:, car_model.VX] * sn + st[:, car_model.VY] * c
        xs, ys = np.ascontiguousarray(x), np.ascontiguousarray(y)
        traffic.resolve_collisions(
            xs, ys, np.ascontiguousarray(yaw), vx, vy, self.params.mass_kg, self.group_start,
            self.collided, self.collided_with, 0.3, self.damage,
            car_length=self.params.length_m, car_width=self.params.width_m,
        )  # fmt: skip
        st[:, car_model.X] = xs
        st[:, car_model.Y] = ys
        st[:, car_model.VX] = vx * c + vy * sn
        st[:, car_model.VY] = -vx * sn + vy * c

    def compute_sensors(self, cars: np.ndarray | None = None) -> None:
        """Fill :attr:`sensors` from the current state (called by :meth:`step`); with ``cars``
        only the rows of the groups holding them (what :meth:`place` changed: a car's
        opponents and race position are its group's), the others keep their readings."""
        if cars is None:
            self._sensors_of(None)
            return
        groups = np.unique(np.asarray(cars, dtype=np.int64) // self.cars_per_group)
        if groups.size * 2 >= self.num_groups:
            self._sensors_of(None)
            return
        rows = (groups[:, None] * self.cars_per_group + np.arange(self.cars_per_group)).ravel()
        self._sensors_of(rows)

    def _sensors_of(self, rows: np.ndarray | None) -> None:
        """The sensors of every car (``rows`` None) or of the cars ``rows`` (whole groups,
        in order), computed on copies of their state and written back."""
        if rows is None:
            n, pick = self.state.shape[0], slice(None)
            group_start = self.group_start
            track_out, opp_out, focus_out = self._track_out, self._opp_out, self._focus_out
            sensors = self.sensors
        else:
            n, pick = rows.shape[0], rows
            group_start = np.arange(0, n + 1, self.cars_per_group, dtype=np.int64)
            track_out, opp_out = np.empty((n, 19)), np.empty((n, 36))
            focus_out = np.empty((n, 5))
            sensors = self.sensors[rows]
        st = self.state[pick]
        piece = self.piece[pick]
        x, y, yaw = st[:, car_model.X], st[:, car_model.Y], st[:, car_model.YAW]
        self._fill_scalars(
            self.track.table, st, self.gear[pick], piece, self.s[pick], self.t[pick],
            self.dist_raced[pick], self.cur_lap_time[pick], self.last_lap_time[pick],
            self.damage[pick], group_start, self.laps[pick], self.config.ride_height_m, sensors,
        )  # fmt: skip
        track_pos = sensors[:, COL["trackPos"]]
        self._track_sensors(
            self.sensor_table, piece, x, y, yaw, track_pos, self.track_angles_rad,
            MAX_RANGE_M, track_out,
        )  # fmt: skip
        sensors[:, SLICES["track"]] = track_out
        if self.cars_per_group > 1:
            self._opponent_sensors(x, y, yaw, group_start, MAX_RANGE_M, opp_out)
            sensors[:, SLICES["opponents"]] = opp_out
        else:
            sensors[:, SLICES["opponents"]] = MAX_RANGE_M
        requests, next_time = self.focus_request_deg[pick], self.focus_next_time[pick]
        if np.any(np.abs(requests) <= scr_sensors.FOCUS_LIMIT_DEG):
            self._focus_sensors(
                self.sensor_table, piece, x, y, yaw, track_pos, requests,
                next_time, self.time_s, MAX_RANGE_M, focus_out,
            )  # fmt: skip
        else:  # nobody asks for a focus (the default): every row is "no reading"
            focus_out.fill(scr_sensors.MISSING)
        sensors[:, SLICES["focus"]] = focus_out
        if self.config.noisy:
            for name, sigma in (
                ("track", scr_sensors.TRACK_NOISE),
                ("opponents", scr_sensors.OPPONENT_NOISE),
                ("focus", scr_sensors.FOCUS_NOISE),
            ):
                view = sensors[:, SLICES[name]]
                view[...] = scr_sensors.add_noise(view, sigma, self.rng)
        if rows is not None:
            self.sensors[rows] = sensors
            self.focus_next_time[rows] = next_time

    # --- reading ------------------------------------------------------------------------

    def sensor(self, name: str) -> np.ndarray:
        """The named SCR sensor of every car: (N,) for scalars, (N, k) for vectors."""
        if name not in SLICES:
            raise KeyError(f"unknown SCR sensor {name!r}; known: {', '.join(SLICES)}")
        sl = SLICES[name]
        view = self.sensors[:, sl]
        return view[:, 0] if sl.stop - sl.start == 1 else view

    @property
    def speed_mps(self) -> np.ndarray:
        """Forward speed [m/s] of every car."""
        return self.state[:, car_model.VX]

    @property
    def position(self) -> np.ndarray:
        """World positions (N, 2) [m]."""
        return self.state[:, [car_model.X, car_model.Y]]

    @property
    def yaw(self) -> np.ndarray:
        """Yaw [rad] of every car."""
        return self.state[:, car_model.YAW]

    @property
    def heading_error(self) -> np.ndarray:
        """SCR ``angle``: track heading minus car yaw [rad]."""
        return self.sensors[:, COL["angle"]]
