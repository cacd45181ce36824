"""Spawning opponents: start positions, lanes and target speeds of every group's opponents."""

from __future__ import annotations

import numpy as np
from numba import njit

from kerb.sim.track import S0, WIDTH
from kerb.sim.traffic.config import TrafficConfig
from kerb.sim.traffic.driver import CREEP_SPEED, ROOM_QUEUE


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
