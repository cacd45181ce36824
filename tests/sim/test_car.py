"""Vehicle dynamics of kerb.sim.car against closed forms: top speed, braking distance, steady
cornering (linear bicycle model and the friction limit), gearbox, fuel and a stability sweep;
the TORCS-like parts (downforce, tyre curvature E, skid gain, load sensitivity, rotating
inertia, wheel-spin rpm), each off in the default car."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kerb.sim import car

P = car.CarParams()
PA = P.to_array()
DT = 0.02
SUB = 10
G = P.gravity_mps2
L = P.wheelbase_m


class Sim:
    """A batch of cars with its actions, surface inputs and gearbox modes."""

    def __init__(
        self, n: int, params: car.CarParams = P, auto: bool = True, grip: float = 1.0
    ) -> None:
        self.params = params
        self.pa = params.to_array()
        self.state, self.gear = car.make_state(n, params)
        self.actions = np.zeros((n, car.N_ACTION))
        self.grip = np.full(n, grip)
        self.extra = np.zeros(n)
        self.grade = np.zeros(n)
        self.auto = np.full(n, auto, dtype=np.bool_)

    def place(self, speed: np.ndarray | float, x=0.0, y=0.0, yaw=0.0) -> None:
        n = self.state.shape[0]
        car.place_cars(self.state, self.gear, np.arange(n), x, y, yaw, speed, params=self.params)

    def step(self, kernel=car.step_cars_serial, substeps: int = SUB) -> None:
        kernel(
            self.state, self.gear, self.actions, self.grip, self.extra, self.grade, self.auto,
            self.pa, DT, substeps,
        )  # fmt: skip

    @property
    def speed(self) -> np.ndarray:
        return np.hypot(self.state[:, car.VX], self.state[:, car.VY])


def resistance_n(v: float) -> float:
    """Drag plus rolling resistance [N] on tarmac at speed ``v`` [m/s]."""
    return 0.5 * P.air_density_kgm3 * P.drag_area_m2 * v * v + P.rolling_resistance * P.mass_kg * G


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def understeer_gradient(params: car.CarParams) -> float:
    """Linear bicycle model K [rad / (m/s^2)]: delta = L/R + K a_y, axle cornering stiffness
    C_alpha = B C mu Fz (slope of the tyre curve at zero slip)."""
    lf, lr = params.cg_to_front_m, params.cg_to_rear_m
    m = params.mass_kg
    fz_f = m * G * lr / L
    fz_r = m * G * lf / L
    c_f = params.tyre_b_front * params.tyre_c * params.tyre_mu * fz_f
    c_r = params.tyre_b_rear * params.tyre_c * params.tyre_mu * fz_r
    return m / L * (lr / c_f - lf / c_r)


def circle_control(sim: Sim, radius: float, v_target: np.ndarray) -> None:
    """Track the counter-clockwise circle of ``radius`` about the origin at ``v_target``:
    feed-forward steer from the linear bicycle model plus radial and heading feedback, and a
    P-loop on the throttle / brake."""
    s = sim.state
    x, y, yaw = s[:, car.X], s[:, car.Y], s[:, car.YAW]
    e_out = np.hypot(x, y) - radius
    e_psi = wrap(yaw - np.arctan2(y, x) - np.pi / 2.0)
    delta = L / radius + understeer_gradient(sim.params) * v_target**2 / radius
    delta = delta + 0.03 * e_out - 0.6 * e_psi
    sim.actions[:, car.A_STEER] = np.clip(delta / sim.params.steer_lock_rad, -1.0, 1.0)
    speed_loop(sim, v_target)


def speed_loop(sim: Sim, v_target: np.ndarray | float) -> None:
    """Throttle / brake P-loop on the forward speed."""
    err = v_target - sim.state[:, car.VX]
    sim.actions[:, car.A_ACCEL] = np.clip(0.1 + 1.0 * err, 0.0, 1.0)
    sim.actions[:, car.A_BRAKE] = np.clip(-0.3 * (err + 0.5), 0.0, 1.0)


def fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares circle (cx, cy, radius) through points (algebraic fit)."""
    a = np.column_stack([x, y, np.ones_like(x)])
    b = x**2 + y**2
    c = np.linalg.lstsq(a, b, rcond=None)[0]
    cx, cy = c[0] / 2.0, c[1] / 2.0
    return cx, cy, math.sqrt(c[2] + cx**2 + cy**2)


# --- parameters ---------------------------------------------------------------------------


def test_params_array_and_validation() -> None:
    assert PA.shape == (car.N_PARAMS,)
    assert PA.dtype == np.float64
    assert PA[car.P_MASS] == 1150.0
    assert PA[car.P_STEER_LOCK] == 0.366
    assert PA[car.P_GEAR_RATIOS + 5] == P.gear_ratios[5]
    assert int(PA[car.P_TQ_N]) == len(P.torque_curve_rpm)
    assert PA[car.P_TQ_NM + 3] == P.torque_curve_nm[3]
    with pytest.raises(ValueError):
        car.CarParams(mass_kg=0.0)
    with pytest.raises(ValueError):
        car.CarParams(cg_to_front_m=3.0)
    with pytest.raises(ValueError):
        car.CarParams(gear_ratios=(3.0, 2.0))
    with pytest.raises(ValueError):
        car.CarParams(tyre_c=2.5)
    with pytest.raises(ValueError):
        car.CarParams(torque_curve_rpm=(0.0, 1000.0, 900.0), torque_curve_nm=(1.0, 2.0, 3.0))


def test_rational_tyre_curve_matches_pacejka() -> None:
    c = P.tyre_c
    cp, cq, cr = car.tyre_curve_coefficients(c)
    z = np.linspace(0.0, 60.0, 60001)
    f = c * z * (1.0 + cq * z) / (1.0 + cp * z + cr * z * z)
    pacejka = np.sin(c * np.arctan(z))
    assert np.max(np.abs(f - pacejka)) < 0.015
    assert f.max() == pytest.approx(1.0, abs=1e-8)
    assert z[np.argmax(f)] == pytest.approx(math.tan(math.pi / (2.0 * c)), abs=2e-3)
    assert (f[1] - f[0]) / (z[1] - z[0]) == pytest.approx(c, rel=1e-3)
    assert f[-1] == pytest.approx(math.sin(c * math.pi / 2.0), abs=0.03)


def test_torque_table_uneven_spacing_interpolates() -> None:
    even = car._full_load_torque_nm(4500.0, PA)
    assert even == pytest.approx(0.5 * (P.torque_curve_nm[4] + P.torque_curve_nm[5]))
    uneven = car.CarParams(
        torque_curve_rpm=(0.0, 3000.0, 5000.0, 9000.0), torque_curve_nm=(100.0, 300.0, 400.0, 200.0)
    ).to_array()
    assert uneven[car.P_TQ_INV_STEP] == 0.0
    assert car._full_load_torque_nm(4000.0, uneven) == pytest.approx(350.0)
    assert car._full_load_torque_nm(20000.0, uneven) == pytest.approx(200.0)


# --- rest, placement ----------------------------------------------------------------------


def test_rest_is_exactly_stable() -> None:
    sim = Sim(3)
    sim.auto[2] = False
    sim.actions[1, car.A_BRAKE] = 1.0
    for _ in range(100):
        sim.step()
    s = sim.state
    assert np.all(s[:, [car.X, car.Y, car.YAW, car.VX, car.VY, car.YAW_RATE]] == 0.0)
    assert np.all(s[:, car.SPIN_FL : car.SPIN_RR + 1] == 0.0)
    assert np.all(s[:, car.RPM] == P.idle_rpm)
    assert np.all(s[:, car.FUEL] == P.fuel_tank_l)


def test_place_cars_picks_gear_for_speed() -> None:
    state, gear = car.make_state(5, P)
    assert state.shape == (5, car.N_STATE) and state.flags.c_contiguous
    assert gear.dtype == np.int64 and np.all(gear == 1)
    speeds = np.array([0.0, 30.0, 80.0, -5.0])
    idx = np.array([0, 1, 3, 4])
    state[:, car.FUEL] = 1.0
    car.place_cars(state, gear, idx, 10.0, np.arange(4.0), 7.0, speeds)
    assert list(gear) == [1, 2, 1, 6, -1]
    assert np.all(state[idx, car.VX] == speeds)
    assert np.all(state[idx, car.X] == 10.0)
    assert state[4, car.Y] == 3.0
    assert state[3, car.YAW] == pytest.approx(7.0 - 2.0 * math.pi)
    assert np.all(state[idx, car.FUEL] == P.fuel_tank_l)
    assert state[2, car.FUEL] == 1.0
    assert state[3, car.SPIN_RL] == pytest.approx(80.0 / P.tyre_radius_m)
    rpm_2nd = 30.0 / P.tyre_radius_m * car.RAD_PER_S_TO_RPM * P.gear_ratios[1] * P.final_drive
    assert state[1, car.RPM] == pytest.approx(rpm_2nd)


# --- straight line --------------------------------------------------------------------------


def _wheel_force_minus_resistance_n(params: car.CarParams, gear: int, v: float) -> float:
    """Drive force at the rear wheels minus drag and rolling resistance [N], in forward ``gear``
    at full throttle, clutch locked, straight ahead at ``v`` [m/s] on tarmac, written from the
    parameters alone (no simulator code): engine speed ``v * G * FD / R`` [rad/s] in rev/min,
    full-load torque linearly interpolated in the table, times the rev limiter's linear fade over
    ``limiter_band_rpm`` below the redline, through gear ratio ``G``, final drive ``FD`` and
    driveline efficiency ``eta`` to wheel radius ``R``; resistance ``rho CdA v^2 / 2 + Crr m g``."""
    ratio = params.gear_ratios[gear - 1] * params.final_drive
    rpm = v * ratio / params.tyre_radius_m * 60.0 / (2.0 * math.pi)
    torque_nm = float(np.interp(rpm, params.torque_curve_rpm, params.torque_curve_nm))
    limiter = min(max((params.redline_rpm - rpm) / params.limiter_band_rpm, 0.0), 1.0)
    wheel_force = params.driveline_efficiency * limiter * torque_nm * ratio / params.tyre_radius_m
    drag = 0.5 * params.air_density_kgm3 * params.drag_area_m2 * v * v
    rolling = params.rolling_resistance * params.mass_kg * params.gravity_mps2
    return wheel_force - drag - rolling


def _top_speed_in_gear_mps(params: car.CarParams, gear: int) -> float:
    """Root of :func:`_wheel_force_minus_resistance_n` in ``gear`` between the engine's peak
    torque and the redline, by bisection. Above the peak the drive force falls and the drag
    rises with speed, so the root there is unique; at the redline the limiter leaves no torque."""
    ratio = params.gear_ratios[gear - 1] * params.final_drive
    rpm_per_mps = ratio / params.tyre_radius_m * 60.0 / (2.0 * math.pi)
    peak_rpm = params.torque_curve_rpm[int(np.argmax(params.torque_curve_nm))]
    lo, hi = peak_rpm / rpm_per_mps, params.redline_rpm / rpm_per_mps
    assert _wheel_force_minus_resistance_n(params, gear, lo) > 0.0
    assert _wheel_force_minus_resistance_n(params, gear, hi) < 0.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if _wheel_force_minus_resistance_n(params, gear, mid) > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_top_speed_through_all_gears() -> None:
    """Full throttle from rest in the automatic gearbox: the car shifts 1 -> 6 and settles at the
    top speed where the wheel force balances drag and rolling resistance, solved here from the
    parameters (:func:`_top_speed_in_gear_mps`; the simulator's drivetrain model includes the
    driveline efficiency and the rev limiter's fade, and the formula has both). In 6th the
    balance lies at 8014 rev/min, below the limiter band, so the limiter plays no part there;
    every lower gear runs into the limiter first. The simulated speed after 120 s agrees to
    3e-6 (283.252 km/h): the 2e-4 tolerance (0.06 km/h) breaks on a 1% change of the
    efficiency, the drag area or the torque at 8000 rev/min (each about 0.3% of top speed)."""
    v_gear = [_top_speed_in_gear_mps(P, g) for g in range(1, car.N_GEARS + 1)]
    v_top = max(v_gear)
    assert int(np.argmax(v_gear)) + 1 == car.N_GEARS
    rpm_top = v_top * P.gear_ratios[-1] * P.final_drive / P.tyre_radius_m * 60.0 / (2 * math.pi)
    assert rpm_top < P.redline_rpm - P.limiter_band_rpm
    assert v_top * 3.6 == pytest.approx(283.25, abs=0.01)
    # The library's own closed form (used by other tests) agrees with the independent one.
    assert car.closed_form_top_speed_mps(P) == pytest.approx(v_top, rel=1e-6)
    sim = Sim(1)
    sim.actions[:, car.A_ACCEL] = 1.0
    gears = [1]
    t_100 = None
    for k in range(6000):
        sim.step()
        if sim.gear[0] != gears[-1]:
            gears.append(int(sim.gear[0]))
        if t_100 is None and sim.state[0, car.VX] >= 100.0 / 3.6:
            t_100 = (k + 1) * DT
        assert sim.state[0, car.RPM] <= P.redline_rpm
    assert gears == [1, 2, 3, 4, 5, 6]
    assert sim.state[0, car.VX] == pytest.approx(v_top, rel=2e-4)
    assert sim.state[0, car.RPM] == pytest.approx(rpm_top, rel=2e-4)
    assert abs(sim.state[0, car.VY]) < 1e-9 and abs(sim.state[0, car.Y]) < 1e-9
    assert 2.5 < t_100 < 5.0
    # wheel spin ~ v / R when cruising (small drive slip on the rears only)
    v = sim.state[0, car.VX]
    spins = sim.state[0, car.SPIN_FL : car.SPIN_RR + 1] * P.tyre_radius_m / v
    assert spins[:2] == pytest.approx([1.0, 1.0], abs=1e-9)
    assert spins[2:] == pytest.approx([1.0, 1.0], abs=0.04)


@pytest.mark.parametrize("grip", [1.0, 0.6])
def test_braking_distance(grip: float) -> None:
    v0 = 100.0 / 3.6
    sim = Sim(1, grip=grip)
    sim.place(v0)
    sim.actions[:, car.A_BRAKE] = 1.0
    stopped_at = None
    for k in range(400):
        sim.step()
        assert sim.state[0, car.VX] >= 0.0
        if stopped_at is None and sim.state[0, car.VX] < 1e-3:
            stopped_at = k
    assert stopped_at is not None
    expected = car.closed_form_braking_distance_m(P, v0, grip)
    assert sim.state[0, car.X] == pytest.approx(expected, rel=0.02)
    assert expected == pytest.approx(v0**2 / (2.0 * grip * P.tyre_mu * G), rel=0.04)
    assert sim.state[0, car.VX] == pytest.approx(0.0, abs=1e-9)
    assert np.all(sim.state[0, car.SPIN_FL : car.SPIN_RR + 1] == pytest.approx(0.0, abs=1e-6))


def test_braking_scales_with_grip_and_locks_wheels() -> None:
    v0 = 100.0 / 3.6
    d1 = car.closed_form_braking_distance_m(P, v0, 1.0)
    d06 = car.closed_form_braking_distance_m(P, v0, 0.6)
    assert d06 / d1 == pytest.approx(1.0 / 0.6, rel=0.03)
    sim = Sim(1)
    sim.place(v0)
    sim.actions[:, car.A_BRAKE] = 1.0
    sim.step()
    assert sim.state[0, car.ACCEL_X] == pytest.approx(-(P.tyre_mu + 0.015) * G, rel=0.03)
    # full pedal exceeds grip on both axles: the wheel-speed estimate shows them locking
    assert np.all(sim.state[0, car.SPIN_FL : car.SPIN_RR + 1] * P.tyre_radius_m < 0.5 * v0)


def test_coasting_in_neutral_and_engine_braking() -> None:
    v0 = 30.0
    sim = Sim(2, auto=False)
    sim.place(v0)
    sim.actions[0, car.A_GEAR] = 0.0
    sim.actions[0, car.A_ACCEL] = 1.0
    sim.actions[1, car.A_GEAR] = 2.0
    for _ in range(10):
        sim.step()
    resist = resistance_n(v0)
    # neutral: drag and rolling resistance only, whatever the throttle
    assert sim.state[0, car.ACCEL_X] == pytest.approx(-resist / P.mass_kg, rel=0.02)
    assert sim.state[0, car.RPM] == P.redline_rpm
    # 2nd gear at closed throttle adds engine braking
    assert sim.state[1, car.ACCEL_X] < sim.state[0, car.ACCEL_X] - 0.5


def test_a_grade_adds_m_g_sin_of_the_slope_against_the_car() -> None:
    """Coasting in neutral at 30 m/s: uphill 10 % the car decelerates by g * 0.1 / sqrt(1.01)
    more than on the flat, downhill as much less; at rest in neutral on the slope it rolls
    back at that rate less rolling resistance."""
    v0 = 30.0
    sim = Sim(4, auto=False)
    sim.place(np.array([v0, v0, v0, 0.0]))
    sim.actions[:, car.A_GEAR] = 0.0
    sim.grade[:] = [0.0, 0.1, -0.1, 0.1]
    for _ in range(10):
        sim.step()
    ax = sim.state[:, car.ACCEL_X]
    slope = G * 0.1 / math.sqrt(1.01)
    assert ax[1] - ax[0] == pytest.approx(-slope, rel=0.01)
    assert ax[2] - ax[0] == pytest.approx(slope, rel=0.01)
    assert ax[3] == pytest.approx(-(slope - P.rolling_resistance * G), rel=0.02)
    assert sim.state[3, car.VX] < 0.0


def test_pull_away_and_wheelspin_on_low_grip() -> None:
    sim = Sim(2)
    sim.grip[1] = 0.4
    sim.actions[:, car.A_ACCEL] = 1.0
    for _ in range(25):
        sim.step()
    s = sim.state
    assert s[0, car.VX] > 3.0
    assert s[0, car.RPM] == pytest.approx(P.launch_rpm, rel=0.02)
    # on low grip the drive exceeds the rear tyres' grip: rears spin, fronts roll
    front = s[1, car.SPIN_FL] * P.tyre_radius_m
    rear = s[1, car.SPIN_RL] * P.tyre_radius_m
    assert front == pytest.approx(s[1, car.VX], rel=0.01)
    assert rear > 1.5 * front + 1.0
    # traction-limited: rear axle at grip with load transfer, a = mu_g g lf/L / (1 - mu_g h/L)
    mu_g = 0.4 * P.tyre_mu
    a_traction = mu_g * G * P.cg_to_front_m / L / (1.0 - mu_g * P.cg_height_m / L)
    v = s[1, car.VX]
    drag = 0.5 * P.air_density_kgm3 * P.drag_area_m2 * v * v / P.mass_kg
    assert s[1, car.ACCEL_X] == pytest.approx(
        a_traction - P.rolling_resistance * G - drag, rel=0.02
    )


def test_manual_reverse_neutral_and_shift_cut() -> None:
    sim = Sim(3, auto=False)
    sim.actions[:, car.A_ACCEL] = 1.0
    sim.actions[0, car.A_GEAR] = -1.0
    sim.actions[1, car.A_GEAR] = 0.0
    sim.actions[2, car.A_GEAR] = 1.0
    for k in range(400):
        sim.step()
        if k < 5:
            # a gear change (1 -> -1, 1 -> 0) cuts the drive for shift_time_s
            assert np.all(sim.state[:2, car.VX] == 0.0)
    v_rev_max = (
        P.redline_rpm / car.RAD_PER_S_TO_RPM * P.tyre_radius_m / (P.reverse_ratio * P.final_drive)
    )
    v_1st_max = (
        P.redline_rpm / car.RAD_PER_S_TO_RPM * P.tyre_radius_m / (P.gear_ratios[0] * P.final_drive)
    )
    assert list(sim.gear) == [-1, 0, 1]
    assert -v_rev_max * 1.001 < sim.state[0, car.VX] < -0.97 * v_rev_max
    assert sim.state[1, car.VX] == 0.0 and sim.state[1, car.X] == 0.0
    # manual mode stays in 1st: on the rev limiter
    assert 0.97 * v_1st_max < sim.state[2, car.VX] < 1.001 * v_1st_max


def test_auto_never_selects_reverse() -> None:
    sim = Sim(3)
    sim.gear[:] = [-1, 0, 3]
    sim.state[:, car.VX] = [-10.0, -3.0, -15.0]
    sim.actions[:, car.A_ACCEL] = 1.0
    sim.actions[:, car.A_GEAR] = -1.0
    for _ in range(300):
        sim.step()
        assert np.all((sim.gear >= 1) & (sim.gear <= 6))
    assert np.all(sim.state[:, car.VX] > 10.0)


# --- fuel -----------------------------------------------------------------------------------


def test_fuel_burn_and_cut() -> None:
    v_top = car.closed_form_top_speed_mps(P)
    sim = Sim(2)
    sim.place(v_top)
    sim.actions[:, car.A_ACCEL] = 1.0
    sim.state[1, car.FUEL] = 1e-3
    for _ in range(500):
        sim.step()
    engine_power_w = resistance_n(v_top) * v_top / P.driveline_efficiency
    burnt = P.fuel_tank_l - sim.state[0, car.FUEL]
    assert burnt == pytest.approx(P.fuel_l_per_kwh * engine_power_w * 10.0 / 3.6e6, rel=0.01)
    assert sim.state[1, car.FUEL] == 0.0
    assert sim.state[1, car.VX] < 0.85 * v_top


# --- cornering ------------------------------------------------------------------------------


def test_steady_cornering_linear_bicycle_model() -> None:
    radius, v = 60.0, 15.0
    a_y = v**2 / radius
    delta = L / radius + understeer_gradient(P) * a_y
    runs = []
    for substeps in (SUB, 40):
        sim = Sim(1)
        sim.place(v, x=radius, yaw=math.pi / 2.0)
        sim.actions[:, car.A_STEER] = delta / P.steer_lock_rad
        xs, ys, rs, ays, vs = [], [], [], [], []
        for k in range(1000):
            speed_loop(sim, v)
            sim.step(substeps=substeps)
            if k >= 600:
                s = sim.state[0]
                xs.append(s[car.X])
                ys.append(s[car.Y])
                rs.append(s[car.YAW_RATE])
                ays.append(s[car.ACCEL_Y])
                vs.append(math.hypot(s[car.VX], s[car.VY]))
        _, _, r_fit = fit_circle(np.array(xs), np.array(ys))
        v_mean = float(np.mean(vs))
        assert v_mean == pytest.approx(v, rel=0.01)
        assert r_fit == pytest.approx(radius, rel=0.01)
        assert np.mean(rs) == pytest.approx(v_mean / r_fit, rel=0.005)
        assert np.mean(ays) == pytest.approx(v_mean**2 / r_fit, rel=0.01)
        runs.append(r_fit)
    # sub-step convergence of the semi-implicit integration
    assert runs[0] == pytest.approx(runs[1], rel=1e-3)


@pytest.mark.parametrize("gear", [1, -1])
def test_low_speed_full_lock_follows_kinematic_bicycle(gear: int) -> None:
    # at walking pace the tyres barely slip: the rear axle turns about R = L / tan(delta), the
    # centre of gravity on sqrt(R^2 + lr^2) with sideslip atan(lr / R), forward and in reverse
    v = 3.0
    sim = Sim(1, auto=False)
    sim.place(gear * v)
    sim.gear[:] = gear
    sim.actions[:, car.A_GEAR] = gear
    sim.actions[:, car.A_STEER] = 1.0
    xs, ys, rs = [], [], []
    for k in range(1000):
        err = v - abs(sim.state[0, car.VX])
        sim.actions[:, car.A_ACCEL] = np.clip(0.05 + 0.5 * err, 0.0, 1.0)
        sim.step()
        if k >= 400:
            xs.append(sim.state[0, car.X])
            ys.append(sim.state[0, car.Y])
            rs.append(sim.state[0, car.YAW_RATE])
    r_rear = L / math.tan(P.steer_lock_rad)
    lr = P.cg_to_rear_m
    _, _, r_fit = fit_circle(np.array(xs), np.array(ys))
    assert r_fit == pytest.approx(math.hypot(r_rear, lr), rel=0.01)
    beta = math.atan2(sim.state[0, car.VY], abs(sim.state[0, car.VX]))
    assert beta == pytest.approx(gear * math.atan(lr / r_rear), rel=0.05)
    speed = math.hypot(sim.state[0, car.VX], sim.state[0, car.VY])
    assert np.mean(rs) == pytest.approx(gear * speed / r_fit, rel=0.01)


def skidpad(
    grips: list[float], radius: float, factors: list[float], seconds: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Circle tracking at ``factor * sqrt(max_lat * R)`` for every (grip, factor) pair: the
    largest radial error [m] and sideslip [rad] after 2 s, and the a_y history (steps, cars)."""
    pairs = [(g, f) for g in grips for f in factors]
    sim = Sim(len(pairs))
    sim.grip[:] = [g for g, _ in pairs]
    v = np.array([f * math.sqrt(car.max_lateral_accel_mps2(P, g) * radius) for g, f in pairs])
    sim.place(v, x=radius, yaw=math.pi / 2.0)
    e_max = np.zeros(len(pairs))
    beta_max = np.zeros(len(pairs))
    ay_hist = []
    for k in range(int(seconds / DT)):
        circle_control(sim, radius, v)
        sim.step()
        if k * DT > 2.0:
            s = sim.state
            e = np.abs(np.hypot(s[:, car.X], s[:, car.Y]) - radius)
            beta = np.abs(np.arctan2(s[:, car.VY], np.abs(s[:, car.VX])))
            e_max = np.maximum(e_max, e)
            beta_max = np.maximum(beta_max, beta)
            ay_hist.append(s[:, car.ACCEL_Y].copy())
    return e_max, beta_max, np.array(ay_hist)


def test_cornering_limit_and_grip_scaling() -> None:
    grips, factors = [1.0, 0.6], [0.8, 0.95, 1.3]
    e_max, beta_max, ay_hist = skidpad(grips, 40.0, factors, 8.0)
    ay = np.mean(ay_hist[-100:], axis=0)
    for i, (g, f) in enumerate((g, f) for g in grips for f in factors):
        a_max = car.max_lateral_accel_mps2(P, g)
        assert a_max == pytest.approx(g * P.tyre_mu * G)
        if f < 1.0:
            # below the limit the radius holds and a_y = v^2 / R
            assert e_max[i] < 1.0, (g, f)
            assert ay[i] == pytest.approx(f**2 * a_max, rel=0.03), (g, f)
            assert beta_max[i] < 0.1, (g, f)
        else:
            # above it the car slides off the circle
            assert e_max[i] > 5.0, (g, f)
            assert np.max(np.abs(ay_hist[:, i])) < 1.05 * a_max, (g, f)


def test_power_oversteer() -> None:
    # 1st gear near peak torque at 0.85 of the grip-limited speed on a 25 m circle: flooring the
    # throttle with the steering held takes the rear tyres' lateral grip and the car spins
    radius = 25.0
    v = 0.85 * math.sqrt(car.max_lateral_accel_mps2(P) * radius)
    sim = Sim(2)
    sim.place(v, x=radius, yaw=math.pi / 2.0)
    beta_max = np.zeros(2)
    steer_hold = 0.0
    for k in range(250):
        circle_control(sim, radius, np.array([v, v]))
        if k < 100:
            steer_hold = sim.actions[1, car.A_STEER]
        else:
            sim.actions[1] = [steer_hold, 1.0, 0.0, 0.0, 0.0]
        sim.step()
        s = sim.state
        beta_max = np.maximum(beta_max, np.abs(np.arctan2(s[:, car.VY], np.abs(s[:, car.VX]))))
    assert np.all(sim.gear == 1)
    assert beta_max[0] < 0.05
    assert beta_max[1] > 1.0


# --- robustness -----------------------------------------------------------------------------


def random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    a = np.empty((n, car.N_ACTION))
    a[:, car.A_STEER] = rng.choice([-1.0, 1.0, 0.0], n) * (rng.random(n) < 0.5) + rng.uniform(
        -1.0, 1.0, n
    ) * (rng.random(n) < 0.5)
    a[:, car.A_STEER] = np.clip(a[:, car.A_STEER], -1.0, 1.0)
    a[:, car.A_ACCEL] = np.where(rng.random(n) < 0.4, 1.0, rng.random(n))
    a[:, car.A_BRAKE] = np.where(rng.random(n) < 0.3, rng.random(n), 0.0)
    a[:, car.A_BRAKE] = np.where(rng.random(n) < 0.1, 1.0, a[:, car.A_BRAKE])
    a[:, car.A_GEAR] = rng.integers(-1, 7, n)
    a[:, car.A_CLUTCH] = np.where(rng.random(n) < 0.1, rng.random(n), 0.0)
    return a


def test_random_sweep_stays_finite_and_bounded() -> None:
    rng = np.random.default_rng(1234)
    n = 2000
    v_top = car.closed_form_top_speed_mps(P)
    sim = Sim(n)
    sim.auto[: n // 2] = False
    sim.place(rng.uniform(-20.0, v_top, n), yaw=rng.uniform(-np.pi, np.pi, n))
    sim.actions[:] = random_actions(rng, n)
    # a block of cars at top speed with full lock, one with reverse at speed (manual)
    sim.state[:100, car.VX] = v_top
    sim.actions[:100, car.A_STEER] = np.where(np.arange(100) % 2 == 0, 1.0, -1.0)
    sim.actions[100:200, car.A_GEAR] = -1.0
    sim.state[100:200, car.VX] = v_top
    sim.grip[:] = rng.uniform(0.3, 1.0, n)
    fuel_prev = sim.state[:, car.FUEL].copy()
    for k in range(1000):
        if k % 25 == 0:
            change = rng.random(n) < 0.5
            change[:200] = False
            sim.actions[change] = random_actions(rng, int(change.sum()))
            sim.extra[:] = np.where(rng.random(n) < 0.2, rng.uniform(0.0, 0.5, n), 0.0)
        if k % 10 == 0:
            sim.actions[:100, car.A_STEER] *= -1.0
        car.step_cars(
            sim.state,
            sim.gear,
            sim.actions,
            sim.grip,
            sim.extra,
            sim.grade,
            sim.auto,
            sim.pa,
            DT,
            SUB,
        )
        s = sim.state
        assert np.all(np.isfinite(s))
        assert np.max(sim.speed) < 1.05 * v_top
        assert np.max(np.abs(s[:, car.YAW_RATE])) < 20.0
        assert np.all((s[:, car.RPM] >= P.idle_rpm) & (s[:, car.RPM] <= P.redline_rpm))
        assert np.all(np.abs(s[:, car.YAW]) <= np.pi)
        assert np.all(s[:, car.FUEL] <= fuel_prev) and np.all(s[:, car.FUEL] >= 0.0)
        fuel_prev = s[:, car.FUEL].copy()
        assert np.all((sim.gear[n // 2 :] >= 1) & (sim.gear[n // 2 :] <= 6))
        assert np.all((sim.gear >= -1) & (sim.gear <= 6))
    assert np.max(np.abs(s[:, car.SPIN_FL : car.SPIN_RR + 1])) < 4.5 * v_top / P.tyre_radius_m


@settings(max_examples=40, deadline=None)
@given(
    steer=st.floats(-1.0, 1.0),
    accel=st.floats(0.0, 1.0),
    brake=st.floats(0.0, 1.0),
    gear=st.integers(-1, 6),
    clutch=st.floats(0.0, 1.0),
    speed=st.floats(-25.0, 80.0),
    grip=st.floats(0.0, 1.0),
    auto=st.booleans(),
)
def test_any_held_action_is_stable(steer, accel, brake, gear, clutch, speed, grip, auto) -> None:
    sim = Sim(1, auto=auto, grip=grip)
    sim.place(speed)
    sim.actions[0] = [steer, accel, brake, gear, clutch]
    for _ in range(150):
        sim.step()
    assert np.all(np.isfinite(sim.state))
    assert sim.speed[0] < max(abs(speed), car.closed_form_top_speed_mps(P)) + 1.0
    if brake == 1.0 and accel == 0.0 and grip * P.tyre_mu * G * 2.0 > abs(speed) + 1.0:
        assert sim.speed[0] < 0.1


def test_step_cars_rejects_bad_substeps() -> None:
    sim = Sim(1)
    with pytest.raises(ValueError):
        car.step_cars(
            sim.state, sim.gear, sim.actions, sim.grip, sim.extra, sim.grade, sim.auto, PA, DT, 0
        )


def test_serial_and_parallel_identical() -> None:
    rng = np.random.default_rng(7)
    n = 512
    a, b = Sim(n), Sim(n)
    a.auto[::2] = False
    b.auto[::2] = False
    speeds = rng.uniform(-10.0, 80.0, n)
    a.place(speeds)
    b.place(speeds)
    for k in range(100):
        if k % 20 == 0:
            acts = random_actions(rng, n)
            a.actions[:] = acts
            b.actions[:] = acts
        a.step(car.step_cars_serial)
        b.step(car.step_cars_parallel)
    assert np.array_equal(a.state, b.state)
    assert np.array_equal(a.gear, b.gear)


# --- downforce, tyre curvature, skid gain, load sensitivity, inertia, wheel-spin rpm ---------
# Downforce in the static weight split (50/50 here): the balance of the car stays as it is.
AERO = dataclasses.replace(P, lift_area_front_m2=1.2, lift_area_rear_m2=1.2)


def test_new_fields_default_to_off() -> None:
    p = P
    assert (p.lift_area_front_m2, p.lift_area_rear_m2, p.tyre_e, p.tyre_skid_gain) == (0, 0, 0, 0)
    assert (p.tyre_load_factor_min, p.tyre_load_factor_max) == (1.0, 1.0)
    assert (p.engine_inertia_kgm2, p.wheel_inertia_kgm2) == (0.0, 0.0)
    assert p.load_factor(1.0e5, front=True) == 1.0
    assert car.downforce_n(p, 80.0) == (0.0, 0.0)
    assert car.max_lateral_accel_mps2(p, 1.0, speed_mps=80.0) == p.tyre_mu * G


def test_validation_of_new_fields() -> None:
    for bad in (
        {"tyre_e": 1.0},
        {"tyre_e": -0.1},
        {"tyre_skid_gain": -0.1},
        {"lift_area_rear_m2": -1.0},
        {"engine_inertia_kgm2": -0.1},
        {"tyre_load_factor_min": 1.2},
        {"tyre_load_factor_min": 0.8, "tyre_load_factor_max": 1.6},  # no reference loads
    ):
        with pytest.raises(ValueError):
            dataclasses.replace(P, **bad)


def test_downforce_raises_the_cornering_limit_to_the_closed_form() -> None:
    """With downforce q ClA v^2 on each axle in the weight split, a steady turn of radius R at
    the limit has ``v^2 / R = mu (g + rho ClA v^2 / (2 m))``, so
    ``v^2 = mu g R / (1 - mu rho ClA R / (2 m))`` (ClA of both axles): the car holds the circle
    at 0.95 of that speed, pulling more than mu g, and slides off at 1.1 of it."""
    radius = 60.0
    mu, m = AERO.tyre_mu, AERO.mass_kg
    k = 0.5 * AERO.air_density_kgm3 * (AERO.lift_area_front_m2 + AERO.lift_area_rear_m2) / m
    v_lim = math.sqrt(mu * G * radius / (1.0 - mu * k * radius))
    assert car.max_lateral_accel_mps2(AERO, 1.0, v_lim) == pytest.approx(v_lim**2 / radius)
    assert car.max_lateral_accel_mps2(AERO, 1.0, v_lim) > 1.15 * mu * G
    factors = np.array([0.95, 1.1])
    v = factors * v_lim
    sim = Sim(2, params=AERO)
    sim.place(v, x=radius, yaw=math.pi / 2.0)
    e_max = np.zeros(2)
    ay, centripetal = [], []
    for step in range(400):
        circle_control(sim, radius, v)
        sim.step()
        if step * DT > 2.0:
            s = sim.state
            r_now = np.hypot(s[:, car.X], s[:, car.Y])
            e_max = np.maximum(e_max, np.abs(r_now - radius))
            ay.append(s[:, car.ACCEL_Y].copy())
            centripetal.append(sim.speed**2 / r_now)
    assert e_max[0] < 1.5  # circle_control's feed-forward knows no downforce
    ay_held = np.mean(np.array(ay)[-100:, 0])
    assert ay_held == pytest.approx(np.mean(np.array(centripetal)[-100:, 0]), rel=0.03)
    assert ay_held > 1.02 * mu * G  # beyond the limit without downforce
    assert e_max[1] > 5.0


def test_downforce_on_one_axle_limits_the_other() -> None:
    """Downforce on the rear only: the front saturates first, ``a = D_f L / (lr m)``."""
    p = dataclasses.replace(P, lift_area_rear_m2=2.0)
    v = 50.0
    fz_f = P.mass_kg * G * P.cg_to_rear_m / L
    a_front = P.tyre_mu * fz_f * L / (P.cg_to_rear_m * P.mass_kg)
    assert car.max_lateral_accel_mps2(p, 1.0, v) == pytest.approx(a_front)
    assert car.downforce_n(p, v) == pytest.approx((0.0, 0.5 * 1.2 * 2.0 * v * v))


def test_braking_distance_with_downforce() -> None:
    v0 = 200.0 / 3.6
    p = dataclasses.replace(AERO, brake_force_max_n=60000.0)  # beyond grip with the downforce
    sim = Sim(1, params=p)
    sim.place(v0)
    sim.actions[:, car.A_BRAKE] = 1.0
    for _ in range(400):
        sim.step()
    expected = car.closed_form_braking_distance_m(p, v0)
    assert sim.state[0, car.X] == pytest.approx(expected, rel=0.02)
    assert expected < 0.93 * car.closed_form_braking_distance_m(P, v0)


def test_top_speed_with_wing_drag_and_downforce_rolling() -> None:
    """More drag (wings) and rolling resistance on the weight plus the downforce: full throttle
    settles at the closed form's top speed, below the default car's."""
    p = dataclasses.replace(AERO, drag_area_m2=1.0, rolling_resistance=0.03)
    v_top = car.closed_form_top_speed_mps(p)
    down = sum(car.downforce_n(p, v_top))
    drag = 0.5 * p.air_density_kgm3 * p.drag_area_m2 * v_top**2
    resist = drag + p.rolling_resistance * (p.mass_kg * G + down)
    sim = Sim(1, params=p)
    sim.place(v_top - 5.0)
    sim.actions[:, car.A_ACCEL] = 1.0
    for _ in range(3000):
        sim.step()
    assert sim.gear[0] == car.N_GEARS
    assert sim.state[0, car.VX] == pytest.approx(v_top, rel=2e-4)
    drive = car._drivetrain(v_top, car.N_GEARS, 1.0, 1.0, p.to_array())[0]
    assert drive == pytest.approx(resist, rel=1e-6)
    assert v_top < car.closed_form_top_speed_mps(P) - 5.0


def _slide_accel_y(p: car.CarParams, vx: float, slip_rad: float) -> float:
    """Lateral specific force [m/s^2] of a car moving at ``vx`` [m/s] with body slip angle
    ``slip_rad`` (no yaw rate, no steering, no pedals), over one very short step."""
    sim = Sim(1, params=p)
    sim.place(vx)
    sim.state[0, car.VY] = -vx * math.tan(slip_rad)
    car.step_cars_serial(
        sim.state, sim.gear, sim.actions, sim.grip, sim.extra, sim.grade, sim.auto,
        sim.pa, 1e-7, 1,
    )  # fmt: skip
    return float(sim.state[0, car.ACCEL_Y])


def _rational(z: float, c_shape: float) -> float:
    cp, cq, cr = car.tyre_curve_coefficients(c_shape)
    a = abs(z)
    return c_shape * z * (1.0 + cq * a) / (1.0 + cp * a + cr * z * z)


def test_tyre_e_skid_gain_load_sensitivity_and_downforce_by_hand() -> None:
    """The lateral force of a sliding car, axle by axle: load = static + q ClA vx^2, limit
    ``mu Fz (lfMin + (lfMax - lfMin) exp(ln((1 - lfMin) / (lfMax - lfMin)) Fz / ref))``, the
    curve at ``z' = z (1 - E) + E atan z`` with ``z = B tan(alpha)``, times
    ``1 + gain sin(alpha)``."""
    p = dataclasses.replace(
        P,
        drag_area_m2=0.0,
        lift_area_front_m2=0.8,
        lift_area_rear_m2=1.6,
        tyre_e=0.7,
        tyre_skid_gain=0.3,
        tyre_load_factor_min=0.8,
        tyre_load_factor_max=1.6,
        tyre_ref_load_front_n=7000.0,
        tyre_ref_load_rear_n=7500.0,
    )
    vx, alpha = 30.0, 0.08
    q = 0.5 * p.air_density_kgm3 * vx * vx
    mg = p.mass_kg * G
    total = 0.0
    for front, lift, b in ((True, 0.8, p.tyre_b_front), (False, 1.6, p.tyre_b_rear)):
        share = p.cg_to_rear_m if front else p.cg_to_front_m
        fz = mg * share / L + q * lift
        ref = 7000.0 if front else 7500.0
        lf = 0.8 + 0.8 * math.exp(math.log(0.2 / 0.8) * fz / ref)
        assert p.load_factor(fz, front) == pytest.approx(lf)
        z = b * math.tan(alpha)
        z_e = z * (1.0 - 0.7) + 0.7 * math.atan(z)
        total += p.tyre_mu * fz * lf * _rational(z_e, p.tyre_c) * (1.0 + 0.3 * math.sin(alpha))
    assert _slide_accel_y(p, vx, alpha) == pytest.approx(total / p.mass_kg, rel=1e-6)
    # each part matters
    for off in (
        {"tyre_e": 0.0},
        {"tyre_skid_gain": 0.0},
        {"lift_area_front_m2": 0.0},
        {"tyre_load_factor_min": 1.0, "tyre_load_factor_max": 1.0},
    ):
        other = _slide_accel_y(dataclasses.replace(p, **off), vx, alpha)
        assert abs(other - total / p.mass_kg) > 0.01 * abs(total / p.mass_kg), off


def test_tyre_e_follows_the_magic_formula() -> None:
    """With E the rational curve at z' stays within 0.025 of sin(C atan(z(1-E) + E atan z))."""
    c_shape, e = 1.287, 0.7
    z = np.linspace(0.0, 60.0, 6001)
    z_e = z * (1.0 - e) + e * np.arctan(z)
    exact = np.sin(c_shape * np.arctan(z_e))
    approx = np.array([_rational(v, c_shape) for v in z_e])
    assert np.max(np.abs(approx - exact)) < 0.025


def test_skid_gain_grows_the_limit_in_a_slide() -> None:
    """A car sliding at 30 degrees: its lateral force is the sliding value times 1 + gain
    sin(30 deg) (1.15 with TORCS's 0.3)."""
    p = dataclasses.replace(P, drag_area_m2=0.0)
    alpha = math.radians(30.0)
    plain = _slide_accel_y(p, 20.0, alpha)
    gained = _slide_accel_y(dataclasses.replace(p, tyre_skid_gain=0.3), 20.0, alpha)
    assert gained == pytest.approx(plain * (1.0 + 0.3 * math.sin(alpha)), rel=1e-9)


def test_rotating_inertia_adds_mass_in_gear() -> None:
    """Full throttle in 2nd: ``ax = (F_drive - resistances) / (m + (I_w + I_e ratio^2) / r^2)``;
    in neutral only the wheels' inertia remains."""
    p = dataclasses.replace(P, engine_inertia_kgm2=0.2, wheel_inertia_kgm2=6.0)
    v = 15.0
    sim = Sim(2, params=p, auto=False)
    sim.place(v)
    sim.gear[:] = 2
    sim.actions[:, car.A_GEAR] = [2, 0]
    sim.actions[:, car.A_ACCEL] = 1.0
    car.step_cars_serial(
        sim.state, sim.gear, sim.actions, sim.grip, sim.extra, sim.grade, sim.auto,
        sim.pa, 1e-6, 1,
    )  # fmt: skip
    ratio = p.gear_ratios[1] * p.final_drive
    r = p.tyre_radius_m
    drive = car._drivetrain(v, 2, 1.0, 1.0, p.to_array())[0]
    resist = (
        0.5 * p.air_density_kgm3 * p.drag_area_m2 * v * v + p.rolling_resistance * p.mass_kg * G
    )
    m_gear = p.mass_kg + (6.0 + 0.2 * ratio * ratio) / r**2
    m_neutral = p.mass_kg + 6.0 / r**2
    # the car in 2nd keeps the drive (no shift cut: the gear was already engaged)
    assert sim.state[0, car.ACCEL_X] == pytest.approx((drive - resist) / m_gear, rel=1e-6)
    assert sim.state[1, car.ACCEL_X] == pytest.approx(-resist / m_neutral, rel=1e-6)


def test_rpm_follows_wheel_spin_and_the_gearbox_upshifts() -> None:
    """Full throttle in 1st at 50 km/h on low grip: the rear wheels spin. With
    ``rpm_follows_wheel_spin`` the engine speed follows them (above the rolling speed's) and
    the automatic gearbox upshifts, as TORCS's rpm-driven SCR gearbox does; without it the
    engine speed is the rolling speed's and the car stays in 1st."""
    p = dataclasses.replace(P, rpm_follows_wheel_spin=True)
    v = 50.0 / 3.6
    rolling_rpm = v / P.tyre_radius_m * P.gear_ratios[0] * P.final_drive * 60.0 / (2 * math.pi)
    out = []
    for params in (P, p):
        sim = Sim(1, params=params, grip=0.3)
        sim.place(v)
        sim.actions[:, car.A_ACCEL] = 1.0
        sim.step()
        rpm_after_one = float(sim.state[0, car.RPM])
        gears = {int(sim.gear[0])}
        for _ in range(10):
            sim.step()
            gears.add(int(sim.gear[0]))
        out.append((rpm_after_one, gears))
    assert out[0][0] == pytest.approx(rolling_rpm, rel=0.02)
    assert out[0][1] == {1}
    assert out[1][0] > 1.3 * rolling_rpm
    assert 2 in out[1][1]
