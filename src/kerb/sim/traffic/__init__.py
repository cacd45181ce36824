"""Scripted traffic: spawning opponents, driving them, and car-to-car collisions.

Cars live in *groups*: group ``g`` holds cars ``group_start[g] .. group_start[g + 1] - 1`` (one
group per vector-env copy). The first car of a group (index ``group_start[g]``) is the ego car,
driven by the learner; the others are scripted opponents. Cars of different groups never see or
touch each other.

Every kernel takes plain float64 / int64 arrays of length N (all cars of all groups), works one
group at a time and exists twice, compiled from one implementation written with
``numba.prange``: ``*_serial`` (``njit(cache=True)``) and ``*_parallel``
(``njit(parallel=True, cache=True)``, parallel over groups); the wrappers pick one.

Modules, bottom to top (each imports only those before it):

* :mod:`~kerb.sim.traffic.config`: :class:`TrafficConfig`, its packed parameter vector
  (:data:`PARAMS`, the ``P_*`` columns) and the group layout (:func:`make_group_start`);
* :mod:`~kerb.sim.traffic.driver`: the opponent driver (:func:`opponent_actions`,
  :func:`start_speeds`);
* :mod:`~kerb.sim.traffic.spawning`: start positions, lanes and speeds
  (:func:`spawn_opponents`);
* :mod:`~kerb.sim.traffic.collisions`: overlap detection and impulse resolution
  (:func:`detect_collisions`, :func:`resolve_collisions`).

This package re-exports their public names, so ``from kerb.sim.traffic import X`` works.
"""

from __future__ import annotations

from kerb.sim._jit import PARALLEL_MIN_CARS
from kerb.sim.traffic.collisions import (
    DAMAGE_PER_IMPULSE,
    FRONT_DAMAGE_FACTOR,
    SEPARATION_SLOP,
    detect_collisions,
    detect_collisions_parallel,
    resolve_collisions,
    resolve_collisions_parallel,
    resolve_collisions_serial,
)
from kerb.sim.traffic.config import (
    N_PARAMS,
    PARAMS,
    G,
    TrafficConfig,
    make_group_start,
)
from kerb.sim.traffic.driver import (
    COMBINED_GRIP_SHARE,
    CORNER_GRIP_SHARE,
    CREEP_GAP,
    CREEP_SPEED,
    EMERGENCY_LAT_SHARE,
    EMERGENCY_TTC,
    LANE_HYSTERESIS,
    LANE_KEEP_BAND,
    LANE_PULL,
    MIN_DECEL_SHARE,
    ROOM_CHECK,
    ROOM_QUEUE,
    opponent_actions,
    opponent_actions_parallel,
    opponent_actions_serial,
    start_speeds,
)
from kerb.sim.traffic.spawning import spawn_opponents

__all__ = [
    "COMBINED_GRIP_SHARE",
    "CORNER_GRIP_SHARE",
    "CREEP_GAP",
    "CREEP_SPEED",
    "DAMAGE_PER_IMPULSE",
    "EMERGENCY_LAT_SHARE",
    "EMERGENCY_TTC",
    "FRONT_DAMAGE_FACTOR",
    "G",
    "LANE_HYSTERESIS",
    "LANE_KEEP_BAND",
    "LANE_PULL",
    "MIN_DECEL_SHARE",
    "N_PARAMS",
    "PARALLEL_MIN_CARS",
    "PARAMS",
    "ROOM_CHECK",
    "ROOM_QUEUE",
    "SEPARATION_SLOP",
    "TrafficConfig",
    "detect_collisions",
    "detect_collisions_parallel",
    "make_group_start",
    "opponent_actions",
    "opponent_actions_parallel",
    "opponent_actions_serial",
    "resolve_collisions",
    "resolve_collisions_parallel",
    "resolve_collisions_serial",
    "spawn_opponents",
    "start_speeds",
]
