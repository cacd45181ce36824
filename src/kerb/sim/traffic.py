"""Scripted traffic: spawning opponents, driving them, and car-to-car collisions.

Cars live in *groups*: group ``g`` holds cars ``group_start[g] .. group_start[g + 1] - 1`` (one
group per vector-env copy). The first car of a group (index ``group_start[g]``) is the ego car,
driven by the learner; the others are scripted opponents. Cars of different groups never see or
touch each other.

Every kernel takes plain float64 / int64 arrays of length N (all cars of all groups), works one
group at a time and exists twice, compiled from one implementation written with
``numba.prange``: ``*_serial`` (``njit(cache=True)``) and ``*_parallel``
(``njit(parallel=True, cache=True)``, parallel over groups).

Conventions: world x, y [m]; yaw [rad] counter-clockwise from +x; s [m] along the centreline;
t [m] lateral offset, + left; speeds [m/s] unless a name says ``_kmh``. Actions are rows
``[steer, accel, brake, gear, clutch]`` with steer in [-1, 1] (+1 = full left).

The opponent driver (:func:`opponent_actions`): pure-pursuit steering towards a point of its lane
a speed-dependent distance ahead; speed P-control towards its target speed, capped by what grip
allows in the curves ahead (v <= sqrt(CORNER_GRIP_SHARE mu_safe g / |curvature|), braking for
them in time) and braking within a friction circle; car-following with the interaction term of
the Intelligent Driver Model (equilibrium gap ``min_gap + v * time_gap``); overtaking by
switching to a free neighbouring lane (room to swerve, a window ahead and behind clear) and
returning to its preferred lane once that lane is free again. Place spawned cars at
:func:`start_speeds`, not at their target speed: a car put into a tight curve at 140 km/h slides
off whatever it does.

Collisions (:func:`detect_collisions`, :func:`resolve_collisions`): cars are oriented rectangles
(``car_length`` x ``car_width``, centred on (x, y)); the separating-axis test decides overlap,
after a bounding-circle prefilter and a sort-and-sweep along the world axis of larger spread of
each group, so a car is only tested against cars closer than a car diagonal along that axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit, prange

from kerb.sim._jit import serial_and_parallel
from kerb.sim.track import CURV, LEN, S0, WIDTH, find_piece, heading_at, pose_at, wrap_angle

G = 9.81
"""Gravity [m/s^2]."""

# Columns of the action rows.
A_STEER = 0
A_ACCEL = 1
A_BRAKE = 2
A_GEAR = 3
A_CLUTCH = 4
N_ACTION = 5

DAMAGE_PER_IMPULSE = 0.1
"""Damage points per N s of contact impulse (TORCS ``CAR_DAMMAGE``)."""
FRONT_DAMAGE_FACTOR = 1.5
"""Damage multiplier for a contact within 60 degrees of a car's nose (TORCS)."""
SEPARATION_SLOP = 1e-3
"""Extra distance [m] by which :func:`resolve_collisions` pushes overlapping cars apart."""
PARALLEL_MIN_CARS = 256
"""The wrappers pick the parallel kernels from this many cars on (``parallel=None``)."""

LANE_KEEP_BAND = 1.0
"""Within this lateral distance of its lane centre [m] the driver aims straight at it."""
LANE_PULL = 0.3
"""Further than LANE_KEEP_BAND from its lane centre, the aim point is at least this much closer
to it than the car [m]."""
EMERGENCY_TTC = 2.0
"""Time to collision with the car ahead [s] under which a lane change may be sharper."""
EMERGENCY_LAT_SHARE = 0.6
"""Share of the trusted grip (mu_safe g) a lane change may use as an emergency swerve."""
LANE_HYSTERESIS = 0.3
"""To return to its home lane, it must be free by this much more lateral room [m] than it
takes to block it (no flip-flopping between lanes)."""
CREEP_SPEED = 3.0
"""Speed [m/s] a car is taken to roll at when it pulls out from standstill."""
CREEP_GAP = 1.0
"""Bumper-to-bumper gap [m] a car may creep up to behind a car it is moving away from."""
CORNER_GRIP_SHARE = 0.75
"""Share of the trusted grip (mu_safe g) the driver corners with, keeping the rest to brake."""
COMBINED_GRIP_SHARE = 0.85
"""Share of the trusted grip (mu_safe g) that braking and cornering may use together: braking
hard in a curve unloads the rear axle, and the car spins well before the tyres' nominal limit."""
MIN_DECEL_SHARE = 0.3
"""In a curve at the grip limit the driver still brakes at this share of ``max_decel``."""
ROOM_CHECK = 1.3
"""A lane change needs this many times the room it takes to move clear of the car ahead."""
ROOM_QUEUE = 1.6
"""Behind a car it would pass, a car keeps this many times that room (above ROOM_CHECK)."""

# Layout of the driver parameter vector (TrafficConfig.driver_params).
P_TIME_GAP = 0
P_MIN_GAP = 1
P_MAX_ACCEL = 2
P_COMFORT_DECEL = 3
P_CURVE_DECEL = 4
P_MU_G = 5
P_SPEED_GAIN = 6
P_FULL_THROTTLE = 7
P_FULL_BRAKE = 8
P_LOOKAHEAD = 9
P_LOOKAHEAD_TIME = 10
P_WHEELBASE = 11
P_MAX_STEER = 12
P_LANE_SLOPE = 13
P_CAR_LENGTH = 14
P_CAR_WIDTH = 15
P_LAT_MARGIN = 16
P_SENSE_RANGE = 17
P_PREVIEW_MAX = 18
P_RECOVERY_SPEED = 19
P_OVERTAKE = 20
P_OT_MARGIN = 21
P_OT_AHEAD = 22
P_OT_BEHIND = 23
P_OT_CLOSING_TIME = 24
P_LANE_SPEED = 25
P_LANE_ACCEL = 26
P_MAX_DECEL = 27
N_PARAMS = 28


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
    max_steer_rad: float = 0.366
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
        """The driver settings packed as the float64 vector (N_PARAMS,) the kernels read (SI)."""
        p = np.zeros(N_PARAMS)
        p[P_TIME_GAP] = self.time_gap
        p[P_MIN_GAP] = self.min_gap
        p[P_MAX_ACCEL] = self.max_accel
        p[P_COMFORT_DECEL] = self.comfort_decel
        p[P_CURVE_DECEL] = self.curve_decel
        p[P_MU_G] = self.mu_safe * G
        p[P_SPEED_GAIN] = self.speed_gain
        p[P_FULL_THROTTLE] = self.full_throttle_accel
        p[P_FULL_BRAKE] = self.full_brake_decel
        p[P_MAX_DECEL] = self.max_decel
        p[P_LOOKAHEAD] = self.lookahead
        p[P_LOOKAHEAD_TIME] = self.lookahead_time
        p[P_WHEELBASE] = self.wheelbase
        p[P_MAX_STEER] = self.max_steer_rad
        p[P_LANE_SLOPE] = self.lane_change_slope
        p[P_CAR_LENGTH] = self.car_length
        p[P_CAR_WIDTH] = self.car_width
        p[P_LAT_MARGIN] = self.lateral_margin
        p[P_SENSE_RANGE] = self.sense_range
        p[P_PREVIEW_MAX] = self.preview_max
        p[P_RECOVERY_SPEED] = self.recovery_speed_kmh / 3.6
        p[P_OVERTAKE] = 1.0 if self.overtake else 0.0
        p[P_OT_MARGIN] = self.overtake_margin_kmh / 3.6
        p[P_OT_AHEAD] = self.overtake_ahead
        p[P_OT_BEHIND] = self.overtake_behind
        p[P_OT_CLOSING_TIME] = self.overtake_closing_time
        p[P_LANE_SPEED] = self.lane_change_speed
        p[P_LANE_ACCEL] = self.lane_change_accel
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


# --- spawning ----------------------------------------------------------------------------


@njit(cache=True)
def _place_opponents(
    group_start: np.ndarray, behind: np.ndarray, gaps: np.ndarray, speed: np.ndarray,
    lane: np.ndarray, needed_gap: float, ego_room: float, decel: float, out_offset: np.ndarray,
) -> float:  # fmt: skip
    """Offsets along s from the ego car [m] of every opponent (row per group, column per
    opponent, ego excluded), placed outwards from the ego in column order, each ``gaps`` beyond
    the previous car on its side, and further where a car would otherwise need more than
    ``decel`` to settle ``needed_gap`` (bumper to bumper plus car length) behind a slower car
    ahead in its lane, or, behind the ego car, ``needed_gap + ego_room`` behind the ego car at
    standstill.
    Returns the largest spread (front-most minus rear-most offset) of a group [m]."""
    spread = 0.0
    for g in range(group_start.shape[0] - 1):
        n = group_start[g + 1] - group_start[g] - 1
        front = 0.0
        rear = 0.0
        for k in range(n):
            v = speed[g, k]
            if behind[g, k]:
                pos = rear - gaps[g, k]
                # The ego car, standstill, blocks every lane.
                pos = min(pos, -(needed_gap + ego_room + v * v / (2.0 * decel)))
                for m in range(k):
                    if behind[g, m] and lane[g, m] == lane[g, k]:
                        dv = max(v - speed[g, m], 0.0)
                        pos = min(pos, out_offset[g, m] - needed_gap - dv * dv / (2.0 * decel))
                rear = pos
            else:
                pos = front + gaps[g, k]
                for m in range(k):
                    if not behind[g, m] and lane[g, m] == lane[g, k]:
                        dv = max(speed[g, m] - v, 0.0)
                        pos = max(pos, out_offset[g, m] + needed_gap + dv * dv / (2.0 * decel))
                front = pos
            out_offset[g, k] = pos
        spread = max(spread, front - rear)
    return spread


def spawn_opponents(
    table: np.ndarray,
    track_length: float,
    group_start: np.ndarray,
    ego_s: np.ndarray,
    rng: np.random.Generator,
    config: TrafficConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Start positions, target speeds and lanes of the opponents of every group.

    Each opponent gets a random lane, a target speed uniform in [speed_min_kmh, speed_max_kmh]
    and a side (behind the ego car, at ``ego_s[g]`` [m], with probability
    ``spawn_behind_prob``). On each side the opponents are placed outwards from the ego car,
    consecutive cars ``spawn_spacing`` + U(0, ``spawn_jitter``) apart along s, and further
    where needed so that, starting at its target speed, a car can settle ``min_gap`` behind
    every slower car ahead of it in its lane braking at ``spawn_decel``, and a car behind the
    ego car can stop short of it (the ego car may start at standstill, in any lane) with the
    room the driver keeps to pull out around a standing car (about 23 m more by default).
    Any two cars of a group are thus at least ``spawn_spacing`` apart along s, around the lap
    too (a ValueError says when the track is too short). Deterministic given ``rng``.

    Returns ``(s, t, target_speed, lane)``, each (N,) over all cars (N = group_start[-1]):
    s [m] in [0, track_length), t [m] (+ left, the lane centre), target speed [m/s] (also the
    intended start speed), lane index int64 into ``config.lane_offsets``. Ego rows hold
    ``ego_s % track_length``, 0, 0 and -1.
    """
    group_start = np.asarray(group_start, dtype=np.int64)
    ego_s = np.asarray(ego_s, dtype=np.float64).reshape(-1)
    n_groups = group_start.shape[0] - 1
    if ego_s.shape[0] != n_groups:
        raise ValueError(f"ego_s has {ego_s.shape[0]} entries for {n_groups} groups")
    sizes = np.diff(group_start)
    if np.any(sizes < 1):
        raise ValueError("every group needs at least its ego car")
    n_cars = int(group_start[-1])
    n_opp = sizes - 1
    max_opp = int(n_opp.max()) if n_groups else 0

    s = np.empty(n_cars)
    t = np.zeros(n_cars)
    speed = np.zeros(n_cars)
    lane = np.full(n_cars, -1, dtype=np.int64)
    s[group_start[:-1]] = ego_s % track_length
    if max_opp == 0:
        return s, t, speed, lane

    shape = (n_groups, max_opp)
    speeds = rng.uniform(config.speed_min_kmh, config.speed_max_kmh, shape) / 3.6
    lanes = rng.integers(0, len(config.lane_offsets), shape).astype(np.int64)
    behind = rng.random(shape) < config.spawn_behind_prob
    gaps = config.spawn_spacing + rng.uniform(0.0, config.spawn_jitter, shape)
    offset = np.zeros(shape)
    # Behind a standing ego car a car stops with the room to pull out around it (the driver's
    # queue rule, for the worst case of passing on the far side of it).
    d_clear = 2.0 * (config.car_width + config.lateral_margin)
    vl = min(config.lane_change_speed, config.lane_change_slope * CREEP_SPEED)
    pull_out = CREEP_SPEED * (d_clear / vl + 0.5 * vl / config.lane_change_accel)
    spread = _place_opponents(
        group_start, behind, gaps, speeds, lanes, config.car_length + config.min_gap,
        ROOM_QUEUE * pull_out, config.spawn_decel, offset,
    )  # fmt: skip
    if spread + config.spawn_spacing > track_length:
        raise ValueError(
            f"{max_opp} opponents need {spread + config.spawn_spacing:.0f} m of track to spawn "
            f"(spawn_spacing={config.spawn_spacing} m), the track is {track_length:.0f} m"
        )

    valid = np.arange(max_opp)[None, :] < n_opp[:, None]
    idx = (group_start[:-1, None] + 1 + np.arange(max_opp)[None, :])[valid]
    opp_s = (ego_s[:, None] + offset)[valid] % track_length
    opp_lane = lanes[valid]
    starts = table[:, S0]
    pieces = np.clip(np.searchsorted(starts, opp_s, side="right") - 1, 0, len(starts) - 1)
    half_width = 0.5 * table[pieces, WIDTH]
    limit = np.maximum(half_width - 0.5 * config.car_width - 0.3, 0.0)
    s[idx] = opp_s
    t[idx] = np.clip(config.lane_offset_array[opp_lane] * half_width, -limit, limit)
    speed[idx] = speeds[valid]
    lane[idx] = opp_lane
    return s, t, speed, lane


# --- the scripted driver -----------------------------------------------------------------


@njit(cache=True)
def _wrap_ds(d: float, length: float) -> float:
    """Signed distance along the lap in [-length / 2, length / 2)."""
    d = d % length
    if d >= 0.5 * length:
        d -= length
    return d


@njit(cache=True)
def _piece_of(table: np.ndarray, s: float, hint: int) -> int:
    """The piece holding ``s``: ``hint`` when it does, else a binary search."""
    if 0 <= hint < table.shape[0] and table[hint, S0] <= s <= table[hint, S0] + table[hint, LEN]:
        return hint
    return find_piece(table, s)


@njit(cache=True)
def _lane_t(fraction: float, half_width: float, car_width: float) -> float:
    """Lane centre offset [m] for a lane at ``fraction`` of the half width, kept on the road."""
    limit = max(half_width - 0.5 * car_width - 0.3, 0.0)
    return min(max(fraction * half_width, -limit), limit)


@njit(cache=True)
def _pass_lane(lane_i: int, home: int, n_lanes: int) -> int:
    """The neighbouring lane to pass in, the one towards ``home`` first; -1 for none."""
    first = lane_i - 1 if 0 <= home < lane_i else lane_i + 1
    if 0 <= first < n_lanes:
        return first
    second = 2 * lane_i - first
    if 0 <= second < n_lanes:
        return second
    return -1


@njit(cache=True)
def _find_leader(
    i: int, g0: int, g1: int, lane_i: int, t_lane: float, from_here: bool, by_lane: bool,
    track_length: float, s: np.ndarray, t: np.ndarray, t_front: np.ndarray,
    t_rear: np.ndarray, span: np.ndarray, lane: np.ndarray, params: np.ndarray,
) -> tuple[int, float]:  # fmt: skip
    """(index, centre distance along s [m]) of the nearest car ahead of ``i`` in its way, or
    (-1, inf) when there is none within the sense range.

    In the way: laterally overlapping car ``i`` driving in its lane at ``t_lane`` [m] or,
    ``from_here``, anywhere between where it is now and that lane; or, with ``by_lane``, an
    opponent heading for lane ``lane_i``. Ahead, the rear of the other car is compared with
    the front of car ``i`` (``t_rear``, ``t_front``: lateral offsets of the bumpers [m]) with
    ``lateral_margin``; alongside, the cars' whole lateral extents (``span``, half [m]), without.
    """
    half = 0.5 * params[P_CAR_WIDTH]
    length = params[P_CAR_LENGTH]
    margin = params[P_LAT_MARGIN]
    best = -1
    best_ds = np.inf
    for k in range(g0, g1):
        if k == i:
            continue
        ds = _wrap_ds(s[k] - s[i], track_length)
        if ds <= 0.0 or ds >= params[P_SENSE_RANGE] or ds >= best_ds:
            continue
        if ds > length:
            me = t_front[i] if from_here else t_lane
            other = t_rear[k]
            reach = 2.0 * half + margin
        else:
            me = t[i] if from_here else t_lane
            other = t[k]
            reach = (span[i] if from_here else half) + span[k]
        lo = min(me, t_lane) - reach
        hi = max(me, t_lane) + reach
        if lo < other < hi or (by_lane and k != g0 and lane[k] == lane_i):
            best = k
            best_ds = ds
    return best, best_ds


@njit(cache=True)
def _facing(
    i: int, k: int, ds: float, t: np.ndarray, t_front: np.ndarray, t_rear: np.ndarray,
    span: np.ndarray, params: np.ndarray,
) -> tuple[float, float]:  # fmt: skip
    """(lateral offset [m] of car ``k`` from car ``i``, lateral reach [m] under which they
    overlap), at ``k`` ``ds`` [m] ahead along s: the facing bumpers and ``lateral_margin``
    when one is ahead of the other, the centres and whole extents when alongside."""
    length = params[P_CAR_LENGTH]
    reach = params[P_CAR_WIDTH] + params[P_LAT_MARGIN]
    if ds > length:
        return t_rear[k] - t_front[i], reach
    if ds < -length:
        return t_front[k] - t_rear[i], reach
    return t[k] - t[i], span[i] + span[k]


@njit(cache=True)
def _pass_room(
    off: float, side: float, reach: float, v: float, v_other: float, params: np.ndarray
) -> float:
    """Distance [m] car ``i`` closes on a car ahead, at lateral offset ``off`` [m] from it,
    while moving clear of it sideways towards ``side`` (the sign of the lateral move): around
    it if it lies that way, else away from it. Speeds [m/s]; from standstill the car is taken
    to roll at CREEP_SPEED."""
    d_clear = abs(off) + reach if off * side > 0.0 else reach - abs(off)
    if d_clear <= 0.0:
        return 0.0
    v_eff = max(v, CREEP_SPEED)
    vl = min(params[P_LANE_SPEED], params[P_LANE_SLOPE] * v_eff)
    t_clear = d_clear / vl + 0.5 * vl / params[P_LANE_ACCEL]
    return max(v_eff - v_other, 0.0) * t_clear


@njit(cache=True)
def _lane_free(
    i: int, g0: int, g1: int, cand: int, t_cand: float, hysteresis: float, v_want: float,
    track_length: float, s: np.ndarray, t: np.ndarray, t_front: np.ndarray,
    t_rear: np.ndarray, span: np.ndarray, speed: np.ndarray, lane: np.ndarray,
    params: np.ndarray,
) -> bool:  # fmt: skip
    """Whether car ``i`` may move to lane ``cand`` (centre ``t_cand`` [m]).

    No car may be in that lane (its centre within ``hysteresis`` [m] more than
    :func:`_find_leader` takes to be in the way), heading for it, or on the way to it (between
    the lanes, or right beside car ``i`` on that side) within the window ahead (grown by how
    much faster ``i`` wants to go) and behind (grown by how much faster the other car is); and
    each car ahead overlapping car ``i`` must leave it room to move clear sideways
    (:func:`_pass_room`, times ROOM_CHECK, beyond ``min_gap``)."""
    closing = params[P_OT_CLOSING_TIME]
    beside = params[P_CAR_LENGTH] + params[P_MIN_GAP]
    side = t_cand - t[i]
    for k in range(g0, g1):
        if k == i:
            continue
        ds = _wrap_ds(s[k] - s[i], track_length)
        off, reach = _facing(i, k, ds, t, t_front, t_rear, span, params)
        in_lane = 0.5 * params[P_CAR_WIDTH] + span[k] + params[P_LAT_MARGIN] + hysteresis
        in_way = abs(t[k] - t_cand) < in_lane or (k != g0 and lane[k] == cand)
        if not in_way and off * side > 0.0 and abs(off) < abs(side) + reach:
            # On the way over: between the lanes, or right beside.
            in_way = abs(off) >= reach or abs(ds) < beside
        if in_way:
            ahead = params[P_OT_AHEAD] + max(v_want - speed[k], 0.0) * closing
            behind = params[P_OT_BEHIND] + max(speed[k] - speed[i], 0.0) * closing
            if -behind < ds < ahead:
                return False
        elif 0.0 < ds < params[P_SENSE_RANGE] and abs(off) < reach:
            room = _pass_room(off, side, reach, speed[i], speed[k], params)
            if ds - params[P_CAR_LENGTH] - params[P_MIN_GAP] < ROOM_CHECK * room:
                return False
    return True


@njit(cache=True)
def _idm_accel(v: float, v_lead: float, gap: float, s0: float, params: np.ndarray) -> float:
    """Interaction term of the Intelligent Driver Model [m/s^2] behind a car ``gap`` [m] ahead
    (bumper to bumper) moving at ``v_lead`` [m/s]; zero at gap = s0 + v time_gap at equal
    speeds, ``max_decel`` when the cars (nearly) touch. Where matching speeds before the gap
    shrinks below ``s0`` takes more than ``comfort_decel``, it brakes at least that hard (IDM
    alone can undershoot a large s0)."""
    if gap <= 0.1:
        return -params[P_MAX_DECEL]
    vp = max(v, 0.0)
    a_max = params[P_MAX_ACCEL]
    dv = vp - v_lead
    dyn = vp * params[P_TIME_GAP] + vp * dv / (2.0 * math.sqrt(a_max * params[P_COMFORT_DECEL]))
    r = (s0 + max(dyn, 0.0)) / gap
    a = a_max * (1.0 - r * r)
    if dv > 0.0:
        need = dv * dv / (2.0 * max(gap - s0, 0.1))
        if need > params[P_COMFORT_DECEL]:
            a = min(a, -need)
    return a


@njit(cache=True)
def _curve_speed_limit(
    table: np.ndarray, track_length: float, p0: int, s_i: float, t_lane: float, v_now: float,
    v_want: float, params: np.ndarray,
) -> float:  # fmt: skip
    """Highest speed [m/s] from which every curve ahead within the preview (the current piece
    included) can still be reached at its cornering speed sqrt(CORNER_GRIP_SHARE mu_safe g / |k|)
    braking at ``curve_decel`` (k: curvature of the lane path at offset ``t_lane``), allowing
    for the lag of the speed loop."""
    n = table.shape[0]
    v_top = max(v_now, v_want)
    b = params[P_CURVE_DECEL]
    preview = min(v_top * v_top / (2.0 * b) + params[P_LOOKAHEAD] + 10.0, params[P_PREVIEW_MAX])
    preview = min(preview, track_length)
    mu_g = CORNER_GRIP_SHARE * params[P_MU_G]
    # The speed loop lags its set point by about 1 / speed_gain: start braking that much earlier.
    lag = max(v_now, 0.0) / params[P_SPEED_GAIN]
    best2 = np.inf
    p = p0
    d = 0.0
    for step in range(n + 1):
        k = table[p, CURV]
        if k != 0.0:
            scale = 1.0 - k * t_lane
            if scale < 0.05:
                scale = 0.05
            v2 = mu_g * scale / abs(k) + 2.0 * b * max(d - lag, 0.0)
            if v2 < best2:
                best2 = v2
        if step == 0:
            d += table[p, S0] + table[p, LEN] - (s_i % track_length)
        else:
            d += table[p, LEN]
        if d > preview:
            break
        p = (p + 1) % n
    return math.sqrt(best2)


@njit(cache=True)
def _drive_one(
    i: int, g0: int, g1: int, table: np.ndarray, track_length: float, x: np.ndarray,
    y: np.ndarray, yaw: np.ndarray, speed: np.ndarray, s: np.ndarray, t: np.ndarray,
    t_front: np.ndarray, t_rear: np.ndarray, span: np.ndarray, p0: int,
    target_speed: np.ndarray, lane: np.ndarray, home_lane: np.ndarray,
    lane_offsets: np.ndarray, out_actions: np.ndarray, params: np.ndarray,
    gear_speeds: np.ndarray,
) -> None:  # fmt: skip
    """Lane decision (in place in ``lane``) and the action row of opponent ``i`` (on piece
    ``p0``)."""
    n_lanes = lane_offsets.shape[0]
    v = speed[i]
    v_want = target_speed[i]
    width = params[P_CAR_WIDTH]
    margin = params[P_OT_MARGIN]
    half_w = 0.5 * table[p0, WIDTH]
    home = home_lane[i]
    overtaking = params[P_OVERTAKE] > 0.0 and n_lanes > 1

    lane_i = lane[i]
    if lane_i < 0 or lane_i >= n_lanes:
        # No valid lane: take the nearest one.
        lane_i = 0
        for c in range(1, n_lanes):
            if abs(lane_offsets[c] * half_w - t[i]) < abs(lane_offsets[lane_i] * half_w - t[i]):
                lane_i = c
    t_lane = _lane_t(lane_offsets[lane_i], half_w, width)

    # Lane choice: back to the home lane when it is free; out of a lane blocked by a slower car
    # into a free neighbouring lane (the one towards home first).
    if overtaking:
        switched = False
        if 0 <= home < n_lanes and home != lane_i:
            t_home = _lane_t(lane_offsets[home], half_w, width)
            if _lane_free(
                i, g0, g1, home, t_home, LANE_HYSTERESIS, v_want, track_length, s, t, t_front,
                t_rear, span, speed, lane, params,
            ):  # fmt: skip
                lane_i = home
                t_lane = t_home
                switched = True
        if not switched:
            j, ds = _find_leader(
                i, g0, g1, lane_i, t_lane, False, True, track_length, s, t, t_front, t_rear,
                span, lane, params,
            )  # fmt: skip
            if j >= 0:
                v_lead = speed[j]
                window = params[P_OT_AHEAD] + (v_want - v_lead) * params[P_OT_CLOSING_TIME]
                first = _pass_lane(lane_i, home, n_lanes)
                if v_lead < v_want - margin and ds < window and first >= 0:
                    for cand in (first, 2 * lane_i - first):
                        if 0 <= cand < n_lanes:
                            t_cand = _lane_t(lane_offsets[cand], half_w, width)
                            if _lane_free(
                                i, g0, g1, cand, t_cand, 0.0, v_want, track_length, s, t,
                                t_front, t_rear, span, speed, lane, params,
                            ):  # fmt: skip
                                lane_i = cand
                                t_lane = t_cand
                                break
    lane[i] = lane_i

    # Speed: target, grip in the curves ahead, car following.
    v_des = min(
        v_want, _curve_speed_limit(table, track_length, p0, s[i], t_lane, v, v_want, params)
    )
    psi = wrap_angle(yaw[i] - heading_at(table, p0, s[i] % track_length))
    if abs(psi) > 0.5 * math.pi:
        v_des = min(v_des, params[P_RECOVERY_SPEED])
    a_des = params[P_SPEED_GAIN] * (v_des - v)
    # Car following: the nearest car in the lane it drives to and the nearest car anywhere
    # between where it is and that lane. Behind a car in its lane that it would pass, it also
    # keeps the room it needs to pull out around it (ROOM_QUEUE x _pass_room); behind a car it
    # is moving away from or around, it may creep up to CREEP_GAP.
    emergency = False
    j, ds = _find_leader(
        i, g0, g1, lane_i, t_lane, False, True, track_length, s, t, t_front, t_rear, span, lane,
        params,
    )  # fmt: skip
    if j >= 0:
        gap = ds - params[P_CAR_LENGTH]
        s0 = params[P_MIN_GAP]
        if overtaking and speed[j] < v_want - margin:
            cand = _pass_lane(lane_i, home, n_lanes)
            if cand >= 0:
                side = _lane_t(lane_offsets[cand], half_w, width) - t[i]
                off, reach = _facing(i, j, ds, t, t_front, t_rear, span, params)
                s0 += ROOM_QUEUE * _pass_room(off, side, reach, v, speed[j], params)
        a_des = min(a_des, _idm_accel(v, speed[j], gap, s0, params))
        emergency = v > speed[j] and gap < EMERGENCY_TTC * (v - speed[j])
    if abs(t_lane - t[i]) > 0.05:
        j, ds = _find_leader(
            i, g0, g1, lane_i, t_lane, True, False, track_length, s, t, t_front, t_rear, span,
            lane, params,
        )  # fmt: skip
        if j >= 0:
            gap = ds - params[P_CAR_LENGTH]
            a_des = min(a_des, _idm_accel(v, speed[j], gap, CREEP_GAP, params))
            emergency = emergency or (v > speed[j] and gap < EMERGENCY_TTC * (v - speed[j]))
    # Lateral acceleration a lane change may add: more to swerve from a car less than
    # EMERGENCY_TTC ahead.
    e = t_lane - t[i]
    a_lane = EMERGENCY_LAT_SHARE * params[P_MU_G] if emergency else params[P_LANE_ACCEL]
    # Braking shares the grip with cornering and changing lane (friction circle), keeping some
    # braking always.
    k_path = table[p0, CURV]
    k_path = k_path / max(1.0 - k_path * t[i], 0.05)
    a_lat = v * v * abs(k_path) + (a_lane if abs(e) > LANE_KEEP_BAND else 0.0)
    grip = COMBINED_GRIP_SHARE * params[P_MU_G]
    decel_cap = math.sqrt(max(grip * grip - a_lat * a_lat, 0.0))
    decel_cap = min(max(decel_cap, MIN_DECEL_SHARE * params[P_MAX_DECEL]), params[P_MAX_DECEL])
    a_des = max(a_des, -decel_cap)
    accel = 0.0
    brake = 0.0
    if a_des > 0.0:
        accel = min(a_des / params[P_FULL_THROTTLE], 1.0)
    elif a_des < 0.0:
        brake = min(-a_des / params[P_FULL_BRAKE], 1.0)

    # Steering: pure pursuit towards an aim point ld ahead, on the lane or, further than
    # LANE_KEEP_BAND from it, on the way to it: the lateral speed (relative to the track) the aim
    # point asks for is capped, slows down to stop at the lane centre, and moves away from the
    # car's current lateral speed by about what lane_change_accel allows over the lookahead
    # time (``a_lane``), so a lane change stays gentle.
    ld = params[P_LOOKAHEAD] + params[P_LOOKAHEAD_TIME] * max(v, 0.0)
    vp = max(v, 0.1)
    horizon = ld / vp
    vl_max = min(params[P_LANE_SPEED], params[P_LANE_SLOPE] * vp)
    vl_stop = math.copysign(min(math.sqrt(2.0 * a_lane * abs(e)), vl_max), e)
    vl_now = v * math.sin(psi)
    dvl = 0.5 * a_lane * horizon
    vl_cmd = vl_now + min(max(vl_stop - vl_now, -dvl), dvl)
    if abs(e) <= LANE_KEEP_BAND:
        t_aim = t_lane
    else:
        # At least LANE_PULL towards the lane, whatever the car's lateral motion: where the car
        # does not follow (understeer), this keeps it from drifting away.
        shift = min(max(vl_cmd * horizon, min(e, 0.0)), max(e, 0.0))
        t_aim = t[i] + math.copysign(max(abs(shift), LANE_PULL), e)
    px, py, _ = pose_at(table, s[i] + ld, t_aim)
    dx = px - x[i]
    dy = py - y[i]
    c = math.cos(yaw[i])
    sn = math.sin(yaw[i])
    lx = c * dx + sn * dy
    ly = -sn * dx + c * dy
    if lx <= 0.1:
        steer = 1.0 if ly >= 0.0 else -1.0
    else:
        kappa = 2.0 * ly / (lx * lx + ly * ly)
        steer = math.atan(params[P_WHEELBASE] * kappa) / params[P_MAX_STEER]
        steer = min(max(steer, -1.0), 1.0)

    gear = 1.0
    for th in gear_speeds:
        if v >= th:
            gear += 1.0
    out_actions[i, A_STEER] = steer
    out_actions[i, A_ACCEL] = accel
    out_actions[i, A_BRAKE] = brake
    out_actions[i, A_GEAR] = gear
    out_actions[i, A_CLUTCH] = 0.0


def _opponent_actions_impl(
    table: np.ndarray, track_length: float, group_start: np.ndarray, x: np.ndarray,
    y: np.ndarray, yaw: np.ndarray, speed: np.ndarray, s: np.ndarray, t: np.ndarray,
    piece: np.ndarray, target_speed: np.ndarray, lane: np.ndarray, home_lane: np.ndarray,
    lane_offsets: np.ndarray, out_actions: np.ndarray, params: np.ndarray,
    gear_speeds: np.ndarray,
) -> None:  # fmt: skip
    """Action rows ``out_actions[i] = [steer, accel, brake, gear, clutch]`` of every opponent.

    Arrays are (N,) over all cars: x, y [m], yaw [rad], speed [m/s forward], s [m], t [m, + left],
    piece (the track piece holding s; a wrong hint costs a binary search), target_speed [m/s],
    lane (int64 index into ``lane_offsets``, updated in place when the driver changes lane),
    home_lane (int64, the lane it returns to after passing; out of range: none).
    ``lane_offsets`` (num_lanes,) are fractions of the local half width;
    ``params`` is :attr:`TrafficConfig.driver_params`, ``gear_speeds`` is
    :attr:`TrafficConfig.gear_up_speeds`. Ego rows (``group_start[g]``) are left untouched.
    Opponents of a group are handled in index order, so a lane change is seen by the next cars.
    """
    n = x.shape[0]
    half_l = 0.5 * params[P_CAR_LENGTH]
    half_w = 0.5 * params[P_CAR_WIDTH]
    span = np.empty(n)
    t_front = np.empty(n)
    t_rear = np.empty(n)
    pieces = np.empty(n, dtype=np.int64)
    n_groups = group_start.shape[0] - 1
    for g in prange(n_groups):
        g0 = group_start[g]
        g1 = group_start[g + 1]
        for k in range(g0, g1):
            # Across the track, from each car's yaw to the track: its lateral half extent and
            # the lateral offsets of its bumpers' centres.
            p = _piece_of(table, s[k] % track_length, piece[k])
            pieces[k] = p
            psi = yaw[k] - heading_at(table, p, s[k] % track_length)
            span[k] = half_w * abs(math.cos(psi)) + half_l * abs(math.sin(psi))
            shift = half_l * math.sin(psi) if math.cos(psi) > 0.0 else 0.0
            t_front[k] = t[k] + shift
            t_rear[k] = t[k] - shift
        for i in range(g0 + 1, g1):
            _drive_one(
                i, g0, g1, table, track_length, x, y, yaw, speed, s, t, t_front, t_rear, span,
                pieces[i], target_speed, lane, home_lane, lane_offsets, out_actions, params,
                gear_speeds,
            )  # fmt: skip


opponent_actions_serial, opponent_actions_parallel = serial_and_parallel(_opponent_actions_impl)


def opponent_actions(
    table: np.ndarray,
    track_length: float,
    group_start: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    speed: np.ndarray,
    s: np.ndarray,
    t: np.ndarray,
    piece: np.ndarray,
    target_speed: np.ndarray,
    lane: np.ndarray,
    config: TrafficConfig,
    out_actions: np.ndarray,
    home_lane: np.ndarray | None = None,
    parallel: bool | None = None,
) -> None:
    """Fill the action rows (N, 5) ``[steer, accel, brake, gear, clutch]`` of every opponent.

    The arrays are as in :func:`opponent_actions_serial` (the kernel), the driver settings come
    from ``config``. ``home_lane`` (N,) int64 is each car's preferred lane, to which it returns
    after passing (typically the spawn lane); ``None``: a car stays in the lane it moved to.
    ``parallel``: use the parallel kernel (``None``: from PARALLEL_MIN_CARS cars on).
    """
    if home_lane is None:
        home_lane = lane
    if parallel is None:
        parallel = x.shape[0] >= PARALLEL_MIN_CARS
    kernel = opponent_actions_parallel if parallel else opponent_actions_serial
    kernel(
        table, float(track_length), group_start, x, y, yaw, speed, s, t, piece, target_speed,
        lane, home_lane, config.lane_offset_array, out_actions, config.driver_params,
        config.gear_up_speeds,
    )  # fmt: skip


@njit(cache=True)
def _start_speeds(
    table: np.ndarray, track_length: float, s: np.ndarray, t: np.ndarray,
    target_speed: np.ndarray, params: np.ndarray, out: np.ndarray,
) -> None:  # fmt: skip
    """``out[i]``: ``target_speed[i]`` capped by :func:`_curve_speed_limit` at (s, t)."""
    for i in range(s.shape[0]):
        v = target_speed[i]
        if v > 0.0:
            p = find_piece(table, s[i])
            v = min(v, _curve_speed_limit(table, track_length, p, s[i], t[i], v, v, params))
        out[i] = v


def start_speeds(
    table: np.ndarray,
    track_length: float,
    s: np.ndarray,
    t: np.ndarray,
    target_speed: np.ndarray,
    config: TrafficConfig,
) -> np.ndarray:
    """Speeds [m/s] (N,) to place cars at ``s``, ``t`` [m] with: their target speed, or less
    where the driver would not drive that fast there (a curve, or one ahead it could not brake
    for in time). Spawned opponents placed at their target speed in a tight curve would slide
    off; zero targets (the ego rows of :func:`spawn_opponents`) stay zero."""
    s = np.ascontiguousarray(s, dtype=np.float64)
    out = np.empty_like(s)
    _start_speeds(
        table, float(track_length), s, np.ascontiguousarray(t, dtype=np.float64),
        np.ascontiguousarray(target_speed, dtype=np.float64), config.driver_params, out,
    )  # fmt: skip
    return out


# --- collisions --------------------------------------------------------------------------


@njit(cache=True)
def _box_contact(
    xi: float, yi: float, yawi: float, xj: float, yj: float, yawj: float, half_l: float,
    half_w: float,
) -> tuple[float, float, float]:  # fmt: skip
    """Separating-axis test of two equal oriented rectangles: (depth [m], nx, ny), the smallest
    overlap over the four face normals and that normal, oriented from car i to car j; depth
    <= 0 means apart."""
    ci = math.cos(yawi)
    si = math.sin(yawi)
    cj = math.cos(yawj)
    sj = math.sin(yawj)
    dx = xj - xi
    dy = yj - yi
    best = np.inf
    bnx = 0.0
    bny = 0.0
    for axis in range(4):
        if axis == 0:
            ux, uy = ci, si
        elif axis == 1:
            ux, uy = -si, ci
        elif axis == 2:
            ux, uy = cj, sj
        else:
            ux, uy = -sj, cj
        ri = half_l * abs(ci * ux + si * uy) + half_w * abs(-si * ux + ci * uy)
        rj = half_l * abs(cj * ux + sj * uy) + half_w * abs(-sj * ux + cj * uy)
        d = dx * ux + dy * uy
        overlap = ri + rj - abs(d)
        if overlap <= 0.0:
            return overlap, 0.0, 0.0
        if overlap < best:
            best = overlap
            if d >= 0.0:
                bnx, bny = ux, uy
            else:
                bnx, bny = -ux, -uy
    return best, bnx, bny


@njit(cache=True)
def _sort_group(order: np.ndarray, key: np.ndarray, g0: int, g1: int) -> None:
    """Sort ``order[g0:g1]`` (car indices) by ``key`` ascending."""
    n = g1 - g0
    if n > 32:
        idx = np.argsort(key[g0:g1], kind="mergesort")
        for a in range(n):
            order[g0 + a] = g0 + idx[a]
        return
    for a in range(g0, g1):
        order[a] = a
    for a in range(g0 + 1, g1):
        car = order[a]
        k = key[car]
        b = a - 1
        while b >= g0 and key[order[b]] > k:
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = car


def _detect_collisions_impl(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, group_start: np.ndarray, car_length: float,
    car_width: float, out_hit: np.ndarray, out_other: np.ndarray,
) -> int:  # fmt: skip
    """Overlapping cars within each group; returns the number of overlapping pairs.

    x, y [m], yaw [rad] (N,) are car centres and headings, cars are ``car_length`` x
    ``car_width`` [m] rectangles. Writes ``out_hit`` (N,) bool (touching another car) and
    ``out_other`` (N,) int64 (the car it overlaps most deeply, -1 for none). Each group is
    sorted along its world axis of larger spread and swept, so only cars closer than a car
    diagonal along that axis are tested: bounding circles first, then the separating-axis test.
    """
    n = x.shape[0]
    half_l = 0.5 * car_length
    half_w = 0.5 * car_width
    reach = 2.0 * math.sqrt(half_l * half_l + half_w * half_w)
    reach2 = reach * reach
    order = np.empty(n, dtype=np.int64)
    key = np.empty(n)
    depth = np.empty(n)
    n_groups = group_start.shape[0] - 1
    counts = np.zeros(max(n_groups, 0), dtype=np.int64)
    for g in prange(n_groups):
        g0 = group_start[g]
        g1 = group_start[g + 1]
        xmin = np.inf
        xmax = -np.inf
        ymin = np.inf
        ymax = -np.inf
        for i in range(g0, g1):
            out_hit[i] = False
            out_other[i] = -1
            depth[i] = 0.0
            xmin = min(xmin, x[i])
            xmax = max(xmax, x[i])
            ymin = min(ymin, y[i])
            ymax = max(ymax, y[i])
        along_x = xmax - xmin >= ymax - ymin
        for i in range(g0, g1):
            key[i] = x[i] if along_x else y[i]
        _sort_group(order, key, g0, g1)
        count = 0
        for a in range(g0, g1):
            i = order[a]
            for b in range(a + 1, g1):
                j = order[b]
                if key[j] - key[i] >= reach:
                    break
                dx = x[j] - x[i]
                dy = y[j] - y[i]
                if dx * dx + dy * dy >= reach2:
                    continue
                d, _, _ = _box_contact(x[i], y[i], yaw[i], x[j], y[j], yaw[j], half_l, half_w)
                if d <= 0.0:
                    continue
                count += 1
                out_hit[i] = True
                out_hit[j] = True
                if d > depth[i]:
                    depth[i] = d
                    out_other[i] = j
                if d > depth[j]:
                    depth[j] = d
                    out_other[j] = i
        counts[g] = count
    return counts.sum()


detect_collisions, detect_collisions_parallel = serial_and_parallel(_detect_collisions_impl)


def _resolve_collisions_impl(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, vx: np.ndarray, vy: np.ndarray,
    mass: np.ndarray, group_start: np.ndarray, hit: np.ndarray, other: np.ndarray,
    restitution: float, out_damage: np.ndarray, car_length: float, car_width: float,
) -> int:  # fmt: skip
    """Separate the contacts found by :func:`detect_collisions` and exchange momentum.

    For each pair (i, other[i]) (once per pair) still overlapping: push both cars apart along the
    contact normal by the penetration depth (+1 mm), shared by inverse mass; if they approach,
    apply the impulse J = (1 + e) m_red v_n along the normal (e = ``restitution``, m_red the
    reduced mass, v_n the approach speed), which conserves momentum. Damage points (TORCS scale)
    are added to both cars: 0.1 per N s of the elastic impulse 2 m_red v_n, x 1.5 for a car
    hit within 60 degrees of its nose (two 1150 kg cars: 115 points per m/s of approach speed).

    x, y [m] and vx, vy [m/s] are WORLD-frame positions and velocities, updated in place (the
    caller converts from and to car-frame velocities); yaw [rad]; mass [kg] (N,);
    ``out_damage`` (N,) accumulates. Returns the number of pairs resolved.
    """
    half_l = 0.5 * car_length
    half_w = 0.5 * car_width
    n_groups = group_start.shape[0] - 1
    counts = np.zeros(max(n_groups, 0), dtype=np.int64)
    for g in prange(n_groups):
        g0 = group_start[g]
        g1 = group_start[g + 1]
        count = 0
        for i in range(g0, g1):
            j = other[i]
            if not hit[i] or j < g0 or j >= g1 or j == i:
                continue
            if other[j] == i and j < i:
                continue  # the same pair, handled from j
            d, nx, ny = _box_contact(x[i], y[i], yaw[i], x[j], y[j], yaw[j], half_l, half_w)
            if d <= 0.0:
                continue
            count += 1
            wi = 1.0 / mass[i]
            wj = 1.0 / mass[j]
            push = (d + SEPARATION_SLOP) / (wi + wj)
            x[i] -= nx * push * wi
            y[i] -= ny * push * wi
            x[j] += nx * push * wj
            y[j] += ny * push * wj
            v_n = (vx[j] - vx[i]) * nx + (vy[j] - vy[i]) * ny
            if v_n >= 0.0:
                continue  # already separating
            m_red = 1.0 / (wi + wj)
            impulse = -(1.0 + restitution) * m_red * v_n
            vx[i] -= impulse * wi * nx
            vy[i] -= impulse * wi * ny
            vx[j] += impulse * wj * nx
            vy[j] += impulse * wj * ny
            base = DAMAGE_PER_IMPULSE * 2.0 * m_red * (-v_n)
            # Contact direction in each car's frame: +n for i, -n for j.
            front_i = nx * math.cos(yaw[i]) + ny * math.sin(yaw[i]) > 0.5
            front_j = -(nx * math.cos(yaw[j]) + ny * math.sin(yaw[j])) > 0.5
            out_damage[i] += base * (FRONT_DAMAGE_FACTOR if front_i else 1.0)
            out_damage[j] += base * (FRONT_DAMAGE_FACTOR if front_j else 1.0)
        counts[g] = count
    return counts.sum()


resolve_collisions_serial, resolve_collisions_parallel = serial_and_parallel(
    _resolve_collisions_impl
)


def resolve_collisions(
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    mass: np.ndarray | float,
    group_start: np.ndarray,
    hit: np.ndarray,
    other: np.ndarray,
    restitution: float,
    out_damage: np.ndarray,
    car_length: float = 4.8,
    car_width: float = 1.9,
    parallel: bool | None = None,
) -> int:
    """Push the overlapping pairs of :func:`detect_collisions` apart and exchange momentum.

    See :func:`resolve_collisions_serial` (the kernel). ``vx, vy`` are WORLD-frame velocities
    [m/s], updated in place with x, y [m]; ``mass`` [kg] is one value for every car or (N,);
    ``restitution`` in [0, 1]; damage points accumulate in ``out_damage`` (N,). Returns the
    number of pairs resolved.
    """
    m = np.asarray(mass, dtype=np.float64)
    if m.ndim == 0:
        m = np.full(x.shape[0], float(m))
    if parallel is None:
        parallel = x.shape[0] >= PARALLEL_MIN_CARS
    kernel = resolve_collisions_parallel if parallel else resolve_collisions_serial
    pairs = kernel(
        x, y, yaw, vx, vy, m, group_start, hit, other, float(restitution), out_damage,
        float(car_length), float(car_width),
    )  # fmt: skip
    return int(pairs)
