"""A fast reference driver: a speed profile of the track near the grip limit, followed on the
centre line.

The profile is the classic one of lap-time simulation: on a grid along the centreline the
corner speed ``sqrt(a_lat / |curvature|)`` (capped at ``top_speed_kmh``), then a backward pass
around the closed lap so that no point asks for more deceleration than ``brake_decel_mps2`` to
reach the next: ``v(s)^2 <= v(s + ds)^2 + 2 a_brake ds``. The driver reads the SCR sensors
(``distFromStart``, ``speedX``, ``angle``, ``trackPos``) and the track's geometry (privileged:
it knows the map, as a racing driver who has learnt the circuit), looks ``lookahead_s`` ahead
on the profile, throttles or brakes in proportion to the speed error and steers to the centre
line as the P-controller does. It is the speed-profile controller of the racing issue's
fidelity measurements, in kerb's simulator and in real TORCS alike.

:func:`map_driver` builds it or its faster sibling on a racing line
(:mod:`kerb.agents.racing_line`, expert ``racingline``) by name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kerb.agents.experts import steer_and_pedals
from kerb.agents.racing_line import RacingLineConfig, RacingLineDriver
from kerb.sim.car import CarParams
from kerb.sim.scr_fields import COL
from kerb.sim.track import Track


@dataclass(frozen=True)
class SpeedProfileConfig:
    """Limits and gains of :class:`SpeedProfileDriver`."""

    lateral_accel_mps2: float = 10.0
    """Lateral acceleration the corner speeds are planned with [m/s^2] (10: laps g-track-1,
    aalborg, e-track-2, alpine-1 and forza in kerb's simulator; 11.5 leaves aalborg's road)."""
    brake_decel_mps2: float = 9.0
    """Deceleration the braking zones are planned with [m/s^2]."""
    top_speed_kmh: float = 300.0
    """Cap of the profile [km/h]."""
    lookahead_s: float = 0.3
    """The target is the profile this far ahead at the current speed [s]."""
    step_m: float = 1.0
    """Grid spacing of the profile along the centreline [m]."""
    k_speed: float = 0.1
    """Throttle/brake gain on the speed error [1 per km/h]."""
    k_angle: float = 1.0
    """Steering gain on the heading error [rad of wheel angle per rad]."""
    k_track_pos: float = 0.35
    """Steering gain on trackPos [rad of wheel angle per unit trackPos]."""

    def __post_init__(self) -> None:
        for name in ("lateral_accel_mps2", "brake_decel_mps2", "top_speed_kmh", "step_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")
        if not (math.isfinite(self.lookahead_s) and self.lookahead_s >= 0):
            raise ValueError(f"lookahead_s must be >= 0, got {self.lookahead_s}")


def speed_profile(track: Track, config: SpeedProfileConfig) -> tuple[np.ndarray, np.ndarray]:
    """The grid (n,) [m] along ``track``'s centreline and the planned speed at each point (n,)
    [m/s] (see the module docstring)."""
    n = max(int(math.ceil(track.length / config.step_m)), 2)
    s = np.linspace(0.0, track.length, n, endpoint=False)
    ds = track.length / n
    kappa = np.abs(np.asarray(track.curvature(s), dtype=np.float64))
    v_top = config.top_speed_kmh / 3.6
    with np.errstate(divide="ignore"):
        v = np.minimum(np.sqrt(config.lateral_accel_mps2 / kappa), v_top)
    two_a_ds = 2.0 * config.brake_decel_mps2 * ds
    # Two backward passes round the closed lap: the second carries the braking zone of the
    # first bend after the line back over the line.
    for _ in range(2):
        for i in range(n - 1, -1, -1):
            reach = math.sqrt(v[(i + 1) % n] ** 2 + two_a_ds)
            if v[i] > reach:
                v[i] = reach
    return s, v


class SpeedProfileDriver:
    """Follow :func:`speed_profile` of ``track`` on its centre line (see the module docstring)."""

    def __init__(self, track: Track, config: SpeedProfileConfig | None = None) -> None:
        self.config = config or SpeedProfileConfig()
        self.track = track
        self.grid_m, self.profile_mps = speed_profile(track, self.config)

    def target_speed_kmh(self, sensors: np.ndarray) -> np.ndarray:
        """The profile's speed [km/h] ``lookahead_s`` ahead of each car of sensor rows (G, 79)."""
        speed = np.maximum(sensors[:, COL["speedX"]], 0.0) / 3.6
        ahead = (sensors[:, COL["distFromStart"]] + speed * self.config.lookahead_s) % (
            self.track.length
        )
        return np.interp(ahead, self.grid_m, self.profile_mps, period=self.track.length) * 3.6

    def act(self, sensors: np.ndarray) -> np.ndarray:
        """Actions (G, 3) [steer, accel, brake] from SCR sensor rows (G, 79) or one row (79,)."""
        rows = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        cfg = self.config
        out = steer_and_pedals(rows, self.target_speed_kmh(rows), cfg.k_angle, cfg.k_track_pos,
                               cfg.k_speed)  # fmt: skip
        return out if np.ndim(sensors) == 2 else out[0]


MAP_DRIVERS = ("speedprofile", "racingline")
"""The demonstrators that know the track's map: :class:`SpeedProfileDriver` (the centre line)
and :class:`kerb.agents.racing_line.RacingLineDriver` (a minimum-curvature line, for the car's
grip and downforce)."""


def map_driver(
    name: str,
    track: Track,
    car: CarParams | None = None,
    top_speed_kmh: float | None = None,
    **line: float,
) -> SpeedProfileDriver | RacingLineDriver:
    """The map driver ``name`` (:data:`MAP_DRIVERS`) on ``track`` for ``car`` (the racing line
    plans with its grip; None: kerb's own car), capped at ``top_speed_kmh`` (None: its
    default cap); ``line``: :class:`RacingLineConfig` fields of the racing line."""
    cap = {} if top_speed_kmh is None else {"top_speed_kmh": top_speed_kmh}
    if name == "speedprofile":
        if line:
            raise ValueError(f"{', '.join(line)}: settings of the racingline driver only")
        return SpeedProfileDriver(track, SpeedProfileConfig(**cap))
    if name == "racingline":
        return RacingLineDriver(track, RacingLineConfig(**cap, **line), car)
    raise ValueError(f"unknown map driver {name!r}; choose one of {', '.join(MAP_DRIVERS)}")
