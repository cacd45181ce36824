"""The scripted opponent driver: lane choice, speed and steering of every opponent.

:func:`opponent_actions`: pure-pursuit steering towards a point of its lane a speed-dependent
distance ahead; speed P-control towards its target speed, capped by what grip allows in the
curves ahead (v <= sqrt(CORNER_GRIP_SHARE mu_safe g / |curvature|), braking for them in time)
and braking within a friction circle; car-following with the interaction term of the
Intelligent Driver Model (equilibrium gap ``min_gap + v * time_gap``); overtaking by switching
to a free neighbouring lane (room to swerve, a window ahead and behind clear) and returning to
its preferred lane once that lane is free again. Place spawned cars at :func:`start_speeds`,
not at their target speed: a car put into a tight curve at 140 km/h slides off whatever it does.

Conventions: world x, y [m]; yaw [rad] counter-clockwise from +x; s [m] along the centreline;
t [m] lateral offset, + left; speeds [m/s] unless a name says ``_kmh``. Actions are the car's
rows ``[steer, accel, brake, gear, clutch]`` (:mod:`kerb.sim.car`'s ``A_*`` columns) with steer
in [-1, 1] (+1 = full left). The kernels read the driver settings from
:attr:`~kerb.sim.traffic.config.TrafficConfig.driver_params` by its ``P_*`` columns.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from kerb.sim._jit import PARALLEL_MIN_CARS, cached_njit, fingerprint, serial_and_parallel
from kerb.sim.car import A_ACCEL, A_BRAKE, A_CLUTCH, A_GEAR, A_STEER
from kerb.sim.track import CURV, LEN, S0, WIDTH, find_piece, heading_at, pose_at, wrap_angle
from kerb.sim.traffic.config import PARAMS, TrafficConfig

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

# Columns of TrafficConfig.driver_params, by name (kerb.sim.traffic.config.PARAMS).
P_TIME_GAP = PARAMS["time_gap"]
P_MIN_GAP = PARAMS["min_gap"]
P_MAX_ACCEL = PARAMS["max_accel"]
P_COMFORT_DECEL = PARAMS["comfort_decel"]
P_CURVE_DECEL = PARAMS["curve_decel"]
P_SPEED_GAIN = PARAMS["speed_gain"]
P_FULL_THROTTLE = PARAMS["full_throttle_accel"]
P_FULL_BRAKE = PARAMS["full_brake_decel"]
P_MAX_DECEL = PARAMS["max_decel"]
P_LOOKAHEAD = PARAMS["lookahead"]
P_LOOKAHEAD_TIME = PARAMS["lookahead_time"]
P_WHEELBASE = PARAMS["wheelbase"]
P_MAX_STEER = PARAMS["max_steer_rad"]
P_LANE_SLOPE = PARAMS["lane_change_slope"]
P_LANE_SPEED = PARAMS["lane_change_speed"]
P_LANE_ACCEL = PARAMS["lane_change_accel"]
P_LAT_MARGIN = PARAMS["lateral_margin"]
P_SENSE_RANGE = PARAMS["sense_range"]
P_PREVIEW_MAX = PARAMS["preview_max"]
P_OVERTAKE = PARAMS["overtake"]
P_OT_AHEAD = PARAMS["overtake_ahead"]
P_OT_BEHIND = PARAMS["overtake_behind"]
P_OT_CLOSING_TIME = PARAMS["overtake_closing_time"]
P_CAR_LENGTH = PARAMS["car_length"]
P_CAR_WIDTH = PARAMS["car_width"]
P_MU_G = PARAMS["mu_g"]
"""mu_safe * G [m/s^2]."""
P_RECOVERY_SPEED = PARAMS["recovery_speed"]
"""recovery_speed_kmh in m/s."""
P_OT_MARGIN = PARAMS["overtake_margin"]
"""overtake_margin_kmh in m/s."""

_CACHE_KEY = fingerprint(
    PARAMS.columns, (S0, LEN, CURV, WIDTH), (A_STEER, A_ACCEL, A_BRAKE, A_GEAR, A_CLUTCH)
)
"""The kernels below read column numbers defined in other modules (the driver parameter
vector, the track table, the action rows): their numba caches are keyed on them."""
_njit = cached_njit(_CACHE_KEY)


@_njit
def _wrap_ds(d: float, length: float) -> float:
    """Signed distance along the lap in [-length / 2, length / 2)."""
    d = d % length
    if d >= 0.5 * length:
        d -= length
    return d


@_njit
def _piece_of(table: np.ndarray, s: float, hint: int) -> int:
    """The piece holding ``s``: ``hint`` when it does, else a binary search."""
    if 0 <= hint < table.shape[0] and table[hint, S0] <= s <= table[hint, S0] + table[hint, LEN]:
        return hint
    return find_piece(table, s)


@_njit
def _lane_t(fraction: float, half_width: float, car_width: float) -> float:
    """Lane centre offset [m] for a lane at ``fraction`` of the half width, kept on the road."""
    limit = max(half_width - 0.5 * car_width - 0.3, 0.0)
    return min(max(fraction * half_width, -limit), limit)


@_njit
def _pass_lane(lane_i: int, home: int, n_lanes: int) -> int:
    """The neighbouring lane to pass in, the one towards ``home`` first; -1 for none."""
    first = lane_i - 1 if 0 <= home < lane_i else lane_i + 1
    if 0 <= first < n_lanes:
        return first
    second = 2 * lane_i - first
    if 0 <= second < n_lanes:
        return second
    return -1


@_njit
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


@_njit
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


@_njit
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


@_njit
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


@_njit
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


@_njit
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


@_njit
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
    gear_speeds: np.ndarray, learnt: int, egos: bool,
) -> None:  # fmt: skip
    """Action rows ``out_actions[i] = [steer, accel, brake, gear, clutch]`` of every opponent
    (``egos`` False) or of every ego car (``egos`` True: the same driver at the wheel of the
    ego cars, for the traffic demonstrator). The first ``learnt`` cars of each group are the
    ego cars, the others the opponents.

    Arrays are (N,) over all cars: x, y [m], yaw [rad], speed [m/s forward], s [m], t [m, + left],
    piece (the track piece holding s; a wrong hint costs a binary search), target_speed [m/s],
    lane (int64 index into ``lane_offsets``, updated in place when the driver changes lane),
    home_lane (int64, the lane it returns to after passing; out of range: none).
    ``lane_offsets`` (num_lanes,) are fractions of the local half width;
    ``params`` is :attr:`TrafficConfig.driver_params`, ``gear_speeds`` is
    :attr:`TrafficConfig.gear_up_speeds`. The rows of the other kind are left untouched.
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
        lo = g0 if egos else g0 + learnt
        hi = g0 + learnt if egos else g1
        for i in range(lo, hi):
            _drive_one(
                i, g0, g1, table, track_length, x, y, yaw, speed, s, t, t_front, t_rear, span,
                pieces[i], target_speed, lane, home_lane, lane_offsets, out_actions, params,
                gear_speeds,
            )  # fmt: skip


opponent_actions_serial, opponent_actions_parallel = serial_and_parallel(
    _opponent_actions_impl, key=_CACHE_KEY
)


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
    learnt: int = 1,
    egos: bool = False,
) -> None:
    """Fill the action rows (N, 5) ``[steer, accel, brake, gear, clutch]`` of every opponent
    (the cars of each group after its first ``learnt``), or with ``egos`` of every ego car
    instead (the first ``learnt``: the same driver at their wheel, towards their
    ``target_speed`` rows, for the traffic demonstrator); the other rows of ``lane`` and
    ``out_actions`` are left as they are.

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
        config.gear_up_speeds, int(learnt), bool(egos),
    )  # fmt: skip


@_njit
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
