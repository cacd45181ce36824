"""The per-step bookkeeping of the driving task, compiled: reward terms, episode ends, progress.

Term columns follow :data:`kerb.envs.rewards.TERMS`; the maths of each term is described there.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from kerb.envs.rewards import TERM_INDEX, V_REF_MPS
from kerb.sim.scr_fields import COL

_SPEED_X = COL["speedX"]
_ANGLE = COL["angle"]
_TRACK_POS = COL["trackPos"]
_T_SPEED = TERM_INDEX["speed_along"]
_T_LAT = TERM_INDEX["lateral_speed"]
_T_CENTRE = TERM_INDEX["off_centre"]
_T_OFF = TERM_INDEX["off_track"]
_T_BACK = TERM_INDEX["backward"]
_T_COLL = TERM_INDEX["collision"]
_T_LIMIT = TERM_INDEX["speed_limit"]
_T_STEER = TERM_INDEX["steer_change"]
_T_ALIVE = TERM_INDEX["alive"]
_T_STALL = TERM_INDEX["stalled"]


@njit(cache=True)
def task_outcome(  # noqa: PLR0913
    sensors: np.ndarray,
    ego: np.ndarray,
    collided: np.ndarray,
    dist_raced: np.ndarray,
    best_laps: np.ndarray,
    steer: np.ndarray,
    prev_steer: np.ndarray,
    progress_mark: np.ndarray,
    no_progress: np.ndarray,
    steps: np.ndarray,
    collisions: np.ndarray,
    weights: np.ndarray,
    limits: np.ndarray,
    flags: np.ndarray,
    terms: np.ndarray,
    reward: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
) -> None:
    """One step's outcome for every group, in place.

    ``limits``: speed limit [m/s] (inf: none), backward speed [m/s], min progress [m],
    no-progress steps, max steps, max laps (0: none). ``flags``: terminate off track,
    terminate on collision, terminate on stall.
    """
    speed_limit, backward_mps, min_progress = limits[0], limits[1], limits[2]
    no_progress_steps, max_steps, max_laps = limits[3], limits[4], limits[5]
    for g in range(ego.shape[0]):
        i = ego[g]
        v = sensors[i, _SPEED_X] / 3.6
        angle = sensors[i, _ANGLE]
        pos = sensors[i, _TRACK_POS]
        off = abs(pos) > 1.0
        along = v * math.cos(angle)
        back = along < -backward_mps
        hit = collided[i]
        steps[g] += 1
        if hit:
            collisions[g] += 1
        if dist_raced[i] - progress_mark[g] >= min_progress:
            progress_mark[g] = dist_raced[i]
            no_progress[g] = 0
        else:
            no_progress[g] += 1
        terms[g, _T_SPEED] = along / V_REF_MPS
        terms[g, _T_LAT] = -abs(v * math.sin(angle)) / V_REF_MPS
        terms[g, _T_CENTRE] = -abs(v) * abs(pos) / V_REF_MPS
        terms[g, _T_OFF] = -1.0 if off else 0.0
        terms[g, _T_BACK] = -1.0 if back else 0.0
        terms[g, _T_COLL] = -1.0 if hit else 0.0
        terms[g, _T_LIMIT] = -max(0.0, v - speed_limit) / V_REF_MPS
        terms[g, _T_STEER] = -abs(steer[g] - prev_steer[g])
        terms[g, _T_ALIVE] = 1.0
        stalled = no_progress[g] >= no_progress_steps
        terms[g, _T_STALL] = -1.0 if stalled and flags[2] else 0.0
        prev_steer[g] = steer[g]
        total = 0.0
        for k in range(weights.shape[0]):
            total += weights[k] * terms[g, k]
        reward[g] = total
        term = back or (off and flags[0]) or (hit and flags[1]) or (stalled and flags[2])
        trunc = steps[g] >= max_steps or stalled
        if max_laps > 0 and best_laps[i] >= max_laps:
            trunc = True
        terminated[g] = term
        truncated[g] = trunc and not term


@njit(cache=True)
def first_bad_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[int, int, int]:
    """(code, row, column) of the first bad entry: code 0 none, 1 not finite, 2 out of range."""
    tol = 1e-6
    for g in range(a.shape[0]):
        for j in range(a.shape[1]):
            x = a[g, j]
            if not math.isfinite(x):
                return 1, g, j
            if x < low[j] - tol or x > high[j] + tol:
                return 2, g, j
    return 0, 0, 0
