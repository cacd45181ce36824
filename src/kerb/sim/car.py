"""Batched vehicle dynamics of N cars of the TORCS kind (numpy + numba).

Model
-----
* **Body.** A dynamic bicycle model in the horizontal plane: position ``x, y`` [m] in the world,
  yaw [rad] counter-clockwise from +x, velocities ``vx`` (forward) and ``vy`` (left) [m/s] in the
  car frame and the yaw rate [rad/s]. One front axle (steered by ``steer * steer_lock_rad``,
  +1 = full left = positive yaw rate) and one rear, driven, axle.
* **Tyres.** Per axle, the pure lateral force is ``D f(B tan(alpha))`` with ``D = grip * mu *
  Fz`` and ``f`` a rational form of the simplified Pacejka curve ``sin(C atan z)`` (same slope,
  peak and sliding limit, within 1.5 % of it; see :func:`tyre_curve_coefficients`). The slip
  angle is taken in the wheel frame with ``|u|`` floored at ``low_speed_floor_mps``, so it works
  in reverse and at rest. Longitudinal demands (drive, brakes, engine braking) and the lateral
  force share a friction circle of radius ``D``: a braking demand and the lateral force are
  scaled down together along their direction (locked wheels still slow a sideways slide); a
  drive demand is served first and the lateral force gets what is left, so wheel spin leaves the
  rear axle no lateral grip. A car driven too fast into a curve therefore slides, braking hard
  in a turn understeers and flooring the throttle in a low gear mid-corner spins the car.
  Longitudinal slip is not integrated: tyre forces follow the demand up to the grip limit and
  the wheel spin velocities are an estimate from the demand and the grip it exceeded.
  Optional, as TORCS's tyres (all off by default): a curvature factor ``tyre_e`` takes the
  curve at ``z (1 - E) + E atan z``; a skid gain grows force and circle by ``1 + gain *
  min(s, 1.5)`` with the slip ``s`` (the sine of the slip angle, 1 added for an axle whose
  longitudinal demand exceeds its grip: locked or spinning); load sensitivity multiplies ``D``
  by ``min + (max - min) exp(ln((1 - min) / (max - min)) Fz / ref)`` per axle (1 at the
  reference load ``ref``).
* **Loads.** Static axle loads from the centre-of-gravity position plus longitudinal load
  transfer ``m * ax * h / L`` with ``ax`` low-pass filtered (``load_transfer_tau_s``, pitch of
  the suspension), plus each axle's downforce ``0.5 rho ClA vx^2`` (``lift_area_*_m2``, 0 by
  default; none moving backward), which raises that axle's grip. No lateral load transfer
  (single-track model).
* **Resistances.** Aerodynamic drag ``0.5 rho CdA |v| v`` on the velocity vector (wings'
  drag included in ``CdA``) and rolling resistance ``(Crr + extra) (m g + downforce)`` on
  ``vx``. The caller gives, per car and control step, a grip
  multiplier (1 on tarmac) and the extra rolling-resistance coefficient (0 on tarmac).
* **Grade.** On a road rising ``grade`` metres per metre gravity pulls the car back along its
  length with ``m g grade / sqrt(1 + grade**2)`` (m g sin of the slope; the car taken as
  heading along the road), given by the caller per car and control step (0 on the flat). The
  tyres' loads keep m g (cos of a 10 % slope is 0.995).
* **Brakes.** Full pedal gives ``brake_force_max_n`` at the contact patches, split by
  ``brake_front_bias`` and opposing each axle's rolling velocity. Close to rest the direction
  factor of brakes and rolling resistance ramps linearly over ``stop_speed_mps`` (raised when a
  long sub-step needs it): the velocity decays monotonically within each sub-step, so braking
  never reverses the direction of travel. Throttle and brake together at rest let the car creep
  at most ``stop_speed_mps * drive / brake force``.
* **Engine and gearbox.** Full-load torque curve (rpm -> N m, linear interpolation), idle and
  redline with a rev limiter that fades the throttle over ``limiter_band_rpm`` below the redline,
  engine braking at closed throttle (rising linearly from 0 at idle to ``engine_brake_nm`` at the
  redline). Six forward gears, neutral and reverse, final drive, driveline efficiency, rear-wheel
  drive. While the wheels turn the engine slower than the launch speed (``idle + throttle *
  (launch - idle)``), or the wrong way for the gear, the clutch slips: the engine runs at the
  launch speed and delivers its torque there, so the car pulls away from rest (and reverse gear
  can stop a car rolling forward). Engine rpm otherwise follows the rear axle's rolling speed
  through the gear and is reported clamped to [idle, redline]; wheel spin does not feed back on
  it. The clutch action (1 = disengaged) scales the transmitted torque; in neutral or with the
  clutch out the engine free-revs to ``idle + throttle * (redline - idle)``. With
  ``rpm_follows_wheel_spin`` (TORCS's engine turns with its rear wheels) the reported rpm, and
  the automatic gearbox's, follow the rear wheels' estimated spin instead, so wheel spin revs
  the engine and upshifts. Rotating inertia (``engine_inertia_kgm2`` through the gear, and
  ``wheel_inertia_kgm2``; 0 by default) adds ``I / r^2`` to the mass the forward force
  accelerates.
* **Shifting.** Every gear change cuts the drive for ``shift_time_s``. Automatic mode uses gears
  1..6 only (never reverse or neutral): it upshifts above ``upshift_rpm`` and downshifts below
  ``downshift_rpm``, at most once per ``shift_hold_s``; with the default ratios a downshift lands
  below the upshift speed, so it does not hunt. Manual mode takes the gear from the action
  (rounded, -1 reverse, 0 neutral, 1..6).
* **Fuel.** ``fuel_l_per_kwh`` litres per kWh of engine output (positive engine power only);
  the tank starts full (``fuel_tank_l``, 94 l by default); at 0 the throttle is cut
  (engine braking remains). The mass does not change with fuel.
* **Integration.** Each control step (``dt``, 0.02 s) runs ``substeps`` (10) sub-steps of
  semi-implicit Euler: forces from the current state, velocities updated, the body-frame
  velocity rotated by the (exactly orthogonal, Cayley) frame rotation, then pose from the new
  velocities. The stiffest modes are the tyres' damping at the low-speed floor and the brake
  ramp at rest; the kernel raises the floor and the ramp width where a long sub-step would
  exceed the explicit stability bound (the defaults at 2 ms need no raise), so coarser sub-steps
  stay stable too (checked down to one sub-step per control step).

Defaults: 1150 kg, 2.6 m wheelbase, 2000 kg m^2 yaw inertia, 0.33 m tyres, peak friction 1.9,
top speed about 280 km/h on the flat (drag limited in 6th), no downforce. TORCS's
``car1-stock1`` is heavier and stronger (1550 kg, 710 N m, 0.355 m tyres, wings and
downforce); the P-controller's flying laps agree within 2% on g-track-1, aalborg and e-track-2
(``benchmarks/torcs_fidelity.py``), but wheelSpinVel reads 7% lower in TORCS at the same speed
(its larger tyres). :func:`kerb.sim.torcs_car.car_params_from_torcs_xml` reads a TORCS car
(``car1-stock1`` itself) into these parameters.

Arrays
------
``state`` is float64 (N, N_STATE), C-contiguous, with the columns named by the module constants
below; ``gear`` is int64 (N,); ``actions`` float64 (N, N_ACTION) with columns ``A_*``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from kerb.sim._jit import PARALLEL_MIN_CARS, serial_and_parallel
from kerb.sim._params import ParamLayout

# --- state columns ------------------------------------------------------------------------
X = 0
"""World x of the centre of gravity [m]."""
Y = 1
"""World y of the centre of gravity [m]."""
YAW = 2
"""Heading [rad], counter-clockwise from +x, wrapped to [-pi, pi)."""
VX = 3
"""Forward velocity in the car frame [m/s]."""
VY = 4
"""Leftward velocity in the car frame [m/s]."""
YAW_RATE = 5
"""Yaw rate [rad/s], positive counter-clockwise (left turn)."""
RPM = 6
"""Engine speed [rev/min], in [idle, redline]."""
SPIN_FL = 7
"""Front-left wheel spin velocity [rad/s] (positive rolling forward)."""
SPIN_FR = 8
"""Front-right wheel spin velocity [rad/s]."""
SPIN_RL = 9
"""Rear-left wheel spin velocity [rad/s]."""
SPIN_RR = 10
"""Rear-right wheel spin velocity [rad/s]."""
FUEL = 11
"""Fuel left [l]."""
STEER = 12
"""Applied front wheel angle [rad], positive to the left."""
ACCEL_X = 13
"""Forward body-frame acceleration (specific force) averaged over the last control step [m/s^2]."""
ACCEL_Y = 14
"""Leftward body-frame acceleration averaged over the last control step [m/s^2]."""
GEAR_TIMER = 15
"""Time since the last gear change [s] (drive is cut while below ``shift_time_s``)."""
AX_LOAD = 16
"""Low-pass filtered forward acceleration used for load transfer [m/s^2]."""
N_STATE = 17

# --- action columns (the one definition: traffic, envs and the SCR server use these) -------
A_STEER = 0
"""Steering command in [-1, 1], +1 = full left."""
A_ACCEL = 1
"""Throttle in [0, 1]."""
A_BRAKE = 2
"""Brake pedal in [0, 1]."""
A_GEAR = 3
"""Requested gear -1..6 (manual mode only; rounded)."""
A_CLUTCH = 4
"""Clutch pedal in [0, 1], 1 = fully disengaged."""
N_ACTION = 5

STEER_LOCK_RAD = 0.366
"""TORCS's standard steering lock: steer = 1 turns the front wheels by this angle [rad]. The one
definition: the default of :attr:`CarParams.steer_lock_rad` and of the scripted opponents'
``max_steer_rad``, and the angle the P-controller scales its steering by."""

N_GEARS = 6
"""Forward gears."""
MAX_TORQUE_POINTS = 16
"""Most (rpm, N m) points of a torque curve (the parameter vector has room for them)."""

RAD_PER_S_TO_RPM = 60.0 / (2.0 * math.pi)

_SPIN_SLIP_AT_LIMIT = 0.08
"""Wheel-spin estimate: slip ratio when the longitudinal force reaches the grip limit."""
_SPIN_GAIN = 2.0
"""Wheel-spin estimate: extra slip ratio per unit of unmet longitudinal demand / grip."""
_SPIN_MAX = 3.0
"""Wheel-spin estimate: largest slip ratio for a driven (spinning) wheel."""
_SPIN_REF_SPEED = 3.0
"""Wheel-spin estimate: speed floor [m/s] turning slip ratio into slip speed (spin from rest)."""


@dataclass(frozen=True)
class CarParams:
    """Physical parameters of one car model (SI units; the unit is in each name)."""

    mass_kg: float = 1150.0
    """Total mass, driver and fuel included (constant)."""
    yaw_inertia_kgm2: float = 2000.0
    """Moment of inertia about the vertical axis."""
    wheelbase_m: float = 2.6
    """Distance between the axles."""
    cg_to_front_m: float = 1.3
    """Distance from the centre of gravity to the front axle (50/50 static weight split)."""
    cg_height_m: float = 0.3
    """Height of the centre of gravity (longitudinal load transfer)."""
    track_width_m: float = 1.6
    """Distance between left and right wheels (only for the per-wheel spin velocities)."""
    length_m: float = 4.6
    """Body length (collision box; not used by the dynamics)."""
    width_m: float = 1.9
    """Body width (collision box; not used by the dynamics)."""
    tyre_radius_m: float = 0.33
    """Rolling radius of every wheel."""
    tyre_mu: float = 1.9
    """Peak tyre friction coefficient on tarmac (multiplied by the per-car grip)."""
    tyre_b_front: float = 14.0
    """Pacejka stiffness factor B of the front tyres [1/rad]."""
    tyre_b_rear: float = 16.0
    """Pacejka stiffness factor B of the rear tyres [1/rad] (stiffer: stable understeer)."""
    tyre_c: float = 1.45
    """Pacejka shape factor C [-] in (1, 2): peak at B tan(alpha) = tan(pi / 2C), sliding at
    sin(C pi / 2) of the peak."""
    tyre_e: float = 0.0
    """Pacejka curvature factor E [-] in [0, 1) (TORCS's tyre ``elasticity``): the curve is taken
    at ``z (1 - E) + E atan(z)``; 0 leaves it as it is."""
    tyre_skid_gain: float = 0.0
    """TORCS's skid factor [-] (0.3 for its robots' default skill level): the tyre force grows by
    ``1 + gain * min(s, 1.5)`` with the slip ``s`` (sine of the slip angle, 1 for a locked or
    spinning axle); 0 leaves the curve's peak as the limit."""
    tyre_load_factor_min: float = 1.0
    """Load sensitivity: friction multiplier at very large load [-] (TORCS's lfMin, <= 1)."""
    tyre_load_factor_max: float = 1.0
    """Load sensitivity: friction multiplier at zero load [-] (TORCS's lfMax, >= 1); equal to
    ``tyre_load_factor_min`` (both 1): no load sensitivity."""
    tyre_ref_load_front_n: float = 0.0
    """Load sensitivity: front axle load at which the multiplier is 1 [N] (TORCS's opLoad of
    both front wheels); unused without load sensitivity."""
    tyre_ref_load_rear_n: float = 0.0
    """Load sensitivity: rear axle load at which the multiplier is 1 [N]."""
    steer_lock_rad: float = STEER_LOCK_RAD
    """Front wheel angle at full steering command."""
    brake_force_max_n: float = 28000.0
    """Total brake force at the contact patches at full pedal (exceeds grip on both axles)."""
    brake_front_bias: float = 0.6
    """Fraction of the brake force on the front axle."""
    drag_area_m2: float = 0.8
    """Drag coefficient times frontal area, Cd*A [m^2] (wings included)."""
    lift_area_front_m2: float = 0.0
    """Downforce coefficient times area on the front axle [m^2]: ``0.5 rho ClA vx^2`` [N]."""
    lift_area_rear_m2: float = 0.0
    """Downforce coefficient times area on the rear axle [m^2]."""
    air_density_kgm3: float = 1.2
    """Air density."""
    rolling_resistance: float = 0.015
    """Rolling-resistance coefficient Crr on tarmac [-]."""
    idle_rpm: float = 1000.0
    """Engine idle speed [rev/min]."""
    launch_rpm: float = 4000.0
    """Engine speed held by the slipping clutch at full throttle from rest [rev/min]."""
    redline_rpm: float = 8500.0
    """Rev-limiter speed [rev/min]: no engine torque at or above it."""
    limiter_band_rpm: float = 150.0
    """The rev limiter fades the throttle out over this band below the redline [rev/min]."""
    torque_curve_rpm: tuple[float, ...] = (
        0.0, 1000.0, 2000.0, 3000.0, 4000.0, 5000.0, 6000.0, 7000.0, 8000.0, 9000.0,
    )  # fmt: skip
    """Engine speeds of the full-load torque table [rev/min], increasing."""
    torque_curve_nm: tuple[float, ...] = (
        140.0, 200.0, 260.0, 310.0, 345.0, 365.0, 370.0, 360.0, 328.0, 270.0,
    )  # fmt: skip
    """Full-load engine torque at each ``torque_curve_rpm`` [N m]."""
    engine_brake_nm: float = 60.0
    """Engine braking torque at closed throttle at the redline (0 at idle) [N m]."""
    gear_ratios: tuple[float, ...] = (3.0, 2.1, 1.6, 1.28, 1.05, 0.88)
    """Gearbox ratios of gears 1..6 [-]."""
    reverse_ratio: float = 3.2
    """Gearbox ratio of reverse (magnitude) [-]."""
    final_drive: float = 4.0
    """Final drive ratio [-]."""
    driveline_efficiency: float = 0.9
    """Fraction of engine torque reaching the rear wheels [-]."""
    engine_inertia_kgm2: float = 0.0
    """Rotating inertia on the engine side of the gearbox [kg m^2]: adds ``I (ratio / r)^2`` to
    the mass the forward force accelerates while a gear is engaged."""
    wheel_inertia_kgm2: float = 0.0
    """Rotating inertia of the four wheels and what turns with them [kg m^2]: adds ``I / r^2``
    to the mass the forward force accelerates."""
    shift_time_s: float = 0.1
    """Drive cut at each gear change."""
    rpm_follows_wheel_spin: bool = False
    """Engine speed (reported, and seen by the automatic gearbox) follows the driven wheels'
    estimated spin with a gear engaged, as TORCS's engine follows its rear wheels: wheel spin
    revs the engine and the gearbox upshifts. The torque stays that of the rolling speed."""
    shift_hold_s: float = 0.5
    """Automatic gearbox: least time between two shifts."""
    upshift_rpm: float = 8200.0
    """Automatic gearbox: upshift above this engine speed [rev/min]."""
    downshift_rpm: float = 5000.0
    """Automatic gearbox: downshift below this engine speed [rev/min]."""
    fuel_tank_l: float = 94.0
    """Fuel at start and after place_cars [l]."""
    fuel_l_per_kwh: float = 0.35
    """Fuel burnt per kWh of engine output [l/kWh]."""
    low_speed_floor_mps: float = 1.5
    """Floor on |wheel forward velocity| in the slip-angle denominator."""
    stop_speed_mps: float = 0.1
    """Brakes and rolling resistance ramp their direction factor linearly below this speed."""
    load_transfer_tau_s: float = 0.05
    """Time constant of the acceleration filter driving longitudinal load transfer."""
    gravity_mps2: float = 9.81
    """Gravitational acceleration."""

    def __post_init__(self) -> None:
        positive = (
            "mass_kg", "yaw_inertia_kgm2", "wheelbase_m", "tyre_radius_m", "tyre_mu",
            "tyre_b_front", "tyre_b_rear", "tyre_c", "idle_rpm", "limiter_band_rpm",
            "final_drive", "driveline_efficiency", "reverse_ratio", "low_speed_floor_mps",
            "stop_speed_mps", "load_transfer_tau_s", "gravity_mps2",
        )  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"CarParams.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.cg_to_front_m < self.wheelbase_m:
            raise ValueError("CarParams.cg_to_front_m must lie strictly inside the wheelbase")
        if not 1.0 < self.tyre_c < 2.0:
            raise ValueError(f"CarParams.tyre_c must be in (1, 2), got {self.tyre_c}")
        if not 0.0 <= self.tyre_e < 1.0:
            raise ValueError(f"CarParams.tyre_e must be in [0, 1), got {self.tyre_e}")
        nonnegative = (
            "tyre_skid_gain", "lift_area_front_m2", "lift_area_rear_m2", "engine_inertia_kgm2",
            "wheel_inertia_kgm2",
        )  # fmt: skip
        for name in nonnegative:
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"CarParams.{name} must be >= 0, got {getattr(self, name)}")
        lf_min, lf_max = self.tyre_load_factor_min, self.tyre_load_factor_max
        if not 0.0 < lf_min <= 1.0 <= lf_max:
            raise ValueError(
                "CarParams needs 0 < tyre_load_factor_min <= 1 <= tyre_load_factor_max"
            )
        if lf_max > lf_min and not (
            lf_min < 1.0 and self.tyre_ref_load_front_n > 0.0 and self.tyre_ref_load_rear_n > 0.0
        ):
            raise ValueError(
                "CarParams load sensitivity needs tyre_load_factor_min < 1 and positive "
                "tyre_ref_load_front_n and tyre_ref_load_rear_n"
            )
        if not 0.0 <= self.brake_front_bias <= 1.0:
            raise ValueError("CarParams.brake_front_bias must be in [0, 1]")
        if not self.idle_rpm < self.launch_rpm < self.redline_rpm:
            raise ValueError("CarParams needs idle_rpm < launch_rpm < redline_rpm")
        if not self.downshift_rpm < self.upshift_rpm <= self.redline_rpm:
            raise ValueError("CarParams needs downshift_rpm < upshift_rpm <= redline_rpm")
        if len(self.gear_ratios) != N_GEARS or min(self.gear_ratios) <= 0.0:
            raise ValueError(f"CarParams.gear_ratios needs {N_GEARS} positive ratios")
        n = len(self.torque_curve_rpm)
        if not 2 <= n <= MAX_TORQUE_POINTS or len(self.torque_curve_nm) != n:
            raise ValueError(
                f"CarParams torque curve needs 2..{MAX_TORQUE_POINTS} (rpm, N m) pairs"
            )
        if np.any(np.diff(np.asarray(self.torque_curve_rpm)) <= 0.0):
            raise ValueError("CarParams.torque_curve_rpm must be strictly increasing")

    @property
    def cg_to_rear_m(self) -> float:
        """Distance from the centre of gravity to the rear axle [m]."""
        return self.wheelbase_m - self.cg_to_front_m

    def to_array(self) -> np.ndarray:
        """The float64 parameter vector (N_PARAMS,) the kernels read, laid out by ``P_*``
        (:data:`PARAMS`)."""
        steps = np.diff(np.asarray(self.torque_curve_rpm, dtype=np.float64))
        even = np.allclose(steps, steps[0], rtol=1e-12, atol=0.0)
        tyre_p, tyre_q, tyre_r = tyre_curve_coefficients(self.tyre_c)
        lf_span = self.tyre_load_factor_max - self.tyre_load_factor_min
        lf_k = math.log((1.0 - self.tyre_load_factor_min) / lf_span) if lf_span > 0.0 else 0.0
        return PARAMS.pack(
            self,
            tyre_p=tyre_p,
            tyre_q=tyre_q,
            tyre_r=tyre_r,
            tq_inv_step=1.0 / steps[0] if even else 0.0,
            tq_n=len(self.torque_curve_rpm),
            lf_span=lf_span,
            lf_k_front=lf_k / self.tyre_ref_load_front_n if lf_span > 0.0 else 0.0,
            lf_k_rear=lf_k / self.tyre_ref_load_rear_n if lf_span > 0.0 else 0.0,
        )

    def load_factor(self, load_n: float, front: bool) -> float:
        """Friction multiplier [-] of an axle carrying ``load_n`` [N]: TORCS's load sensitivity
        ``min + (max - min) exp(ln((1 - min) / (max - min)) load / ref)`` (1 at the reference
        load; 1 everywhere without load sensitivity)."""
        lf_min, lf_max = self.tyre_load_factor_min, self.tyre_load_factor_max
        if lf_max <= lf_min:
            return lf_min
        ref = self.tyre_ref_load_front_n if front else self.tyre_ref_load_rear_n
        k = math.log((1.0 - lf_min) / (lf_max - lf_min))
        return lf_min + (lf_max - lf_min) * math.exp(k * load_n / ref)


# --- parameter vector layout (CarParams.to_array) ----------------------------------------
PARAMS = ParamLayout(
    CarParams,
    blocks={
        "gear_ratios": N_GEARS,
        "torque_curve_rpm": MAX_TORQUE_POINTS,
        "torque_curve_nm": MAX_TORQUE_POINTS,
    },
    derived=(
        "tyre_p",
        "tyre_q",
        "tyre_r",
        "tq_inv_step",
        "tq_n",
        "lf_span",
        "lf_k_front",
        "lf_k_rear",
    ),  # fmt: skip
)
"""Columns of the parameter vector: every field of :class:`CarParams` in field order (the gear
ratios and the torque curve in blocks of N_GEARS and MAX_TORQUE_POINTS), then the derived
values. The kernels read the columns by the names below."""
P_MASS = PARAMS["mass_kg"]
P_YAW_INERTIA = PARAMS["yaw_inertia_kgm2"]
P_WHEELBASE = PARAMS["wheelbase_m"]
P_CG_TO_FRONT = PARAMS["cg_to_front_m"]
P_CG_HEIGHT = PARAMS["cg_height_m"]
P_TRACK_WIDTH = PARAMS["track_width_m"]
P_TYRE_RADIUS = PARAMS["tyre_radius_m"]
P_MU = PARAMS["tyre_mu"]
P_B_FRONT = PARAMS["tyre_b_front"]
P_B_REAR = PARAMS["tyre_b_rear"]
P_C = PARAMS["tyre_c"]
P_TYRE_E = PARAMS["tyre_e"]
P_SKID_GAIN = PARAMS["tyre_skid_gain"]
P_LF_MIN = PARAMS["tyre_load_factor_min"]
P_LIFT_FRONT = PARAMS["lift_area_front_m2"]
P_LIFT_REAR = PARAMS["lift_area_rear_m2"]
P_ENGINE_INERTIA = PARAMS["engine_inertia_kgm2"]
P_WHEEL_INERTIA = PARAMS["wheel_inertia_kgm2"]
P_STEER_LOCK = PARAMS["steer_lock_rad"]
P_BRAKE_FORCE = PARAMS["brake_force_max_n"]
P_BRAKE_BIAS = PARAMS["brake_front_bias"]
P_DRAG_AREA = PARAMS["drag_area_m2"]
P_AIR_DENSITY = PARAMS["air_density_kgm3"]
P_CRR = PARAMS["rolling_resistance"]
P_IDLE_RPM = PARAMS["idle_rpm"]
P_LAUNCH_RPM = PARAMS["launch_rpm"]
P_REDLINE_RPM = PARAMS["redline_rpm"]
P_LIMITER_BAND = PARAMS["limiter_band_rpm"]
P_ENGINE_BRAKE = PARAMS["engine_brake_nm"]
P_FINAL_DRIVE = PARAMS["final_drive"]
P_EFFICIENCY = PARAMS["driveline_efficiency"]
P_REVERSE_RATIO = PARAMS["reverse_ratio"]
P_SHIFT_TIME = PARAMS["shift_time_s"]
P_RPM_SPIN = PARAMS["rpm_follows_wheel_spin"]
P_SHIFT_HOLD = PARAMS["shift_hold_s"]
P_UPSHIFT_RPM = PARAMS["upshift_rpm"]
P_DOWNSHIFT_RPM = PARAMS["downshift_rpm"]
P_FUEL_TANK = PARAMS["fuel_tank_l"]
P_FUEL_PER_KWH = PARAMS["fuel_l_per_kwh"]
P_LOW_SPEED = PARAMS["low_speed_floor_mps"]
P_STOP_SPEED = PARAMS["stop_speed_mps"]
P_LOAD_TAU = PARAMS["load_transfer_tau_s"]
P_GRAVITY = PARAMS["gravity_mps2"]
P_GEAR_RATIOS = PARAMS["gear_ratios"]
"""First of N_GEARS columns: forward gear ratios 1..6."""
P_TQ_RPM = PARAMS["torque_curve_rpm"]
"""First of MAX_TORQUE_POINTS columns: torque-curve engine speeds [rev/min]."""
P_TQ_NM = PARAMS["torque_curve_nm"]
"""First of MAX_TORQUE_POINTS columns: torque-curve full-load torques [N m]."""
P_TYRE_P = PARAMS["tyre_p"]
"""Derived rational tyre-curve coefficient p (see :func:`tyre_curve_coefficients`)."""
P_TYRE_Q = PARAMS["tyre_q"]
"""Derived rational tyre-curve coefficient q."""
P_TYRE_R = PARAMS["tyre_r"]
"""Derived rational tyre-curve coefficient r."""
P_TQ_INV_STEP = PARAMS["tq_inv_step"]
"""1 / spacing [min/rev] of the torque table when its speeds are evenly spaced, else 0."""
P_TQ_N = PARAMS["tq_n"]
"""Number of torque-curve points used."""
P_LF_SPAN = PARAMS["lf_span"]
"""Load sensitivity: ``tyre_load_factor_max - tyre_load_factor_min`` (0: none)."""
P_LF_K_FRONT = PARAMS["lf_k_front"]
"""Load sensitivity: ``ln((1 - min) / (max - min)) / tyre_ref_load_front_n`` [1/N]."""
P_LF_K_REAR = PARAMS["lf_k_rear"]
"""Load sensitivity: the same for the rear axle [1/N]."""
N_PARAMS = PARAMS.size


# --- scalar kernels -----------------------------------------------------------------------


def tyre_curve_coefficients(c_shape: float) -> tuple[float, float, float]:
    """Coefficients (p, q, r) of the rational tyre curve for Pacejka shape factor ``c_shape``.

    The normalised lateral force at ``z = B tan(alpha)`` is
    ``f(z) = C z (1 + q|z|) / (1 + p|z| + r z^2)``: like ``sin(C atan z)`` it has slope ``C`` at 0,
    its peak 1 at ``z = tan(pi / (2 C))`` and the sliding limit ``sin(C pi / 2)`` (for C = 1.45 it
    stays within 0.015 of it everywhere), at the cost of one division instead of two
    transcendental functions.
    """
    if not 1.0 < c_shape < 2.0:
        raise ValueError(f"tyre shape factor C must be in (1, 2), got {c_shape}")
    k_slide = math.sin(0.5 * math.pi * c_shape)
    z_peak = math.tan(0.5 * math.pi / c_shape)
    q = 1.0 / (z_peak * z_peak * c_shape * (1.0 / k_slide - 1.0))
    r = c_shape * q / k_slide
    p = c_shape - 2.0 * math.sqrt(r - c_shape * q)
    return p, q, r


@numba.njit(cache=True)
def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


@numba.njit(cache=True)
def _full_load_torque_nm(rpm: float, p: np.ndarray) -> float:
    """Full-load engine torque [N m] at ``rpm`` [rev/min] from the table (clamped at its ends)."""
    n = int(p[P_TQ_N])
    if rpm <= p[P_TQ_RPM]:
        return p[P_TQ_NM]
    inv_step = p[P_TQ_INV_STEP]
    if inv_step > 0.0:
        u = (rpm - p[P_TQ_RPM]) * inv_step
        k = int(u)
        if k >= n - 1:
            return p[P_TQ_NM + n - 1]
        t0 = p[P_TQ_NM + k]
        return t0 + (u - k) * (p[P_TQ_NM + k + 1] - t0)
    for k in range(1, n):
        r1 = p[P_TQ_RPM + k]
        if rpm <= r1:
            r0 = p[P_TQ_RPM + k - 1]
            t0 = p[P_TQ_NM + k - 1]
            return t0 + (rpm - r0) / (r1 - r0) * (p[P_TQ_NM + k] - t0)
    return p[P_TQ_NM + n - 1]


@numba.njit(cache=True)
def _total_ratio(g: int, p: np.ndarray) -> float:
    """Signed engine-to-wheel ratio of gear ``g`` (negative in reverse, 0 in neutral)."""
    if g > 0:
        return p[P_GEAR_RATIOS + min(g, N_GEARS) - 1] * p[P_FINAL_DRIVE]
    if g < 0:
        return -p[P_REVERSE_RATIO] * p[P_FINAL_DRIVE]
    return 0.0


@numba.njit(cache=True)
def _engine(rpm_wheels: float, throttle: float, p: np.ndarray) -> tuple[float, float, float]:
    """Engine torque at the clutch [N m] (engine braking included), engine speed [rev/min] and
    engine output power [W], for the clutch side turning at ``rpm_wheels`` [rev/min] (positive
    in the gear's driving direction) and ``throttle`` in [0, 1], clutch engaged."""
    idle = p[P_IDLE_RPM]
    redline = p[P_REDLINE_RPM]
    rpm_launch = idle + throttle * (p[P_LAUNCH_RPM] - idle)
    slipping = rpm_wheels < rpm_launch
    rpm_e = rpm_launch if slipping else rpm_wheels
    a = throttle * _clip((redline - rpm_e) * (1.0 / p[P_LIMITER_BAND]), 0.0, 1.0)
    torque = a * _full_load_torque_nm(rpm_e, p)
    power = torque * rpm_e * (1.0 / RAD_PER_S_TO_RPM)
    if not slipping:
        closed = _clip((rpm_e - idle) * (1.0 / (redline - idle)), 0.0, 1.0)
        torque -= (1.0 - a) * p[P_ENGINE_BRAKE] * closed
    return torque, rpm_e, power


@numba.njit(cache=True)
def _drivetrain(
    vx: float, g: int, throttle: float, conn: float, p: np.ndarray
) -> tuple[float, float, float]:
    """Rear-axle drive force [N, + forward], engine speed [rev/min] and engine power [W].

    ``vx`` [m/s] is the rear axle's forward velocity, ``throttle`` in [0, 1], ``conn`` in [0, 1]
    the clutch engagement (0 in a shift or with the clutch pedal down). The step kernel inlines
    the same computation with the per-gear factors hoisted out of its sub-step loop.
    """
    idle = p[P_IDLE_RPM]
    rpm_free = idle + throttle * (p[P_REDLINE_RPM] - idle)
    ratio = _total_ratio(g, p)
    if ratio == 0.0 or conn <= 0.0:
        return 0.0, rpm_free, 0.0
    radius = p[P_TYRE_RADIUS]
    torque, rpm_e, power = _engine(vx * ratio / radius * RAD_PER_S_TO_RPM, throttle, p)
    force = conn * torque * ratio * p[P_EFFICIENCY] / radius
    rpm_out = _clip(conn * rpm_e + (1.0 - conn) * rpm_free, idle, p[P_REDLINE_RPM])
    return force, rpm_out, conn * power


@numba.njit(cache=True)
def _wheel_speed(u: float, fx_demand: float, fx: float, dmax: float) -> float:
    """Estimated wheel circumferential speed [m/s] of a wheel rolling at ``u`` [m/s] whose
    longitudinal demand ``fx_demand`` [N] was met by ``fx`` [N] with grip limit ``dmax`` [N]."""
    if fx_demand == 0.0:
        return u
    if dmax > 0.0:
        kappa = (_SPIN_SLIP_AT_LIMIT * abs(fx) + _SPIN_GAIN * (abs(fx_demand) - abs(fx))) / dmax
        kappa = min(kappa, _SPIN_MAX)
    else:
        kappa = _SPIN_MAX
    if fx_demand * u >= 0.0:
        slip = kappa * max(abs(u), _SPIN_REF_SPEED)
        return u + slip if fx_demand > 0.0 else u - slip
    return u * (1.0 - min(kappa, 1.0))


@numba.njit(cache=True)
def _step_car(
    i: int,
    state: np.ndarray,
    gear: np.ndarray,
    actions: np.ndarray,
    grip_arr: np.ndarray,
    extra_arr: np.ndarray,
    grade_arr: np.ndarray,
    auto_arr: np.ndarray,
    p: np.ndarray,
    dt: float,
    substeps: int,
) -> None:
    """One control step of car ``i`` (see :func:`step_cars`)."""
    m = p[P_MASS]
    inv_m = 1.0 / m
    inv_iz = 1.0 / p[P_YAW_INERTIA]
    wb = p[P_WHEELBASE]
    lf = p[P_CG_TO_FRONT]
    lr = wb - lf
    gravity = p[P_GRAVITY]
    mg = m * gravity
    fz_front_static = mg * lr / wb
    transfer_k = m * p[P_CG_HEIGHT] / wb
    mu = p[P_MU]
    b_f = p[P_B_FRONT]
    b_r = p[P_B_REAR]
    c_shape = p[P_C]
    cp = p[P_TYRE_P]
    cq = p[P_TYRE_Q]
    cr = p[P_TYRE_R]
    k_drag = 0.5 * p[P_AIR_DENSITY] * p[P_DRAG_AREA]
    k_lift_f = 0.5 * p[P_AIR_DENSITY] * p[P_LIFT_FRONT]
    k_lift_r = 0.5 * p[P_AIR_DENSITY] * p[P_LIFT_REAR]
    e_curv = p[P_TYRE_E]
    skid = p[P_SKID_GAIN]
    lf_min = p[P_LF_MIN]
    lf_span = p[P_LF_SPAN]
    lf_kf = p[P_LF_K_FRONT]
    lf_kr = p[P_LF_K_REAR]
    radius = p[P_TYRE_RADIUS]

    steer_cmd = _clip(actions[i, A_STEER], -1.0, 1.0)
    accel = _clip(actions[i, A_ACCEL], 0.0, 1.0)
    brake = _clip(actions[i, A_BRAKE], 0.0, 1.0)
    clutch = _clip(actions[i, A_CLUTCH], 0.0, 1.0)
    grip = _clip(grip_arr[i], 0.0, 2.0)
    extra = _clip(extra_arr[i], 0.0, 5.0)
    grade = _clip(grade_arr[i], -0.9, 0.9)
    slope_n = mg * grade / math.sqrt(1.0 + grade * grade)

    vx = state[i, VX]
    vy = state[i, VY]
    r = state[i, YAW_RATE]
    fuel = state[i, FUEL]
    timer = state[i, GEAR_TIMER]
    ax_lt = state[i, AX_LOAD]

    # Gearbox, once per control step.
    g = int(gear[i])
    if auto_arr[i]:
        if g < 1:
            g = 1
            timer = 0.0
        elif timer >= p[P_SHIFT_HOLD]:
            rpm_fwd = max(vx, 0.0) * _total_ratio(g, p) / radius * RAD_PER_S_TO_RPM
            if p[P_RPM_SPIN] != 0.0:
                rpm_fwd = max(rpm_fwd, state[i, RPM])
            if g < N_GEARS and rpm_fwd > p[P_UPSHIFT_RPM]:
                g += 1
                timer = 0.0
            elif g > 1 and rpm_fwd < p[P_DOWNSHIFT_RPM]:
                g -= 1
                timer = 0.0
    else:
        req = int(math.floor(_clip(actions[i, A_GEAR], -1.0, float(N_GEARS)) + 0.5))
        if req != g:
            g = req
            timer = 0.0
    conn = 0.0 if timer < p[P_SHIFT_TIME] - 1e-9 else 1.0 - clutch
    throttle = accel if fuel > 0.0 else 0.0
    ratio = _total_ratio(g, p)
    engaged = ratio != 0.0 and conn > 0.0
    k_rpm = ratio / radius * RAD_PER_S_TO_RPM
    k_force = conn * ratio * p[P_EFFICIENCY] / radius
    # Forward inertia: the body plus the wheels' and (gear engaged) the engine's rotating inertia.
    i_rot = p[P_WHEEL_INERTIA] + (p[P_ENGINE_INERTIA] * ratio * ratio if engaged else 0.0)
    inv_mx = 1.0 / (m + i_rot / (radius * radius))
    idle = p[P_IDLE_RPM]
    redline = p[P_REDLINE_RPM]
    rpm_free = idle + throttle * (redline - idle)

    delta = steer_cmd * p[P_STEER_LOCK]
    cd = math.cos(delta)
    sd = math.sin(delta)
    brake_n = brake * p[P_BRAKE_FORCE]
    brake_f = brake_n * p[P_BRAKE_BIAS]
    brake_r = brake_n - brake_f
    crr = p[P_CRR] + extra
    rolling_n = crr * mg
    yaw = state[i, YAW]
    cpsi = math.cos(yaw)
    spsi = math.sin(yaw)
    x = state[i, X]
    y = state[i, Y]
    h = dt / substeps
    # Explicit-integration safety: the slip-angle floor keeps h * (tyre damping rate) <= 1.5 and
    # the stop ramp keeps h * (brake + rolling decay rate) <= 0.8, whatever the sub-step; the
    # defaults (1.5 m/s, 0.1 m/s at 2 ms) already satisfy both, so they apply unchanged.
    grip_mu = grip * mu
    c_total = max(b_f, b_r) * c_shape * grip_mu * mg
    l_max = max(lf, lr)
    v_floor = max(p[P_LOW_SPEED], h * c_total * (inv_m + l_max * l_max * inv_iz) / 1.5)
    v_stop = max(p[P_STOP_SPEED], h * gravity * (grip_mu + p[P_CRR] + extra) / 0.8)
    inv_v_stop = 1.0 / v_stop
    lt_gain = min(h / p[P_LOAD_TAU], 1.0)
    fuel_k = p[P_FUEL_PER_KWH] / 3.6e6

    sum_ax = 0.0
    sum_ay = 0.0
    rpm = state[i, RPM]
    fxf_d = 0.0
    fxf = 0.0
    fxr_d = 0.0
    fxr = 0.0
    d_f = 0.0
    d_r = 0.0
    for _ in range(substeps):
        # Axle loads: static, longitudinal load transfer, downforce (forward motion only).
        fz_f = _clip(fz_front_static - transfer_k * ax_lt, 0.05 * mg, 0.95 * mg)
        vx2 = vx * vx if vx > 0.0 else 0.0
        df_f = k_lift_f * vx2
        df_r = k_lift_r * vx2
        fz_r = mg - fz_f + df_r
        fz_f += df_f
        d_f = grip_mu * fz_f
        d_r = grip_mu * fz_r
        if lf_span > 0.0:
            d_f *= lf_min + lf_span * math.exp(lf_kf * fz_f)
            d_r *= lf_min + lf_span * math.exp(lf_kr * fz_r)
        # Wheel-frame velocities and lateral forces.
        vy_f = vy + lf * r
        u_f = vx * cd + vy_f * sd
        w_f = vy_f * cd - vx * sd
        w_r = vy - lr * r
        # Slip tangents -w / max(|u|, floor) and the rational tyre curve C z (1 + q|z|) /
        # (1 + p|z| + r z^2) of both axles, sharing one division each.
        m_f = max(abs(u_f), v_floor)
        m_r = max(abs(vx), v_floor)
        inv = 1.0 / (m_f * m_r)
        z_f = -b_f * w_f * m_r * inv
        z_r = -b_r * w_r * m_f * inv
        if e_curv > 0.0:
            z_f = z_f * (1.0 - e_curv) + e_curv * math.atan(z_f)
            z_r = z_r * (1.0 - e_curv) + e_curv * math.atan(z_r)
        a_f = abs(z_f)
        a_r = abs(z_r)
        den_f = 1.0 + cp * a_f + cr * z_f * z_f
        den_r = 1.0 + cp * a_r + cr * z_r * z_r
        inv = 1.0 / (den_f * den_r)
        fyf = d_f * c_shape * z_f * (1.0 + cq * a_f) * den_r * inv
        fyr = d_r * c_shape * z_r * (1.0 + cq * a_r) * den_f * inv
        # Longitudinal demands: drive / engine braking (rear) and brakes (both axles).
        if engaged:
            torque, rpm_e, power = _engine(vx * k_rpm, throttle, p)
            f_drive = k_force * torque
            rpm = _clip(conn * rpm_e + (1.0 - conn) * rpm_free, idle, redline)
            power *= conn
        else:
            f_drive = 0.0
            rpm = rpm_free
            power = 0.0
        fxf_d = -brake_f * _clip(u_f * inv_v_stop, -1.0, 1.0)
        fxr_d = f_drive - brake_r * _clip(vx * inv_v_stop, -1.0, 1.0)
        if skid > 0.0:
            # TORCS's skid factor: force and friction circle grow with the slip (the sine of
            # the slip angle; a longitudinal demand beyond grip locks or spins the axle: 1).
            t2 = w_f * w_f / (m_f * m_f)
            s2 = t2 / (1.0 + t2) + (1.0 if abs(fxf_d) > d_f else 0.0)
            gain = 1.0 + skid * min(math.sqrt(s2), 1.5)
            d_f *= gain
            fyf *= gain
            t2 = w_r * w_r / (m_r * m_r)
            s2 = t2 / (1.0 + t2) + (1.0 if abs(fxr_d) > d_r else 0.0)
            gain = 1.0 + skid * min(math.sqrt(s2), 1.5)
            d_r *= gain
            fyr *= gain
        # Friction circles. A braking demand (opposing the wheel's motion) and the lateral force
        # are scaled down together along their direction; a drive demand is served first and
        # the lateral force gets what is left, so a drive demand beyond grip (wheel spin) leaves
        # the rear axle no lateral grip.
        fxf = fxf_d
        n2 = fxf_d * fxf_d + fyf * fyf
        if n2 > d_f * d_f:
            k = d_f / math.sqrt(n2)
            fxf *= k
            fyf *= k
        fxr = fxr_d
        n2 = fxr_d * fxr_d + fyr * fyr
        d2 = d_r * d_r
        if n2 > d2:
            if fxr_d * vx < 0.0:
                k = d_r / math.sqrt(n2)
                fxr *= k
                fyr *= k
            elif fxr_d * fxr_d >= d2:
                fxr = d_r if fxr_d > 0.0 else -d_r
                fyr = 0.0
            else:
                cap = math.sqrt(d2 - fxr_d * fxr_d)
                fyr = cap if fyr > 0.0 else -cap
        # Body forces and yaw moment.
        speed = math.sqrt(vx * vx + vy * vy)
        fyf_body = fxf * sd + fyf * cd
        fx = (
            fxf * cd
            - fyf * sd
            + fxr
            - k_drag * speed * vx
            - (rolling_n + crr * (df_f + df_r)) * _clip(vx * inv_v_stop, -1.0, 1.0)
            - slope_n
        )
        fy = fyf_body + fyr - k_drag * speed * vy
        ax = fx * inv_mx
        ay = fy * inv_m
        # Semi-implicit Euler: velocities, frame rotation (Cayley), then pose.
        r_new = r + h * (lf * fyf_body - lr * fyr) * inv_iz
        vx += h * ax
        vy += h * ay
        r_mid = 0.5 * (r + r_new)
        t = 0.5 * h * r_mid
        inv = 1.0 / (1.0 + t * t)
        c = (1.0 - t * t) * inv
        s = 2.0 * t * inv
        vx, vy = vx * c + vy * s, vy * c - vx * s
        cpsi, spsi = cpsi * c - spsi * s, spsi * c + cpsi * s
        r = r_new
        yaw += h * r_mid
        x += h * (vx * cpsi - vy * spsi)
        y += h * (vx * spsi + vy * cpsi)
        ax_lt += (ax - ax_lt) * lt_gain
        sum_ax += ax
        sum_ay += ay
        if power > 0.0 and fuel > 0.0:
            fuel = max(fuel - fuel_k * power * h, 0.0)
            if fuel == 0.0:
                throttle = 0.0
                rpm_free = idle

    state[i, X] = x
    state[i, Y] = y
    if yaw >= math.pi or yaw < -math.pi:
        yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
    state[i, YAW] = yaw
    state[i, VX] = vx
    state[i, VY] = vy
    state[i, YAW_RATE] = r
    state[i, RPM] = rpm
    half = 0.5 * p[P_TRACK_WIDTH]
    inv_rad = 1.0 / radius
    u_f = vx * cd + (vy + lf * r) * sd
    state[i, SPIN_FL] = _wheel_speed(u_f - r * half, fxf_d, fxf, d_f) * inv_rad
    state[i, SPIN_FR] = _wheel_speed(u_f + r * half, fxf_d, fxf, d_f) * inv_rad
    state[i, SPIN_RL] = _wheel_speed(vx - r * half, fxr_d, fxr, d_r) * inv_rad
    state[i, SPIN_RR] = _wheel_speed(vx + r * half, fxr_d, fxr, d_r) * inv_rad
    if p[P_RPM_SPIN] != 0.0 and engaged:
        rpm_spin = 0.5 * (state[i, SPIN_RL] + state[i, SPIN_RR]) * radius * k_rpm
        rpm = max(rpm, _clip(conn * rpm_spin + (1.0 - conn) * rpm_free, idle, redline))
        state[i, RPM] = rpm
    state[i, FUEL] = fuel
    state[i, STEER] = delta
    state[i, ACCEL_X] = sum_ax / substeps
    state[i, ACCEL_Y] = sum_ay / substeps
    state[i, GEAR_TIMER] = min(timer + dt, 1.0e6)
    state[i, AX_LOAD] = ax_lt
    gear[i] = g


def _step_cars_impl(
    state: np.ndarray,
    gear: np.ndarray,
    actions: np.ndarray,
    grip: np.ndarray,
    extra_rolling: np.ndarray,
    grade: np.ndarray,
    auto_gear: np.ndarray,
    params_arr: np.ndarray,
    dt: float,
    substeps: int,
) -> None:
    for i in numba.prange(state.shape[0]):
        _step_car(
            i, state, gear, actions, grip, extra_rolling, grade, auto_gear, params_arr, dt, substeps
        )


step_cars_serial, step_cars_parallel = serial_and_parallel(_step_cars_impl)
"""Numba kernels (serial, parallel) of :func:`step_cars`, same arguments, same results."""


def step_cars(
    state: np.ndarray,
    gear: np.ndarray,
    actions: np.ndarray,
    grip: np.ndarray,
    extra_rolling: np.ndarray,
    grade: np.ndarray,
    auto_gear: np.ndarray,
    params_arr: np.ndarray,
    dt: float,
    substeps: int,
) -> None:
    """Advance every car by one control step of ``dt`` [s] in ``substeps`` sub-steps, in place.

    ``state`` float64 (N, N_STATE) and ``gear`` int64 (N,) are updated; ``actions`` float64
    (N, N_ACTION); ``grip`` float64 (N,) tyre grip multiplier [-] (1 on tarmac); ``extra_rolling``
    float64 (N,) extra rolling-resistance coefficient [-] (0 on tarmac); ``grade`` float64 (N,)
    the road's rise per metre under each car [-] (0 flat); ``auto_gear`` bool or
    uint8 (N,) (automatic gearbox where nonzero); ``params_arr`` from :meth:`CarParams.to_array`.
    Runs :data:`step_cars_parallel` from :data:`PARALLEL_MIN_CARS` cars on, else the serial one.
    """
    if substeps < 1 or not dt > 0.0:
        raise ValueError(f"step_cars needs dt > 0 and substeps >= 1, got {dt}, {substeps}")
    kernel = step_cars_parallel if state.shape[0] >= PARALLEL_MIN_CARS else step_cars_serial
    kernel(
        state, gear, actions, grip, extra_rolling, grade, auto_gear, params_arr, dt, int(substeps)
    )


# --- construction -------------------------------------------------------------------------


def make_state(num_cars: int, params: CarParams) -> tuple[np.ndarray, np.ndarray]:
    """(state, gear) of ``num_cars`` cars at rest at the origin facing +x, full tank, gear 1."""
    state = np.zeros((num_cars, N_STATE), dtype=np.float64)
    state[:, RPM] = params.idle_rpm
    state[:, FUEL] = params.fuel_tank_l
    state[:, GEAR_TIMER] = params.shift_hold_s
    gear = np.ones(num_cars, dtype=np.int64)
    return state, gear


def gear_for_speed(speed_mps: np.ndarray, params: CarParams) -> np.ndarray:
    """Gear the automatic gearbox would hold at ``speed_mps`` [m/s] when accelerating: the lowest
    gear below the upshift speed (6 above it), -1 for negative speeds."""
    speed = np.asarray(speed_mps, dtype=np.float64)
    wheel_rpm = speed / params.tyre_radius_m * RAD_PER_S_TO_RPM * params.final_drive
    gear = np.full(speed.shape, N_GEARS, dtype=np.int64)
    for g in range(N_GEARS, 0, -1):
        gear[wheel_rpm * params.gear_ratios[g - 1] <= params.upshift_rpm] = g
    gear[speed < 0.0] = -1
    return gear


def place_cars(
    state: np.ndarray,
    gear: np.ndarray,
    idx: np.ndarray,
    x: np.ndarray | float,
    y: np.ndarray | float,
    yaw: np.ndarray | float,
    speed_mps: np.ndarray | float,
    params: CarParams | None = None,
) -> None:
    """Reset cars ``idx`` in place: pose ``x, y`` [m], ``yaw`` [rad], moving straight ahead at
    ``speed_mps`` [m/s] (negative: backward) with zero yaw rate and no slip, tank full, drive
    engaged, in the gear :func:`gear_for_speed` picks. ``params`` defaults to ``CarParams()``."""
    params = CarParams() if params is None else params
    idx = np.asarray(idx, dtype=np.int64)
    speed = np.broadcast_to(np.asarray(speed_mps, dtype=np.float64), idx.shape)
    yaw = np.broadcast_to(np.asarray(yaw, dtype=np.float64), idx.shape)
    g = gear_for_speed(speed, params)
    rows = np.zeros((idx.shape[0], N_STATE), dtype=np.float64)
    rows[:, X] = x
    rows[:, Y] = y
    rows[:, YAW] = (yaw + np.pi) % (2.0 * np.pi) - np.pi
    rows[:, VX] = speed
    spin = speed / params.tyre_radius_m
    rows[:, SPIN_FL] = spin
    rows[:, SPIN_FR] = spin
    rows[:, SPIN_RL] = spin
    rows[:, SPIN_RR] = spin
    ratio = np.where(
        g > 0,
        np.asarray(params.gear_ratios)[np.clip(g, 1, N_GEARS) - 1],
        params.reverse_ratio,
    )
    wheel_rpm = np.abs(speed) / params.tyre_radius_m * RAD_PER_S_TO_RPM
    rows[:, RPM] = np.clip(
        wheel_rpm * ratio * params.final_drive, params.idle_rpm, params.redline_rpm
    )
    rows[:, FUEL] = params.fuel_tank_l
    rows[:, GEAR_TIMER] = params.shift_hold_s
    state[idx] = rows
    gear[idx] = g


# --- closed forms -------------------------------------------------------------------------


def downforce_n(params: CarParams, speed_mps: float) -> tuple[float, float]:
    """Downforce [N] on the (front, rear) axle at forward speed ``speed_mps`` [m/s]:
    ``0.5 rho ClA v^2`` per axle (0 when moving backward)."""
    q = 0.5 * params.air_density_kgm3 * max(speed_mps, 0.0) ** 2
    return q * params.lift_area_front_m2, q * params.lift_area_rear_m2


def _resistance_n(params: CarParams, speed_mps: float, extra_rolling: float = 0.0) -> float:
    """Drag plus rolling resistance [N] at ``speed_mps`` [m/s] straight ahead on the flat (the
    rolling resistance on the weight plus the downforce)."""
    drag = 0.5 * params.air_density_kgm3 * params.drag_area_m2 * speed_mps * speed_mps
    load = params.mass_kg * params.gravity_mps2 + sum(downforce_n(params, speed_mps))
    return drag + (params.rolling_resistance + extra_rolling) * load


def closed_form_top_speed_mps(params: CarParams) -> float:
    """Top speed [m/s] on the flat at full throttle: in each forward gear, the first speed where
    the drive force (torque curve, rev limiter, ratios, efficiency) falls to drag plus rolling
    resistance (on the weight plus the downforce); the best gear's. Solved by a scan and
    bisection on the same drivetrain model."""
    p = params.to_array()
    best = 0.0
    for g in range(1, N_GEARS + 1):
        ratio = params.gear_ratios[g - 1] * params.final_drive
        v_hi = (params.redline_rpm + 1.0) / RAD_PER_S_TO_RPM * params.tyre_radius_m / ratio

        def excess(v: float, g: int = g) -> float:
            return _drivetrain(v, g, 1.0, 1.0, p)[0] - _resistance_n(params, v)

        n_scan = 400
        lo = 0.0
        hi = v_hi
        for k in range(1, n_scan + 1):
            v = v_hi * k / n_scan
            if excess(v) <= 0.0:
                hi = v
                break
            lo = v
        if lo == 0.0:
            continue
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if excess(mid) > 0.0:
                lo = mid
            else:
                hi = mid
        best = max(best, 0.5 * (lo + hi))
    return best


def max_lateral_accel_mps2(params: CarParams, grip: float = 1.0, speed_mps: float = 0.0) -> float:
    """Largest steady lateral acceleration [m/s^2] at forward speed ``speed_mps`` [m/s].

    In a steady turn the axles carry ``m a lr / L`` (front) and ``m a lf / L`` (rear); each
    axle's limit is ``grip mu Fz`` times its load factor (:meth:`CarParams.load_factor`), with
    ``Fz`` the static load plus the axle's downforce. The first axle to saturate sets
    ``a = min(D_f L / lr, D_r L / lf) / m``: ``grip * mu * g`` without downforce and load
    sensitivity. The tyre curve's peak is the limit (the skid gain, which grows the force
    beyond it in a slide, is left out); drag and the drive force that balances it are
    neglected."""
    m, g, wb = params.mass_kg, params.gravity_mps2, params.wheelbase_m
    lf, lr = params.cg_to_front_m, params.cg_to_rear_m
    down_f, down_r = downforce_n(params, speed_mps)
    if down_f == 0.0 and down_r == 0.0 and params.tyre_load_factor_max <= 1.0:
        return grip * params.tyre_mu * g  # the same, exactly
    fz_f = m * g * lr / wb + down_f
    fz_r = m * g * lf / wb + down_r
    d_f = grip * params.tyre_mu * fz_f * params.load_factor(fz_f, front=True)
    d_r = grip * params.tyre_mu * fz_r * params.load_factor(fz_r, front=False)
    return min(d_f * wb / lr, d_r * wb / lf) / m


def closed_form_braking_distance_m(
    params: CarParams, speed_mps: float, grip: float = 1.0, extra_rolling: float = 0.0
) -> float:
    """Distance [m] to stop from ``speed_mps`` [m/s] with full brake on the flat, both axles at
    the grip limit: ``v dv/dx = -(a0 + k v^2)`` with ``a0 = (grip mu + Crr + extra) g`` and
    ``k = (rho CdA + (grip mu + Crr + extra) rho ClA) / (2 m)`` (``ClA`` of both axles: the
    downforce loads the tyres) gives ``ln(1 + k v0^2 / a0) / (2 k)``. Without load sensitivity,
    skid gain and rotating inertia (they break the closed form)."""
    mu_total = grip * params.tyre_mu + params.rolling_resistance + extra_rolling
    a0 = mu_total * params.gravity_mps2
    lift = params.lift_area_front_m2 + params.lift_area_rear_m2
    k = 0.5 * params.air_density_kgm3 * (params.drag_area_m2 + mu_total * lift) / params.mass_kg
    if k == 0.0:
        return speed_mps * speed_mps / (2.0 * a0)
    return math.log1p(k * speed_mps * speed_mps / a0) / (2.0 * k)
