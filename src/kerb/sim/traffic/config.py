"""What the scripted opponents are: :class:`TrafficConfig`, its packed parameter vector and
the group layout of the car arrays.

Cars live in *groups*: group ``g`` holds cars ``group_start[g] .. group_start[g + 1] - 1`` (one
group per vector-env copy); the first car of a group is the ego car, the others opponents.

The kernels of :mod:`kerb.sim.traffic.driver` read the driver settings as one float64 vector,
:attr:`TrafficConfig.driver_params`, whose columns :data:`PARAMS` derives from the fields of
:class:`TrafficConfig` (every scalar field in field order, then the values converted to SI);
:mod:`kerb.sim.traffic.driver` names the columns it reads ``P_*``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from kerb.sim._params import ParamLayout
from kerb.sim.car import STEER_LOCK_RAD

G = 9.81
"""Gravity [m/s^2]."""


@dataclass(frozen=True)
class TrafficConfig:
    """Scripted opponents: how many, how fast, and how they drive."""

    num_opponents: int = 5
    """Scripted opponents per group (a group holds 1 + num_opponents cars)."""
    speed_min_kmh: float = 60.0
    """Lowest target speed drawn for an opponent [km/h]."""
    speed_max_kmh: float = 140.0
    """Highest target speed drawn for an opponent [km/h]."""
    lane_offsets: tuple[float, ...] = (0.5, -0.5)
    """Lane centres as fractions of the local half width, + left (0.5: t = +W/4)."""
    time_gap: float = 1.0
    """Car-following time gap [s] (IDM ``T``)."""
    min_gap: float = 3.0
    """Bumper-to-bumper gap kept at standstill [m] (IDM ``s0``)."""
    max_accel: float = 2.0
    """Car-following acceleration scale [m/s^2] (IDM ``a``)."""
    comfort_decel: float = 3.0
    """Car-following comfortable deceleration [m/s^2] (IDM ``b``)."""
    curve_decel: float = 4.0
    """Deceleration planned when braking for a curve ahead [m/s^2]."""
    mu_safe: float = 1.2
    """Friction coefficient the driver trusts: it corners at up to CORNER_GRIP_SHARE of
    mu_safe g and brakes within COMBINED_GRIP_SHARE of it (friction circle)."""
    speed_gain: float = 2.0
    """Desired acceleration per speed error [(m/s^2) / (m/s)]."""
    full_throttle_accel: float = 5.0
    """Acceleration assumed at full throttle [m/s^2]: maps desired acceleration to the pedal."""
    full_brake_decel: float = 24.0
    """Deceleration at full brake pedal if the tyres held [m/s^2] (maps desired deceleration to
    the pedal; the default car: 28 kN of brake force on 1150 kg)."""
    max_decel: float = 10.0
    """Hardest deceleration the driver asks for [m/s^2], short of locking the wheels."""
    lookahead: float = 6.0
    """Pure-pursuit lookahead along the track at standstill [m]."""
    lookahead_time: float = 0.3
    """Pure-pursuit lookahead growth with speed [s] (lookahead + lookahead_time * v)."""
    wheelbase: float = 2.6
    """Wheelbase assumed by pure pursuit [m]."""
    max_steer_rad: float = STEER_LOCK_RAD
    """Wheel angle at steer command +-1 [rad]."""
    lane_change_slope: float = 0.4
    """Largest lateral slope dt/ds of a lane change (caps the lateral speed at low speed)."""
    lane_change_speed: float = 2.5
    """Largest lateral speed of a lane change [m/s]."""
    lane_change_accel: float = 2.0
    """Lateral acceleration a lane change adds, roughly [m/s^2] (how fast lateral speed builds)."""
    lateral_margin: float = 0.8
    """Added to the car width when deciding that two cars overlap laterally [m]."""
    sense_range: float = 200.0
    """Farthest car ahead an opponent reacts to, centre to centre along s [m]."""
    preview_max: float = 250.0
    """Farthest curve ahead the speed planner looks at [m]."""
    recovery_speed_kmh: float = 18.0
    """Speed cap while facing more than 90 degrees off the track direction [km/h]."""
    overtake: bool = True
    """Let opponents change lane to pass slower cars."""
    overtake_margin_kmh: float = 10.0
    """Only a leader slower than the own target speed by at least this is passed [km/h]."""
    overtake_ahead: float = 30.0
    """Base window ahead, centre to centre along s, that must be free in the new lane [m]."""
    overtake_behind: float = 12.0
    """Base window behind, centre to centre along s, that must be free in the new lane [m]."""
    overtake_closing_time: float = 3.0
    """The windows grow by the closing speed times this [s]; a blocked car looks as far ahead."""
    spawn_behind_prob: float = 0.3
    """Probability that an opponent starts behind the ego car rather than ahead of it."""
    spawn_spacing: float = 20.0
    """Smallest distance along s between two spawned cars, ego included [m]."""
    spawn_jitter: float = 15.0
    """Random extra spacing of consecutive spawned cars, uniform in [0, this] [m]."""
    spawn_decel: float = 5.0
    """Braking [m/s^2] a spawned car must need at most to settle behind any car ahead in its
    lane (and behind the ego car, taken as stopped, in any lane)."""
    gear_up_kmh: tuple[float, ...] = (45.0, 75.0, 105.0, 135.0, 165.0)
    """Speeds at which the scripted driver selects gears 2, 3, ... [km/h]."""
    car_length: float = 4.8
    """Car length [m] (TORCS stock car)."""
    car_width: float = 1.9
    """Car width [m] (TORCS stock car)."""

    def __post_init__(self) -> None:
        if self.num_opponents < 0:
            raise ValueError(f"num_opponents must be >= 0, got {self.num_opponents}")
        if not 0.0 < self.speed_min_kmh <= self.speed_max_kmh:
            raise ValueError(
                f"need 0 < speed_min_kmh <= speed_max_kmh, got {self.speed_min_kmh}, "
                f"{self.speed_max_kmh}"
            )
        if not self.lane_offsets or any(not -1.0 < f < 1.0 for f in self.lane_offsets):
            raise ValueError(f"lane_offsets must be fractions in (-1, 1), got {self.lane_offsets}")
        positive = (
            "time_gap", "comfort_decel", "max_accel", "curve_decel", "mu_safe", "speed_gain",
            "full_throttle_accel", "full_brake_decel", "max_decel", "lookahead", "wheelbase",
            "max_steer_rad",
            "lane_change_slope", "lane_change_speed", "lane_change_accel", "sense_range",
            "preview_max", "car_length", "car_width",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be > 0, got {value}")
        if self.spawn_spacing <= 0.0 or self.spawn_jitter < 0.0 or self.spawn_decel <= 0.0:
            raise ValueError(
                f"need spawn_spacing > 0, spawn_jitter >= 0 and spawn_decel > 0, got "
                f"{self.spawn_spacing}, {self.spawn_jitter}, {self.spawn_decel}"
            )
        if not 0.0 <= self.spawn_behind_prob <= 1.0:
            raise ValueError(f"spawn_behind_prob must be in [0, 1], got {self.spawn_behind_prob}")
        if list(self.gear_up_kmh) != sorted(self.gear_up_kmh):
            raise ValueError(f"gear_up_kmh must be increasing, got {self.gear_up_kmh}")

    @cached_property
    def lane_offset_array(self) -> np.ndarray:
        """Lane centres (num_lanes,) as fractions of the local half width, + left."""
        return np.asarray(self.lane_offsets, dtype=np.float64)

    @cached_property
    def driver_params(self) -> np.ndarray:
        """The driver settings packed as the float64 vector (N_PARAMS,) the kernels read
        (:data:`PARAMS`; the km/h settings and the friction converted to SI)."""
        p = PARAMS.pack(
            self,
            mu_g=self.mu_safe * G,
            recovery_speed=self.recovery_speed_kmh / 3.6,
            overtake_margin=self.overtake_margin_kmh / 3.6,
        )
        p.setflags(write=False)
        return p

    @cached_property
    def gear_up_speeds(self) -> np.ndarray:
        """Upshift speeds [m/s] (num_gears - 1,): gear = 1 + number of them at or below v."""
        return np.asarray(self.gear_up_kmh, dtype=np.float64) / 3.6

    def group_start(self, num_groups: int) -> np.ndarray:
        """``group_start`` (num_groups + 1,) int64 for groups of 1 + num_opponents cars."""
        return make_group_start(num_groups, 1 + self.num_opponents)


def make_group_start(num_groups: int, cars_per_group: int) -> np.ndarray:
    """``group_start`` (num_groups + 1,) int64 of ``num_groups`` groups of equal size."""
    if num_groups < 1 or cars_per_group < 1:
        raise ValueError(f"need >= 1 group of >= 1 car, got {num_groups} x {cars_per_group}")
    return np.arange(0, num_groups * cars_per_group + 1, cars_per_group, dtype=np.int64)


# --- the packed driver parameter vector (TrafficConfig.driver_params) ----------------------
PARAMS = ParamLayout(
    TrafficConfig,
    skip=("lane_offsets", "gear_up_kmh", "mu_safe", "recovery_speed_kmh", "overtake_margin_kmh"),
    derived=("mu_g", "recovery_speed", "overtake_margin"),
)
"""Columns of :attr:`TrafficConfig.driver_params`: the scalar fields in field order (the lanes
and gear speeds go to the kernels as arrays of their own), then the SI values of the skipped
``mu_safe`` (times g), ``recovery_speed_kmh`` and ``overtake_margin_kmh`` (in m/s)."""
N_PARAMS = PARAMS.size
