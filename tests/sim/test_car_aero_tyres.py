"""The car model's TORCS-like parts against closed forms: downforce (cornering limit, braking,
top speed), the tyre curvature E, the skid gain, load sensitivity and rotating inertia. Every
one is off in the default car (``test_car.py`` covers that car)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from kerb.sim import car

from .test_car import DT, Sim, circle_control

BASE = car.CarParams()
G = BASE.gravity_mps2
L = BASE.wheelbase_m
# Downforce in the static weight split (50/50 here): the balance of the car stays as it is.
AERO = dataclasses.replace(BASE, lift_area_front_m2=1.2, lift_area_rear_m2=1.2)


def test_new_fields_default_to_off() -> None:
    p = BASE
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
            dataclasses.replace(BASE, **bad)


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
    ay = []
    for step in range(400):
        circle_control(sim, radius, v)
        sim.step()
        if step * DT > 2.0:
            s = sim.state
            e_max = np.maximum(e_max, np.abs(np.hypot(s[:, car.X], s[:, car.Y]) - radius))
            ay.append(s[:, car.ACCEL_Y].copy())
    assert e_max[0] < 1.0
    assert np.mean(np.array(ay)[-100:, 0]) == pytest.approx(v[0] ** 2 / radius, rel=0.03)
    assert v[0] ** 2 / radius > mu * G
    assert e_max[1] > 5.0


def test_downforce_on_one_axle_limits_the_other() -> None:
    """Downforce on the rear only: the front saturates first, ``a = D_f L / (lr m)``."""
    p = dataclasses.replace(BASE, lift_area_rear_m2=2.0)
    v = 50.0
    fz_f = BASE.mass_kg * G * BASE.cg_to_rear_m / L
    a_front = BASE.tyre_mu * fz_f * L / (BASE.cg_to_rear_m * BASE.mass_kg)
    assert car.max_lateral_accel_mps2(p, 1.0, v) == pytest.approx(a_front)
    assert car.downforce_n(p, v) == pytest.approx((0.0, 0.5 * 1.2 * 2.0 * v * v))


def test_braking_distance_with_downforce() -> None:
    v0 = 200.0 / 3.6
    sim = Sim(1, params=AERO)
    sim.place(v0)
    sim.actions[:, car.A_BRAKE] = 1.0
    for _ in range(400):
        sim.step()
    expected = car.closed_form_braking_distance_m(AERO, v0)
    assert sim.state[0, car.X] == pytest.approx(expected, rel=0.02)
    assert expected < 0.93 * car.closed_form_braking_distance_m(BASE, v0)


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
    assert v_top < car.closed_form_top_speed_mps(BASE) - 5.0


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
        BASE,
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
    p = dataclasses.replace(BASE, drag_area_m2=0.0)
    alpha = math.radians(30.0)
    plain = _slide_accel_y(p, 20.0, alpha)
    gained = _slide_accel_y(dataclasses.replace(p, tyre_skid_gain=0.3), 20.0, alpha)
    assert gained == pytest.approx(plain * (1.0 + 0.3 * math.sin(alpha)), rel=1e-9)


def test_rotating_inertia_adds_mass_in_gear() -> None:
    """Full throttle in 2nd: ``ax = (F_drive - resistances) / (m + (I_w + I_e ratio^2) / r^2)``;
    in neutral only the wheels' inertia remains."""
    p = dataclasses.replace(BASE, engine_inertia_kgm2=0.2, wheel_inertia_kgm2=6.0)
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
    resist = 0.5 * p.air_density_kgm3 * p.drag_area_m2 * v * v + p.rolling_resistance * p.mass_kg * G
    m_gear = p.mass_kg + (6.0 + 0.2 * ratio * ratio) / r**2
    m_neutral = p.mass_kg + 6.0 / r**2
    # the car in 2nd keeps the drive (no shift cut: the gear was already engaged)
    assert sim.state[0, car.ACCEL_X] == pytest.approx((drive - resist) / m_gear, rel=1e-6)
    assert sim.state[1, car.ACCEL_X] == pytest.approx(-resist / m_neutral, rel=1e-6)
