"""A racing line and a driver that follows it near the grip limit.

* **Line.** Lateral offsets ``n(s)`` [m, + left] from the centreline on a grid of centreline
  distances ``s``, within ``+-(width / 2 - margin_m)``, that minimise the integral of the
  path's curvature squared over the closed lap (the classic minimum-curvature line). The
  path's discrete curvature (turning angle of the polyline over its mean edge length) is
  linearised round the current offsets (its Jacobian is tridiagonal, periodic) and each
  Gauss-Newton step is a box-constrained sparse quadratic programme (:func:`box_qp`, a
  primal-dual active-set method); a few steps converge.
* **Speed.** On the line's curvature ``k``, grip rises with the downforce: per axle
  ``grip_scale * tyre_mu`` times the tyres' load sensitivity times the axle's load (its share
  of the weight plus ``0.5 rho ClA v^2``), over the mass, gives ``a_max(v)``
  (:func:`lateral_grip_mps2`; ``mu g`` for a car without wings or load sensitivity), and the
  corner speed solves ``v^2 k = a_max(v)``. A forward pass accelerates by the engine's force
  in the best gear (capped by the driven axle's grip), a backward pass brakes by
  ``brake_decel_mps2`` at most, both within the friction circle left by the lateral
  acceleration ``v^2 k`` and with the aerodynamic drag.
* **Driver.** From ``distFromStart`` (privileged map knowledge) it reads the line's offset,
  heading and curvature a short preview ahead and steers by curvature feed-forward
  (``atan(wheelbase k)``), the heading error to the line and ``atan(k_offset e / (v + 5))``
  of the lateral error ``e`` [m] to it (Stanley's law, capped); it throttles or brakes to the
  profile ``lookahead_s`` ahead as :class:`kerb.agents.speed_profile.SpeedProfileDriver` does,
  with traction control and anti-lock from ``wheelSpinVel``. It is deterministic and batched
  over sensor rows. Defaults: in TORCS's car1-stock1 it laps g-track-1, aalborg, e-track-2,
  alpine-1 and forza in kerb and in real TORCS without leaving the road (``grip_scale`` 0.75
  leaves e-track-2's road in TORCS; 0.8 laps all five in kerb).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

from kerb.sim.car import STEER_LOCK_RAD, CarParams
from kerb.sim.scr_fields import COL, SLICES
from kerb.sim.track import Track


@dataclass(frozen=True)
class RacingLineConfig:
    """The line's bounds, the profile's grip and the gains of :class:`RacingLineDriver`."""

    margin_m: float = 1.6
    """Distance kept between the car's centre and each road edge on the line [m]."""
    step_m: float = 3.0
    """Grid spacing of the line along the centreline [m]."""
    iterations: int = 30
    """Gauss-Newton steps of the minimum-curvature solve."""
    grip_scale: float = 0.7
    """Share of the car's peak tyre friction the profile plans with [-]."""
    downforce_scale: float = 1.0
    """Share of the car's downforce the profile counts on [-]."""
    accel_scale: float = 1.0
    """Share of the engine's force (in the best gear) the forward pass plans with [-]."""
    brake_decel_mps2: float = 14.0
    """Deceleration cap of the braking zones (grip permitting) [m/s^2]."""
    top_speed_kmh: float = 330.0
    """Cap of the profile [km/h]."""
    lookahead_s: float = 0.3
    """The speed target is the profile this far ahead at the current speed [s]."""
    preview_s: float = 0.1
    """The steering reads the line this far ahead at the current speed [s]."""
    k_speed: float = 0.1
    """Throttle/brake gain on the speed error [1 per km/h]."""
    k_heading: float = 1.0
    """Steering gain on the heading error to the line [rad of wheel angle per rad]."""
    k_offset_mps: float = 5.0
    """Stanley gain on the lateral error to the line: ``atan(k e / (v + 5 m/s))`` [m/s per
    m]..."""
    max_offset_steer_rad: float = 0.15
    """...capped at this wheel angle (no full lock from rest towards a line metres away) [rad]."""
    k_feedforward: float = 1.0
    """Gain on the curvature feed-forward ``atan(wheelbase k)`` [-]."""
    traction_slip: float = 0.05
    """Traction control: the throttle is cut from this slip of the rear wheels over the front
    ones (``wheelSpinVel``) [-]..."""
    traction_band: float = 0.1
    """...to none at this much more slip [-]."""
    abs_slip: float = 0.03
    """Anti-lock: the brake is eased from this slip of the front wheels under the rear ones
    (``wheelSpinVel``; the front axle takes most of the braking and locks first) [-]..."""
    abs_band: float = 0.05
    """...to released at this much more slip [-]."""
    traction_min_kmh: float = 40.0
    """Traction control and anti-lock act from this speed on (a launch from rest spins the rear
    wheels against still front ones) [km/h]."""

    def __post_init__(self) -> None:
        for name in ("step_m", "grip_scale", "brake_decel_mps2", "top_speed_kmh", "accel_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")
        for name in ("margin_m", "downforce_scale", "lookahead_s", "preview_s", "k_offset_mps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0, got {value}")
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def path_curvature(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of the closed polyline through points (x, y) (M,) [m]: curvature at each point [1/m,
    + left] (the turning angle over the mean length of its two edges), heading at each point
    [rad] (the mean of its edges') and the length of the edge from each point to the next
    [m]."""
    dx, dy = np.roll(x, -1) - x, np.roll(y, -1) - y
    edge = np.hypot(dx, dy)
    phi = np.arctan2(dy, dx)
    turn = _wrap(phi - np.roll(phi, 1))
    mean_edge = 0.5 * (edge + np.roll(edge, 1))
    heading = np.roll(phi, 1) + 0.5 * turn
    return turn / mean_edge, heading, edge


def box_qp(
    hessian: sparse.csc_matrix,
    gradient: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_iter: int = 100,
) -> np.ndarray:
    """The minimiser of ``x H x / 2 + g x`` within ``lower <= x <= upper`` for a sparse
    positive-definite ``hessian`` H (the primal-dual active-set method: the bounds held where
    the multiplier or the violation says so, a sparse solve on the free rest, until the sets
    stop changing; clipped if they never do)."""
    m = gradient.size
    x = np.clip(np.zeros(m), lower, upper)
    mult = np.zeros(m)
    c = float(hessian.diagonal().mean())
    at_up = np.zeros(m, dtype=bool)
    at_lo = np.zeros(m, dtype=bool)
    for it in range(max_iter):
        new_up = mult + c * (x - upper) > 0
        new_lo = (mult + c * (x - lower) < 0) & ~new_up
        if it > 0 and np.array_equal(new_up, at_up) and np.array_equal(new_lo, at_lo):
            break
        at_up, at_lo = new_up, new_lo
        held = at_up | at_lo
        x = np.where(at_up, upper, np.where(at_lo, lower, 0.0))
        free = np.flatnonzero(~held)
        if free.size:
            rhs = -gradient[free] - hessian[free][:, np.flatnonzero(held)] @ x[held]
            x[free] = spsolve(hessian[free][:, free].tocsc(), rhs)
        mult = np.where(held, -(hessian @ x + gradient), 0.0)
    return np.clip(x, lower, upper)


def min_curvature_offsets(
    track: Track, step_m: float = 3.0, margin_m: float = 1.6, iterations: int = 30
) -> tuple[np.ndarray, np.ndarray]:
    """The grid (M,) [m] of centreline distances and the minimum-curvature line's offsets
    (M,) [m, + left] at them, within ``+-(width / 2 - margin_m)`` (see the module
    docstring). M is a multiple of 3 (the Jacobian's colouring)."""
    m = max(3 * int(math.ceil(track.length / (3.0 * step_m))), 6)
    s = np.linspace(0.0, track.length, m, endpoint=False)
    half = np.maximum(np.asarray(track.width_at(s), dtype=np.float64) / 2.0 - margin_m, 0.0)
    cx, cy, h = track.pose(s)
    nx, ny = -np.sin(h), np.cos(h)
    offsets = np.zeros(m)

    def curvature(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k, _, edge = path_curvature(cx + n * nx, cy + n * ny)
        return k, 0.5 * (edge + np.roll(edge, 1))

    eps = 1e-4
    rows = np.concatenate([np.arange(m)] * 3)
    cols = np.concatenate([(np.arange(m) + d) % m for d in (-1, 0, 1)])
    for _ in range(iterations):
        k0, length = curvature(offsets)
        # Curvature at i depends on offsets i-1, i, i+1: three perturbations (every third
        # offset at a time) give the whole tridiagonal, periodic Jacobian.
        values = np.zeros(3 * m)
        for colour in range(3):
            bump = np.zeros(m)
            bump[colour::3] = eps
            dk = (curvature(offsets + bump)[0] - k0) / eps
            for d_i, d in enumerate((-1, 0, 1)):
                j = (np.arange(m) + d) % m
                values[d_i * m : (d_i + 1) * m] += np.where(j % 3 == colour, dk, 0.0)
        j_mat = sparse.coo_matrix((values, (rows, cols)), shape=(m, m)).tocsr()
        weighted = sparse.diags(np.sqrt(length)) @ j_mat
        hessian = (weighted.T @ weighted).tocsc()
        damping = 1e-6 * float(hessian.diagonal().mean())
        hessian = hessian + damping * sparse.identity(m, format="csc")
        gradient = weighted.T @ (np.sqrt(length) * k0)
        step = box_qp(hessian, gradient, -half - offsets, half - offsets)
        offsets = np.clip(offsets + step, -half, half)
        if float(np.max(np.abs(step))) < 1e-4:
            break
    return s, offsets


def engine_accel_mps2(car: CarParams, v: np.ndarray) -> np.ndarray:
    """The car's forward acceleration from the engine at full load in its best gear at speeds
    ``v`` [m/s] (no drag, no grip limit) [m/s^2]."""
    v = np.asarray(v, dtype=np.float64)
    rpm_tab = np.asarray(car.torque_curve_rpm)
    nm_tab = np.asarray(car.torque_curve_nm)
    mass = car.mass_kg + car.wheel_inertia_kgm2 / car.tyre_radius_m**2
    best = np.zeros_like(v)
    for ratio in car.gear_ratios:
        total = ratio * car.final_drive
        rpm = np.maximum(v / car.tyre_radius_m * total * 60.0 / (2.0 * math.pi), car.launch_rpm)
        torque = np.where(rpm < car.redline_rpm, np.interp(rpm, rpm_tab, nm_tab), 0.0)
        force = torque * total * car.driveline_efficiency / car.tyre_radius_m
        best = np.maximum(best, force / mass)
    return best


def lateral_grip_mps2(car: CarParams, v: np.ndarray, config: RacingLineConfig) -> np.ndarray:
    """The acceleration [m/s^2] the tyres of ``car`` hold at speeds ``v`` [m/s]: per axle
    ``grip_scale * tyre_mu`` times TORCS's load sensitivity (:meth:`CarParams.load_factor`)
    times the axle's load, its static share of the weight plus its downforce (scaled by
    ``downforce_scale``), over the share of the mass the axle turns (the static one); the
    axle that saturates first (the front one of a car with more downforce at the rear) sets
    the limit."""
    v2 = np.asarray(v, dtype=np.float64) ** 2
    q = 0.5 * car.air_density_kgm3 * config.downforce_scale
    weight = car.mass_kg * car.gravity_mps2
    rear_share = car.cg_to_front_m / car.wheelbase_m
    limit = np.full_like(v2, np.inf)
    for front, share, area in (
        (True, 1.0 - rear_share, car.lift_area_front_m2),
        (False, rear_share, car.lift_area_rear_m2),
    ):
        load = weight * share + q * area * v2
        limit = np.minimum(limit, _load_factor(car, load, front) * load / (car.mass_kg * share))
    return config.grip_scale * car.tyre_mu * limit


def _load_factor(car: CarParams, load_n: np.ndarray, front: bool) -> np.ndarray:
    """:meth:`CarParams.load_factor` over an array of loads [N]."""
    lf_min, lf_max = car.tyre_load_factor_min, car.tyre_load_factor_max
    if lf_max <= lf_min:
        return np.full_like(load_n, lf_min)
    ref = car.tyre_ref_load_front_n if front else car.tyre_ref_load_rear_n
    k = math.log((1.0 - lf_min) / (lf_max - lf_min))
    return lf_min + (lf_max - lf_min) * np.exp(k * load_n / ref)


def corner_speed_mps(curvature: np.ndarray, car: CarParams, config: RacingLineConfig) -> np.ndarray:
    """The speed [m/s] at which ``v^2 |k|`` reaches :func:`lateral_grip_mps2` on curvatures
    ``k`` [1/m] (bisection), capped at ``top_speed_kmh``."""
    kappa = np.abs(np.asarray(curvature, dtype=np.float64))
    v_top = config.top_speed_kmh / 3.6
    lo, hi = np.zeros_like(kappa), np.full_like(kappa, v_top)
    fits_top = lateral_grip_mps2(car, hi, config) >= v_top**2 * kappa
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        holds = lateral_grip_mps2(car, mid, config) >= mid**2 * kappa
        lo, hi = np.where(holds, mid, lo), np.where(holds, hi, mid)
    return np.where(fits_top, v_top, lo)


def racing_speed_profile(
    curvature: np.ndarray, edge_m: np.ndarray, car: CarParams, config: RacingLineConfig
) -> np.ndarray:
    """Planned speed [m/s] at each point of a closed path of ``curvature`` (M,) [1/m] whose
    edges from each point to the next are ``edge_m`` (M,) [m] long (see the module
    docstring)."""
    kappa = np.abs(np.asarray(curvature, dtype=np.float64))
    m = kappa.size
    q_drag = 0.5 * car.air_density_kgm3 * car.drag_area_m2 / car.mass_kg
    v = corner_speed_mps(kappa, car, config)
    # Tables over speed of the grip, the driven (rear) axle's grip and the engine's force.
    speeds = np.linspace(0.0, config.top_speed_kmh / 3.6 + 1.0, 400)
    grip_tab = lateral_grip_mps2(car, speeds, config)
    rear_share = car.cg_to_front_m / car.wheelbase_m
    rear_weight = car.mass_kg * car.gravity_mps2 * rear_share
    rear_load = rear_weight + 0.5 * car.air_density_kgm3 * config.downforce_scale * (
        car.lift_area_rear_m2 * speeds**2
    )
    traction_tab = (
        config.grip_scale
        * car.tyre_mu
        * _load_factor(car, rear_load, front=False)
        * rear_load
        / car.mass_kg
    )
    engine_tab = config.accel_scale * engine_accel_mps2(car, speeds)

    def spare(speed: float, k: float) -> float:
        """Longitudinal grip [m/s^2] left by the lateral acceleration at ``speed``."""
        total = float(np.interp(speed, speeds, grip_tab))
        lateral = speed * speed * k
        return math.sqrt(max(total * total - lateral * lateral, 0.0))

    for _ in range(2):  # forward: accelerate out of the bends (twice: round the line)
        for i in range(m):
            j = (i + 1) % m
            u = v[i]
            drive = min(
                float(np.interp(u, speeds, engine_tab)),
                float(np.interp(u, speeds, traction_tab)),
                spare(u, kappa[i]),
            )
            # (The engine covers the drag at the grip limit: no forward-pass deceleration.)
            reach = math.sqrt(u * u + 2.0 * max(drive - q_drag * u * u, 0.0) * edge_m[i])
            if v[j] > reach:
                v[j] = reach
    for _ in range(2):  # backward: brake into them
        for i in range(m - 1, -1, -1):
            j = (i + 1) % m
            u = v[j]
            brake = min(config.brake_decel_mps2, spare(u, kappa[j])) + q_drag * u * u
            reach = math.sqrt(u * u + 2.0 * brake * edge_m[i])
            if v[i] > reach:
                v[i] = reach
    return v


@dataclass(frozen=True)
class RacingLine:
    """A racing line on a grid of centreline distances and its speed profile."""

    grid_m: np.ndarray
    """Centreline distances of the grid (M,) [m]."""
    offset_m: np.ndarray
    """The line's offset from the centreline (M,) [m, + left]."""
    half_width_m: np.ndarray
    """The road's half width (M,) [m]."""
    heading_rel_rad: np.ndarray
    """The line's heading minus the centreline's (M,) [rad, + left]."""
    curvature: np.ndarray
    """The line's curvature (M,) [1/m, + left]."""
    speed_mps: np.ndarray
    """The planned speed (M,) [m/s]."""
    lap_time_s: float
    """The profile's lap time on the line [s]."""


def racing_line(track: Track, car: CarParams, config: RacingLineConfig) -> RacingLine:
    """The minimum-curvature line of ``track`` and its speed profile for ``car``."""
    s, n = min_curvature_offsets(track, config.step_m, config.margin_m, config.iterations)
    cx, cy, h = track.pose(s)
    k, heading, edge = path_curvature(cx - n * np.sin(h), cy + n * np.cos(h))
    v = racing_speed_profile(k, edge, car, config)
    lap = float(np.sum(2.0 * edge / (v + np.roll(v, -1))))
    return RacingLine(
        grid_m=s,
        offset_m=n,
        half_width_m=np.asarray(track.width_at(s), dtype=np.float64) / 2.0,
        heading_rel_rad=_wrap(heading - h),
        curvature=k,
        speed_mps=v,
        lap_time_s=lap,
    )


class RacingLineDriver:
    """Follow :func:`racing_line` of ``track`` for ``car`` (default: kerb's own) from SCR sensor
    rows (see the module docstring)."""

    def __init__(
        self, track: Track, config: RacingLineConfig | None = None, car: CarParams | None = None
    ) -> None:
        self.config = config or RacingLineConfig()
        self.track = track
        self.car = car or CarParams()
        self.line = racing_line(track, self.car, self.config)

    def _at(self, s: np.ndarray, values: np.ndarray) -> np.ndarray:
        return np.interp(s % self.track.length, self.line.grid_m, values, period=self.track.length)

    def target_speed_kmh(self, sensors: np.ndarray) -> np.ndarray:
        """The profile's speed [km/h] ``lookahead_s`` ahead of each car of rows (G, 79)."""
        speed = np.maximum(sensors[:, COL["speedX"]], 0.0) / 3.6
        ahead = sensors[:, COL["distFromStart"]] + speed * self.config.lookahead_s
        return self._at(ahead, self.line.speed_mps) * 3.6

    def target_track_pos(self, sensors: np.ndarray) -> np.ndarray:
        """The line's trackPos (SCR's: + left, +-1 the edges) under each car of rows (G, 79)."""
        s = sensors[:, COL["distFromStart"]]
        return self._at(s, self.line.offset_m / self.line.half_width_m)

    def act(self, sensors: np.ndarray) -> np.ndarray:
        """Actions (G, 3) [steer, accel, brake] from SCR sensor rows (G, 79) or one row (79,)."""
        rows = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        cfg, line = self.config, self.line
        speed = np.maximum(rows[:, COL["speedX"]], 0.0) / 3.6
        here = rows[:, COL["distFromStart"]]
        ahead = speed * cfg.preview_s  # [m]
        s = here + ahead
        angle = rows[:, COL["angle"]]
        # How much the centreline turns over the preview [rad]: the car, straight on, ends up
        # that much more to the outside (half of it times the distance, to first order).
        turn = _wrap(self.track.heading(s) - self.track.heading(here))
        offset = rows[:, COL["trackPos"]] * self._at(here, line.half_width_m)  # [m, + left]
        error = offset - ahead * (np.sin(angle) + 0.5 * turn) - self._at(s, line.offset_m)
        # SCR's angle is the track's heading minus the car's: the car's heading error to the
        # line ahead is angle + the track's turn + the line's heading relative to the track.
        heading_error = angle + turn + self._at(s, line.heading_rel_rad)
        cap = cfg.max_offset_steer_rad
        feedforward = np.arctan(self.car.wheelbase_m * self._at(s, line.curvature))
        wheel = (
            cfg.k_feedforward * feedforward
            + cfg.k_heading * heading_error
            - np.clip(np.arctan(cfg.k_offset_mps * error / (speed + 5.0)), -cap, cap)
        )
        steer = np.clip(wheel / STEER_LOCK_RAD, -1.0, 1.0)
        err = self.target_speed_kmh(rows) - rows[:, COL["speedX"]]
        accel = np.clip(cfg.k_speed * err, 0.0, 1.0) * self.traction(rows)
        brake = np.clip(-cfg.k_speed * err, 0.0, 1.0) * self.anti_lock(rows)
        out = np.stack([steer, accel, brake], axis=1)
        return out if np.ndim(sensors) == 2 else out[0]

    def anti_lock(self, rows: np.ndarray) -> np.ndarray:
        """Share of the brake the anti-lock leaves (G,) [0, 1] from the slip of the front
        wheels under the rear ones (``wheelSpinVel``); all of it below ``traction_min_kmh``."""
        spin = rows[:, SLICES["wheelSpinVel"]]
        rear = np.maximum(0.5 * (spin[:, 2] + spin[:, 3]), 1.0)
        slip = 1.0 - 0.5 * (spin[:, 0] + spin[:, 1]) / rear
        cfg = self.config
        cut = np.clip((slip - cfg.abs_slip) / max(cfg.abs_band, 1e-9), 0.0, 1.0)
        return np.where(rows[:, COL["speedX"]] < cfg.traction_min_kmh, 1.0, 1.0 - cut)

    def traction(self, rows: np.ndarray) -> np.ndarray:
        """Share of the throttle the traction control leaves (G,) [0, 1] from the slip of the
        rear wheels over the front ones (SCR's ``wheelSpinVel``: FL, FR, RL, RR [rad/s]); all of
        it below ``traction_min_kmh``."""
        spin = rows[:, SLICES["wheelSpinVel"]]
        front = np.maximum(0.5 * (spin[:, 0] + spin[:, 1]), 1.0)
        slip = 0.5 * (spin[:, 2] + spin[:, 3]) / front - 1.0
        cfg = self.config
        band = max(cfg.traction_band, 1e-9)
        cut = np.clip((slip - cfg.traction_slip) / band, 0.0, 1.0)
        return np.where(rows[:, COL["speedX"]] < cfg.traction_min_kmh, 1.0, 1.0 - cut)
