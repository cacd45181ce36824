"""Reading TORCS car XML into CarParams: the category merge, the mapping checked by hand on a
small inline car, the errors, and the installed car1-stock1 (skipped without torcs-data)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from kerb.sim import car, torcs_car
from kerb.sim.torcs_car import (
    TorcsCarError,
    builtin_car,
    car_from_snapshot,
    car_params_from_torcs_xml,
    car_snapshot,
    find_torcs_car,
    read_torcs_car,
    resolve_car,
)

CATEGORY = """<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE params SYSTEM "../../../../src/libs/tgf/params.dtd">
<params name="testcat" type="template">
  <section name="Car">
    <attnum name="mass" unit="kg" min="900" max="1000" val="950"/>
    <attnum name="GC height" unit="m" min="0.1" max="0.3" val="0.25"/>
  </section>
  <section name="Drivetrain"><attstr name="type" val="RWD"/></section>
  <section name="Rear Differential">
    <attstr name="type" in="FREE,SPOOL" val="FREE"/>
    <attnum name="inertia" unit="kg.m2" val="0.05"/>
  </section>
  <section name="Engine">
    <attnum name="inertia" unit="kg.m2" val="0.25"/>
    <section name="data points">
      <section name="4"><attnum name="rpm" unit="rpm" val="9000"/>
        <attnum name="Tq" unit="N.m" val="250"/></section>
      <section name="5"><attnum name="rpm" unit="rpm" val="12000"/>
        <attnum name="Tq" unit="N.m" val="999"/></section>
    </section>
  </section>
  <section name="Front Right Brake">
    <attnum name="piston area" unit="cm2" val="50"/><attnum name="mu" val="0.4"/>
    <attnum name="inertia" unit="kg.m2" val="0.1"/>
  </section>
  <section name="Front Left Brake">
    <attnum name="piston area" unit="cm2" val="50"/><attnum name="mu" val="0.4"/>
    <attnum name="inertia" unit="kg.m2" val="0.1"/>
  </section>
  <section name="Rear Right Brake">
    <attnum name="piston area" unit="cm2" val="40"/><attnum name="mu" val="0.4"/>
    <attnum name="inertia" unit="kg.m2" val="0.1"/>
  </section>
  <section name="Rear Left Brake">
    <attnum name="piston area" unit="cm2" val="40"/><attnum name="mu" val="0.4"/>
    <attnum name="inertia" unit="kg.m2" val="0.1"/>
  </section>
</params>
"""

WHEEL = """
  <section name="{name}">
    <attnum name="ypos" unit="m" val="{y}"/>
    <attnum name="rim diameter" unit="in" val="16"/>
    <attnum name="tire width" unit="mm" val="250"/>
    <attnum name="tire height-width ratio" val="0.4"/>
    <attnum name="inertia" unit="kg.m2" val="1.0"/>
    <attnum name="ride height" unit="mm" val="{ride}"/>
    <attnum name="camber" unit="deg" val="{camber}"/>
    <attnum name="stiffness" val="{stiff}"/>
    <attnum name="dynamic friction" unit="%" val="80"/>
    <attnum name="elasticity factor" val="0.5"/>
    <attnum name="mu" val="1.5"/>
  </section>"""

CAR = (
    """<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE params SYSTEM "../../../../src/libs/tgf/params.dtd">
<params name="testcar" type="template">
  <section name="Car">
    <attstr name="category" val="testcat"/>
    <attnum name="body length" unit="m" val="4.0"/>
    <attnum name="body width" unit="m" val="1.8"/>
    <attnum name="GC height" unit="m" val="0.4"/>
    <attnum name="mass" unit="kg" val="1200"/>
    <attnum name="front-rear weight repartition" val="0.45"/>
    <attnum name="mass repartition coefficient" val="0.9"/>
    <attnum name="fuel tank" unit="l" val="50"/>
    <attnum name="initial fuel" unit="l" val="40"/>
  </section>
  <section name="Aerodynamics">
    <attnum name="Cx" val="0.3"/>
    <attnum name="front area" unit="m2" val="2.0"/>
    <attnum name="front Clift" val="0.2"/>
    <attnum name="rear Clift" val="0.4"/>
  </section>
  <section name="Front Wing">
    <attnum name="area" unit="m2" val="0.2"/>
    <attnum name="angle" unit="deg" val="10"/>
    <attnum name="xpos" unit="m" val="1.8"/>
  </section>
  <section name="Rear Wing">
    <attnum name="area" unit="m2" val="0.3"/>
    <attnum name="angle" unit="deg" val="20"/>
    <attnum name="xpos" unit="m" val="-1.9"/>
  </section>
  <section name="Engine">
    <attnum name="revs maxi" unit="rpm" val="10000"/>
    <attnum name="revs limiter" unit="rpm" val="8000"/>
    <attnum name="tickover" unit="rpm" val="1000"/>
    <attnum name="fuel cons factor" val="1.1"/>
    <attnum name="brake coefficient" val="0.25"/>
    <section name="data points">
      <section name="1"><attnum name="rpm" unit="rpm" val="0"/>
        <attnum name="Tq" unit="N.m" val="100"/></section>
      <section name="2"><attnum name="rpm" unit="rpm" val="4000"/>
        <attnum name="Tq" unit="N.m" val="300"/></section>
      <section name="3"><attnum name="rpm" unit="rpm" val="7000"/>
        <attnum name="Tq" unit="N.m" val="280"/></section>
    </section>
  </section>
  <section name="Gearbox">
    <attnum name="shift time" unit="s" val="0.15"/>
    <section name="gears">
      <section name="r"><attnum name="ratio" val="-3.5"/></section>
      <section name="1"><attnum name="ratio" val="3.5"/></section>
      <section name="2"><attnum name="ratio" val="2.4"/></section>
      <section name="3"><attnum name="ratio" val="1.8"/></section>
      <section name="4"><attnum name="ratio" val="1.4"/></section>
      <section name="5"><attnum name="ratio" val="1.1"/></section>
      <section name="6"><attnum name="ratio" val="0.9"/></section>
    </section>
  </section>
  <section name="Steer"><attnum name="steer lock" unit="deg" val="20"/></section>
  <section name="Drivetrain"><attstr name="type" val="RWD"/></section>
  <section name="Rear Differential">
    <attstr name="type" val="LIMITED SLIP"/>
    <attnum name="ratio" val="4.0"/>
  </section>
  <section name="Brake System">
    <attnum name="front-rear brake repartition" val="0.6"/>
    <attnum name="max pressure" unit="kPa" val="20000"/>
  </section>
  <section name="Front Axle">
    <attnum name="xpos" unit="m" val="1.3"/><attnum name="inertia" unit="kg.m2" val="0.01"/>
  </section>
  <section name="Rear Axle">
    <attnum name="xpos" unit="m" val="-1.2"/><attnum name="inertia" unit="kg.m2" val="0.02"/>
  </section>"""
    + WHEEL.format(name="Front Right Wheel", y=-0.8, ride=80, camber=-2, stiff=18)
    + WHEEL.format(name="Front Left Wheel", y=0.8, ride=80, camber=-2, stiff=18)
    + WHEEL.format(name="Rear Right Wheel", y=-0.78, ride=100, camber=-1, stiff=22)
    + WHEEL.format(name="Rear Left Wheel", y=0.78, ride=100, camber=-1, stiff=22)
    + """
  <section name="Front Right Brake"><attnum name="disk diameter" unit="mm" val="300"/></section>
  <section name="Front Left Brake"><attnum name="disk diameter" unit="mm" val="300"/></section>
  <section name="Rear Right Brake"><attnum name="disk diameter" unit="mm" val="250"/></section>
  <section name="Rear Left Brake"><attnum name="disk diameter" unit="mm" val="250"/></section>
</params>
"""
)


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    """A TORCS data directory with the inline car and its category."""
    (tmp_path / "cars" / "testcar").mkdir(parents=True)
    (tmp_path / "categories").mkdir()
    (tmp_path / "cars" / "testcar" / "testcar.xml").write_text(CAR)
    (tmp_path / "categories" / "testcat.xml").write_text(CATEGORY)
    return tmp_path


def test_merge_follows_torcs(data_dir: Path) -> None:
    tp = read_torcs_car(data_dir / "cars" / "testcar")
    # the car's mass 1200 is clamped into the category's 900..1000
    assert tp.num("Car", "mass") == 1000.0
    # GC height 0.4 (no range of its own: 0.4..0.4) against 0.1..0.3 -> the max, 0.3
    assert tp.num("Car", "GC height") == pytest.approx(0.3)
    # a string the category does not allow takes the category's value
    assert tp.string("Rear Differential", "type", "") == "FREE"
    # values only in the category are kept, units converted
    assert tp.num("Front Right Brake", "piston area") == pytest.approx(50e-4)
    assert tp.num("Engine", "inertia") == 0.25
    assert sorted(tp.sections("Engine/data points"), key=int) == ["1", "2", "3", "4", "5"]


def test_mapping_by_hand(data_dir: Path) -> None:
    p = car_params_from_torcs_xml(data_dir / "cars" / "testcar" / "testcar.xml")
    g = 9.80665
    wb = 1.3 + 1.2
    assert p.mass_kg == pytest.approx(1000.0 + 40.0)
    assert p.fuel_tank_l == 40.0
    assert p.wheelbase_m == pytest.approx(wb)
    assert p.cg_to_front_m == pytest.approx(0.55 * wb)
    assert p.cg_height_m == pytest.approx(0.3 + 0.09)
    assert p.yaw_inertia_kgm2 == pytest.approx(1000.0 * (1.8**2 + 0.81 * 4.0**2) / 12.0)
    assert p.track_width_m == pytest.approx(1.58)
    radius = 16 * 0.0254 / 2 + 0.25 * 0.4
    assert p.tyre_radius_m == pytest.approx(radius)
    c_shape = 2.0 - math.asin(0.8) * 2.0 / math.pi
    assert p.tyre_c == pytest.approx(c_shape)
    assert p.tyre_b_front == pytest.approx(18.0 / c_shape)
    assert p.tyre_b_rear == pytest.approx(22.0 / c_shape)
    assert p.tyre_e == 0.5
    camber_f = 1.0 + 0.05 * math.sin(math.radians(2.0) * 18.0)
    camber_r = 1.0 + 0.05 * math.sin(math.radians(1.0) * 18.0)
    assert p.tyre_mu == pytest.approx(1.5 * (camber_f + camber_r) / 2.0 * 1.2)
    assert p.tyre_skid_gain == 0.3
    assert (p.tyre_load_factor_min, p.tyre_load_factor_max) == (0.8, 1.6)
    assert p.tyre_ref_load_front_n == pytest.approx(1.2 * 1000.0 * g * 0.45)
    assert p.tyre_ref_load_rear_n == pytest.approx(1.2 * 1000.0 * g * 0.55)
    assert p.steer_lock_rad == pytest.approx(math.radians(20.0))
    front = 2 * 0.30 * 0.5 * 50e-4 * 0.4 * 20e6 * 0.6 / radius
    rear = 2 * 0.25 * 0.5 * 40e-4 * 0.4 * 20e6 * 0.4 / radius
    assert p.brake_force_max_n == pytest.approx(front + rear)
    assert p.brake_front_bias == pytest.approx(front / (front + rear))
    kx_f = 1.23 * 0.2 * math.sin(math.radians(10.0))
    kx_r = 1.23 * 0.3 * math.sin(math.radians(20.0))
    q = 0.5 * 1.23
    assert p.air_density_kgm3 == 1.23
    assert p.drag_area_m2 == pytest.approx((0.645 * 0.3 * 2.0 + kx_f + kx_r) / q)
    hm = 2.0 * math.exp(-3.0 * (1.5 * 0.36) ** 4)
    lift_f = 0.2 * hm + 4 * kx_f * (1.8 + 1.2) / wb + 4 * kx_r * (-1.9 + 1.2) / wb
    lift_r = 0.4 * hm + 4 * kx_f * (1.3 - 1.8) / wb + 4 * kx_r * (1.3 + 1.9) / wb
    assert p.lift_area_front_m2 == pytest.approx(lift_f / q)
    assert p.lift_area_rear_m2 == pytest.approx(lift_r / q)
    assert (p.idle_rpm, p.redline_rpm) == (1000.0, 8000.0)
    # the table up to the first point at or above the limiter (the category's 9000 rpm one)
    assert p.torque_curve_rpm == (0.0, 4000.0, 7000.0, 9000.0)
    assert p.torque_curve_nm == (100.0, 300.0, 280.0, 250.0)
    tq_8000 = 280.0 + (250.0 - 280.0) / 2.0
    assert p.engine_brake_nm == pytest.approx(0.25 * tq_8000 * 7000.0 / 9000.0)
    assert p.gear_ratios == (3.5, 2.4, 1.8, 1.4, 1.1, 0.9)
    assert p.reverse_ratio == 3.5
    assert p.final_drive == 4.0
    assert p.driveline_efficiency == 1.0
    assert p.shift_time_s == 0.15
    assert p.engine_inertia_kgm2 == 0.25
    assert p.wheel_inertia_kgm2 == pytest.approx(4 * 1.0 + 4 * 0.1 + 0.01 + 0.02 + 0.05 * 16.0)
    assert p.fuel_l_per_kwh == pytest.approx(1.1 * 0.36)
    assert p.rolling_resistance == 0.001
    assert p.rpm_follows_wheel_spin
    assert p.gravity_mps2 == g
    # kerb's own gearbox thresholds stay (they fit the engine)
    assert (p.upshift_rpm, p.downshift_rpm, p.launch_rpm) == (7850.0, 5000.0, 4000.0)
    assert car.closed_form_top_speed_mps(p) > 0.0


def test_options_surface_and_skill(data_dir: Path) -> None:
    path = data_dir / "cars" / "testcar"
    base = car_params_from_torcs_xml(path)
    p = car_params_from_torcs_xml(path, surface_friction=1.0, surface_rolling=0.02, skill="pro")
    assert p.tyre_mu == pytest.approx(base.tyre_mu / 1.2)
    assert (p.rolling_resistance, p.tyre_skid_gain) == (0.02, 0.0)
    with pytest.raises(TorcsCarError, match="skill"):
        car_params_from_torcs_xml(path, skill="expert")


def test_errors_name_the_problem(data_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(TorcsCarError, match="no such file"):
        car_params_from_torcs_xml(tmp_path / "nowhere.xml")
    with pytest.raises(TorcsCarError, match="no TORCS car 'no-such-car'"):
        car_params_from_torcs_xml("no-such-car")
    car_xml = data_dir / "cars" / "testcar" / "testcar.xml"
    car_xml.write_text(CAR.replace('<attnum name="xpos" unit="m" val="1.3"/>', ""))
    with pytest.raises(TorcsCarError, match="'Front Axle' / 'xpos'"):
        car_params_from_torcs_xml(car_xml)
    car_xml.write_text(CAR.replace('val="RWD"', 'val="FWD"'))
    (data_dir / "categories" / "testcat.xml").write_text(
        CATEGORY.replace('val="RWD"', 'in="RWD,FWD" val="RWD"')
    )
    with pytest.raises(TorcsCarError, match="rear-wheel drive"):
        car_params_from_torcs_xml(car_xml)
    car_xml.write_text(CAR.replace('val="testcat"', 'val="nocat"'))
    with pytest.raises(TorcsCarError, match="category file"):
        car_params_from_torcs_xml(car_xml)
    car_xml.write_text(CAR.replace("<params", "<broken"))
    with pytest.raises(TorcsCarError, match="well-formed"):
        car_params_from_torcs_xml(car_xml)
    car_xml.write_text(CAR.replace('unit="rpm" val="8000"', 'unit="furlong" val="8000"'))
    with pytest.raises(TorcsCarError, match="unknown unit"):
        car_params_from_torcs_xml(car_xml)


def test_resolve_car() -> None:
    assert resolve_car("kerb") == car.CarParams()


def test_installed_car1_stock1() -> None:
    if find_torcs_car("car1-stock1") is None:
        pytest.skip("torcs-data is not installed")
    p = resolve_car("car1-stock1")
    assert p.mass_kg == 1550.0 + 60.0
    assert p.wheelbase_m == pytest.approx(1.602 + 1.198)
    assert p.gear_ratios == (3.82, 2.15, 1.56, 1.21, 0.97, 0.8)
    assert (p.final_drive, p.redline_rpm, p.idle_rpm) == (4.5, 9000.0, 1500.0)
    assert max(p.torque_curve_nm) == 710.0
    assert p.tyre_radius_m == pytest.approx(15 * 0.0254 / 2 + 0.304 * 0.54)
    assert p.steer_lock_rad == pytest.approx(car.STEER_LOCK_RAD, abs=1e-3)
    # drag-limited top speed beyond the kerb car's (TORCS reaches 283 km/h on forza's straight)
    assert car.closed_form_top_speed_mps(p) * 3.6 > 300.0
    assert car.max_lateral_accel_mps2(p, 1.0, 60.0) > car.max_lateral_accel_mps2(p, 1.0, 0.0)


def test_builtin_snapshot_is_the_installed_mapping() -> None:
    """kerb's car1-stock1 snapshot holds what the mapping of the installed TORCS data gives."""
    if find_torcs_car("car1-stock1") is None:
        pytest.skip("torcs-data is not installed")
    assert builtin_car("car1-stock1") == car_params_from_torcs_xml("car1-stock1")


def test_without_torcs_data_the_snapshot_stands_in(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torcs_car, "find_torcs_car", lambda name: None)
    p = resolve_car("car1-stock1")
    assert p == builtin_car("car1-stock1")
    assert p.mass_kg == 1610.0 and p.gear_ratios == (3.82, 2.15, 1.56, 1.21, 0.97, 0.8)
    with pytest.raises(TorcsCarError, match="no TORCS car 'car9-none'"):
        resolve_car("car9-none")


def test_snapshot_round_trip_and_errors() -> None:
    p = car.CarParams(mass_kg=1234.0, gear_ratios=(3.0, 2.0, 1.5, 1.2, 1.0, 0.9))
    assert car_from_snapshot(car_snapshot(p, "test"), "x") == p
    with pytest.raises(TorcsCarError, match="unknown car parameters wings"):
        car_from_snapshot({"params": {"wings": 2}}, "x")
    with pytest.raises(TorcsCarError, match="no 'params'"):
        car_from_snapshot({}, "x")
    with pytest.raises(TorcsCarError, match="x: "):
        car_from_snapshot({"params": {"mass_kg": -5.0}}, "x")
