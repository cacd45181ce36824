"""Read a TORCS car (its XML merged over its category's, as TORCS does) into :class:`CarParams`.

TORCS 1.3.7 loads ``cars/<name>/<name>.xml`` and ``categories/<category>.xml`` (the category
named in the car's ``Car / category``) and merges them with ``GfParmMergeHandles``: every
parameter of either file is kept, a parameter in both takes the car's value, the intersection of
the two ``min``..``max`` ranges (a value without them has ``min = max = val``) and is clamped to
it; a string in both takes the car's value if the category lists it in its ``in`` set, else the
category's. :func:`read_torcs_car` does the same and :func:`car_params_from_torcs_xml` maps the
result onto kerb's car model the way TORCS's ``simuv2`` uses each value:

* **Body.** Mass = ``mass`` + ``initial fuel`` (1 kg/l; the tank starts with it); wheelbase
  from the axles' ``xpos``; the centre of gravity at ``front-rear weight repartition`` of the
  wheelbase from the rear axle; its height ``GC height`` plus the mean ``ride height`` (the
  contact patches' depth below it, the arm of TORCS's pitch moment); yaw inertia
  ``mass (width^2 + k^2 length^2) / 12`` with the body's size and ``mass repartition
  coefficient`` ``k`` (``car.cpp``).
* **Tyres** (``wheel.cpp``). Radius ``rim diameter / 2 + tire width * height-width ratio``;
  ``C = 2 - asin(dynamic friction) 2 / pi``, ``B = stiffness / C``, ``E = elasticity factor``;
  peak friction ``mu * (1 + 0.05 sin(-camber * 18))`` times the surface's friction
  (``surface_friction``; kerb's grip multiplier is 1 on the road); the skid factor of the skill
  level (TORCS's robots default to semi-pro: 0.3); load sensitivity ``lfMin = min(0.8, load
  factor min)``, ``lfMax = max(1.6, load factor max)``, reference load ``operating load``
  (default 1.2 x the static wheel load). Values are averaged over the wheels of an axle (B),
  or of the car (mu, C, E, radius): kerb has one tyre model per axle.
* **Aerodynamics** (``aero.cpp``). Body drag ``0.645 Cx A vx^2``, each wing's drag ``1.23 area
  sin(angle) vx^2`` and downforce 4 times that at the wing's ``xpos`` (shared between the axles
  by the lever rule), body downforce ``Clift vx^2 hm`` per axle with the ground-effect factor
  ``hm = 2 exp(-3 (1.5 sum of ride heights)^4)`` taken at the static ride heights; kerb's
  ``drag_area_m2`` and ``lift_area_*_m2`` are these over ``0.5 rho`` with TORCS's 1.23 kg/m^3.
* **Engine** (``engine.cpp``). The torque table up to the first point at or above the rev
  limiter (``revs limiter`` is kerb's redline, ``tickover`` its idle); engine braking
  ``brake coefficient * Tmax(rpm) * (rpm - tickover) / (revs maxi - tickover)`` is matched at
  the redline; ``fuel cons factor`` gives ``|Tq| rpm * factor * 1e-7`` litres per second.
* **Driveline** (``transmission.cpp``). Gear ratios 1..6 and ``r``, the rear differential's
  ratio as final drive, ``shift time``; TORCS 1.3.7 applies the gear and differential
  efficiencies to the rotating inertia only, not to the torque, so the driveline efficiency is
  1. Rotating inertia: the engine's, and the wheels', brake discs', axles' and differential's.
* **Brakes** (``brake.cpp``). Per wheel ``disk diameter / 2 * piston area * mu * pressure`` at
  the tyre radius, the front pressure ``max pressure * front-rear brake repartition``.
* **Steering.** ``steer lock``.
* **Engine speed.** TORCS's engine turns with the rear wheels, spin included (its rpm sensor,
  which the SCR client's gearbox reads, shows it): ``rpm_follows_wheel_spin``.

Only rear-wheel drive with 6 forward gears maps onto kerb's car (an error names anything else).
Bad input raises :class:`TorcsCarError` naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from kerb.errors import KerbError
from kerb.sim.car import N_GEARS, RAD_PER_S_TO_RPM, CarParams
from kerb.sim.torcs_xml import _num, _parse, torcs_data_dirs, unit_to_si
from kerb.sim.track import TrackError

KERB_CAR = "kerb"
"""The name of kerb's own car (:class:`CarParams` defaults) where a car is chosen by name."""
TORCS_AIR_DENSITY = 1.23
"""Air density [kg/m^3] of TORCS's wing forces (its body drag uses 0.645 = 1.29 / 2)."""
TORCS_GRAVITY = 9.80665
"""TORCS's gravitational acceleration [m/s^2]."""
SKID_FACTORS = {"rookie": 0.40, "amateur": 0.35, "semi-pro": 0.3, "pro": 0.0}
"""TORCS's ``simSkidFactor`` per driver skill level; a robot without one is semi-pro."""
DEFAULT_SURFACE_FRICTION = 1.2
"""Friction of TORCS's standard ``asphalt`` surfaces (``data/tracks/surfaces.xml``) [-]."""
DEFAULT_SURFACE_ROLLING = 0.001
"""Rolling-resistance coefficient of TORCS's standard ``asphalt`` surfaces [-]."""

_WHEELS = ("Front Right Wheel", "Front Left Wheel", "Rear Right Wheel", "Rear Left Wheel")
_BRAKES = ("Front Right Brake", "Front Left Brake", "Rear Right Brake", "Rear Left Brake")


class TorcsCarError(KerbError, ValueError):
    """A TORCS car file cannot be found, read or mapped; the message names the problem."""


@dataclass
class TorcsParams:
    """A TORCS parameter set: numbers in SI with their ``min``..``max`` range, strings with
    their ``in`` sets, keyed by (section path, name)."""

    label: str
    """The files it was read from, for error messages."""
    nums: dict[tuple[str, str], tuple[float, float, float]] = field(default_factory=dict)
    """(value, min, max) [SI] of every ``attnum``."""
    strs: dict[tuple[str, str], tuple[str, tuple[str, ...]]] = field(default_factory=dict)
    """(value, allowed values) of every ``attstr``."""
    bad: dict[tuple[str, str], str] = field(default_factory=dict)
    """Why an ``attnum`` could not be read (a unit kerb does not know, not a number): an error
    when it is asked for, as unused ones do not matter."""

    def num(self, section: str, name: str, default: float | None = None) -> float:
        """The value [SI] of ``section / name``; ``default`` when absent, an error when that is
        ``None`` too."""
        if (section, name) in self.bad:
            raise TorcsCarError(self.bad[(section, name)])
        if (section, name) in self.nums:
            return self.nums[(section, name)][0]
        if default is None:
            raise TorcsCarError(f"{self.label}: no {section!r} / {name!r}")
        return default

    def string(self, section: str, name: str, default: str) -> str:
        """The value of the ``attstr`` ``section / name``, ``default`` when absent."""
        return self.strs.get((section, name), (default, ()))[0]

    def sections(self, parent: str) -> list[str]:
        """The names of the direct sub-sections of ``parent`` holding any value (the category's
        first, then those only in the car)."""
        out: list[str] = []
        prefix = parent + "/"
        for sec, _ in (*self.nums, *self.strs):
            if sec.startswith(prefix):
                child = sec[len(prefix) :].split("/", 1)[0]
                if child not in out:
                    out.append(child)
        return out


def _read(path: Path) -> TorcsParams:
    """Every value of the TORCS parameter file ``path``."""
    try:
        root, path = _parse(path)
    except TrackError as exc:
        raise TorcsCarError(str(exc)) from None
    out = TorcsParams(str(path))

    def walk(elem: ET.Element, prefix: str) -> None:
        for child in elem:
            if child.tag != "section":
                continue
            sec = f"{prefix}{child.get('name', '')}"
            for attr in child:
                name = attr.get("name")
                if name is None:
                    continue
                if attr.tag == "attnum":
                    where = f"{path}: section {sec!r}"
                    try:
                        value = _num(child, name, None, where)
                        unit = attr.get("unit") or None
                        lo = unit_to_si(float(attr.get("min", "nan")), unit)
                        hi = unit_to_si(float(attr.get("max", "nan")), unit)
                    except TrackError as exc:
                        out.bad[(sec, name)] = str(exc)
                        continue
                    except ValueError:
                        out.bad[(sec, name)] = f"{where}: {name!r}: min or max is not a number"
                        continue
                    value = cast(float, value)
                    lo = value if math.isnan(lo) else lo
                    hi = value if math.isnan(hi) else hi
                    out.nums[(sec, name)] = (value, lo, hi)
                elif attr.tag == "attstr":
                    allowed = tuple(v.strip() for v in (attr.get("in") or "").split(",") if v)
                    out.strs[(sec, name)] = (attr.get("val", ""), allowed)
            walk(child, sec + "/")

    walk(root, "")
    return out


def merge_torcs_params(category: TorcsParams, car: TorcsParams) -> TorcsParams:
    """The car's parameters merged over its category's as TORCS's ``GfParmMergeHandles``
    (module docstring)."""
    out = TorcsParams(f"{car.label} (over {category.label})", dict(category.nums))
    out.bad = {**category.bad, **car.bad}
    for key, (value, lo, hi) in car.nums.items():
        out.bad.pop(key, None)
        if key in category.nums:
            _, lo_ref, hi_ref = category.nums[key]
            lo, hi = max(lo, lo_ref), min(hi, hi_ref)
            value = min(max(value, lo), hi) if lo <= hi else hi
        out.nums[key] = (value, lo, hi)
    out.strs = dict(category.strs)
    for key, (value, allowed) in car.strs.items():
        if key in category.strs:
            ref_value, ref_allowed = category.strs[key]
            value = value if value in ref_allowed else ref_value
        out.strs[key] = (value, allowed)
    return out


def find_torcs_car(name: str) -> Path | None:
    """``cars/<name>/<name>.xml`` of the first installed TORCS data directory that has it."""
    for data_dir in torcs_data_dirs():
        path = data_dir / "cars" / name / f"{name}.xml"
        if path.is_file():
            return path
    return None


def read_torcs_car(path_or_name: str | Path, category: str | Path | None = None) -> TorcsParams:
    """The merged parameters of a TORCS car: ``path_or_name`` is a car XML file, its directory,
    or the name of an installed car (``"car1-stock1"``). The category file is ``category`` when
    given, else ``categories/<Car/category>.xml`` of the car's data directory (none when the car
    names no category)."""
    path = Path(path_or_name)
    if not path.exists() and isinstance(path_or_name, str) and "/" not in path_or_name:
        found = find_torcs_car(path_or_name)
        if found is None:
            dirs = ", ".join(str(d) for d in torcs_data_dirs()) or "none"
            raise TorcsCarError(
                f"no TORCS car {path_or_name!r}: not a file, and not in the installed TORCS data "
                f"(looked in: {dirs})"
            )
        path = found
    car = _read(path)
    if category is None:
        name = car.string("Car", "category", "")
        if not name:
            return car
        cat_path = Path(car.label).parent.parent.parent / "categories" / f"{name}.xml"
        if not cat_path.is_file():
            raise TorcsCarError(f"{car.label}: its category file {cat_path} does not exist")
        category = cat_path
    return merge_torcs_params(_read(Path(category)), car)


def _rpm(rad_per_s: float) -> float:
    """Engine speed [rpm] of ``rad_per_s`` [rad/s], to 0.001 rpm (TORCS's unit table rounds the
    rpm factor to 9 digits: 9000 rpm reads back as 8999.99999)."""
    return round(rad_per_s * RAD_PER_S_TO_RPM, 3)


def _torque_table(tp: TorcsParams, redline: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(rpm, N m) of the torque table, up to the first point at or above ``redline`` [rpm]."""
    points = []
    for sec in sorted(tp.sections("Engine/data points"), key=lambda s: (len(s), s)):
        path = f"Engine/data points/{sec}"
        points.append((_rpm(tp.num(path, "rpm")), tp.num(path, "Tq")))
    kept: list[tuple[float, float]] = []
    for rpm, tq in points:
        kept.append((rpm, tq))
        if rpm >= redline:
            break
    if len(kept) < 2 or any(b[0] <= a[0] for a, b in zip(kept, kept[1:], strict=False)):
        raise TorcsCarError(f"{tp.label}: 'Engine / data points' needs 2 or more increasing rpm")
    return tuple(r for r, _ in kept), tuple(t for _, t in kept)


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    if x <= xs[0]:
        return ys[0]
    for k in range(1, len(xs)):
        if x <= xs[k]:
            return ys[k - 1] + (x - xs[k - 1]) / (xs[k] - xs[k - 1]) * (ys[k] - ys[k - 1])
    return ys[-1]


def car_params_from_torcs_xml(
    path_or_name: str | Path,
    *,
    category: str | Path | None = None,
    surface_friction: float = DEFAULT_SURFACE_FRICTION,
    surface_rolling: float = DEFAULT_SURFACE_ROLLING,
    skill: str = "semi-pro",
) -> CarParams:
    """kerb's :class:`CarParams` of a TORCS car (module docstring): ``path_or_name`` as
    :func:`read_torcs_car`; the road's ``surface_friction`` and ``surface_rolling`` resistance
    [-] (TORCS's are per track surface); the driver's ``skill`` level (its skid factor).
    kerb's own gearbox settings (launch, shift thresholds and hold) keep their defaults where
    they fit the engine."""
    if skill not in SKID_FACTORS:
        raise TorcsCarError(f"skill must be one of {', '.join(SKID_FACTORS)}, got {skill!r}")
    tp = read_torcs_car(path_or_name, category)
    label = tp.label
    if tp.string("Drivetrain", "type", "RWD") != "RWD":
        raise TorcsCarError(f"{label}: only rear-wheel drive (RWD) maps onto kerb's car")
    g = TORCS_GRAVITY
    body_mass = tp.num("Car", "mass", 1500.0)
    fuel = min(tp.num("Car", "initial fuel", 80.0), tp.num("Car", "fuel tank", 80.0))
    gcfr = tp.num("Car", "front-rear weight repartition", 0.5)
    x_front = tp.num("Front Axle", "xpos")
    x_rear = tp.num("Rear Axle", "xpos")
    wheelbase = x_front - x_rear
    if not wheelbase > 0.0:
        raise TorcsCarError(f"{label}: the front axle must lie ahead of the rear axle")
    body_len = tp.num("Car", "body length", 4.7)
    body_width = tp.num("Car", "body width", 1.9)
    k_centre = tp.num("Car", "mass repartition coefficient", 1.0)
    yaw_inertia = body_mass * (body_width**2 + k_centre**2 * body_len**2) / 12.0

    # Tyres, per wheel: (radius, mu with camber, C, B, E, ride height, load factors, op load).
    weight0 = [
        body_mass * g * gcfr / 2.0,
        body_mass * g * gcfr / 2.0,
        body_mass * g * (1.0 - gcfr) / 2.0,
        body_mass * g * (1.0 - gcfr) / 2.0,
    ]
    wheels = []
    for sec, w0 in zip(_WHEELS, weight0, strict=True):
        radius = tp.num(sec, "rim diameter", 0.33) / 2.0 + tp.num(
            sec, "tire width", 0.145
        ) * tp.num(sec, "tire height-width ratio", 0.75)
        camber = tp.num(sec, "camber", 0.0)
        mu = tp.num(sec, "mu", 1.0) * (1.0 + 0.05 * math.sin(-camber * 18.0))
        r_factor = min(max(tp.num(sec, "dynamic friction", 0.8), 0.1), 1.0)
        c_shape = 2.0 - math.asin(r_factor) * 2.0 / math.pi
        b_shape = tp.num(sec, "stiffness", 30.0) / c_shape
        e_shape = min(tp.num(sec, "elasticity factor", 0.7), 1.0)
        wheels.append(
            {
                "radius": radius,
                "mu": mu,
                "c": c_shape,
                "b": b_shape,
                "e": e_shape,
                "ride": tp.num(sec, "ride height", 0.2),
                "lf_min": min(0.8, tp.num(sec, "load factor min", 0.8)),
                "lf_max": max(1.6, tp.num(sec, "load factor max", 1.6)),
                "op_load": tp.num(sec, "operating load", w0 * 1.2),
                "inertia": tp.num(sec, "inertia", 1.5),
            }
        )

    def mean(key: str, idx: tuple[int, ...] = (0, 1, 2, 3)) -> float:
        return sum(wheels[i][key] for i in idx) / len(idx)

    tyre_radius = mean("radius")
    e_shape = mean("e")
    if not e_shape < 1.0:
        raise TorcsCarError(f"{label}: elasticity factor 1 (kerb's tyre curve needs E < 1)")
    ride = [w["ride"] for w in wheels]

    # Brakes.
    max_pressure = tp.num("Brake System", "max pressure", 1.0e6)
    rep = tp.num("Brake System", "front-rear brake repartition", 0.5)
    brake_n = []
    brake_inertia = 0.0
    for i, sec in enumerate(_BRAKES):
        coeff = (
            tp.num(sec, "disk diameter", 0.2)
            * 0.5
            * tp.num(sec, "piston area", 0.002)
            * tp.num(sec, "mu", 0.30)
        )
        pressure = max_pressure * (rep if i < 2 else 1.0 - rep)
        brake_n.append(coeff * pressure / wheels[i]["radius"])
        brake_inertia += tp.num(sec, "inertia", 0.13)
    brake_total = sum(brake_n)

    # Aerodynamics: drag and downforce per (m/s)^2, then over 0.5 rho.
    hm = 2.0 * math.exp(-3.0 * (1.5 * sum(ride)) ** 4)
    drag_k = 0.645 * tp.num("Aerodynamics", "Cx", 0.4) * tp.num("Aerodynamics", "front area", 2.5)
    lift_f = tp.num("Aerodynamics", "front Clift", 0.0) * hm
    lift_r = tp.num("Aerodynamics", "rear Clift", 0.0) * hm
    for sec in ("Front Wing", "Rear Wing"):
        kx = TORCS_AIR_DENSITY * tp.num(sec, "area", 0.0) * math.sin(tp.num(sec, "angle", 0.0))
        drag_k += kx
        x_wing = tp.num(sec, "xpos", 0.0)
        lift_f += 4.0 * kx * (x_wing - x_rear) / wheelbase
        lift_r += 4.0 * kx * (x_front - x_wing) / wheelbase
    if lift_f < 0.0 or lift_r < 0.0:
        raise TorcsCarError(f"{label}: net aerodynamic lift on an axle (kerb models downforce)")
    q = 0.5 * TORCS_AIR_DENSITY

    # Engine.
    redline = _rpm(tp.num("Engine", "revs limiter", 800.0))
    revs_max = _rpm(tp.num("Engine", "revs maxi", 1000.0))
    idle = _rpm(tp.num("Engine", "tickover", 150.0))
    if not 0.0 < idle < redline <= revs_max:
        raise TorcsCarError(f"{label}: needs 0 < tickover < revs limiter <= revs maxi")
    curve_rpm, curve_nm = _torque_table(tp, redline)
    engine_brake = (
        tp.num("Engine", "brake coefficient", 0.33)
        * _interp(redline, curve_rpm, curve_nm)
        * (redline - idle)
        / (revs_max - idle)
    )

    # Driveline.
    ratios = []
    for gear in range(1, N_GEARS + 1):
        ratio = tp.num(f"Gearbox/gears/{gear}", "ratio", 0.0)
        if not ratio > 0.0:
            raise TorcsCarError(f"{label}: kerb's car needs {N_GEARS} forward gears, gear {gear}")
        ratios.append(ratio)
    if tp.num(f"Gearbox/gears/{N_GEARS + 1}", "ratio", 0.0) != 0.0:
        raise TorcsCarError(f"{label}: more than {N_GEARS} forward gears")
    reverse = abs(tp.num("Gearbox/gears/r", "ratio"))
    final_drive = tp.num("Rear Differential", "ratio", 1.0)
    wheel_inertia = (
        sum(w["inertia"] for w in wheels)
        + brake_inertia
        + tp.num("Front Axle", "inertia", 0.15)
        + tp.num("Rear Axle", "inertia", 0.15)
        + tp.num("Rear Differential", "inertia", 0.1) * final_drive**2
    )

    defaults = CarParams()
    band = defaults.limiter_band_rpm
    launch = defaults.launch_rpm if idle < defaults.launch_rpm < redline else 0.5 * (idle + redline)
    upshift = min(defaults.upshift_rpm, redline - band)
    downshift = (
        defaults.downshift_rpm if defaults.downshift_rpm < upshift else 0.5 * (idle + upshift)
    )
    try:
        return dataclasses.replace(
            defaults,
            mass_kg=body_mass + fuel,
            yaw_inertia_kgm2=yaw_inertia,
            wheelbase_m=wheelbase,
            cg_to_front_m=(1.0 - gcfr) * wheelbase,
            cg_height_m=tp.num("Car", "GC height", 0.5) + sum(ride) / 4.0,
            track_width_m=_track_width(tp),
            length_m=tp.num("Car", "overall length", body_len),
            width_m=tp.num("Car", "overall width", body_width),
            tyre_radius_m=tyre_radius,
            tyre_mu=mean("mu") * surface_friction,
            tyre_b_front=mean("b", (0, 1)),
            tyre_b_rear=mean("b", (2, 3)),
            tyre_c=mean("c"),
            tyre_e=e_shape,
            tyre_skid_gain=SKID_FACTORS[skill],
            tyre_load_factor_min=mean("lf_min"),
            tyre_load_factor_max=mean("lf_max"),
            tyre_ref_load_front_n=wheels[0]["op_load"] + wheels[1]["op_load"],
            tyre_ref_load_rear_n=wheels[2]["op_load"] + wheels[3]["op_load"],
            steer_lock_rad=tp.num("Steer", "steer lock", 0.43),
            brake_force_max_n=brake_total,
            brake_front_bias=(brake_n[0] + brake_n[1]) / brake_total if brake_total else 0.5,
            drag_area_m2=drag_k / q,
            lift_area_front_m2=lift_f / q,
            lift_area_rear_m2=lift_r / q,
            air_density_kgm3=TORCS_AIR_DENSITY,
            rolling_resistance=surface_rolling,
            idle_rpm=idle,
            launch_rpm=launch,
            redline_rpm=redline,
            torque_curve_rpm=curve_rpm,
            torque_curve_nm=curve_nm,
            engine_brake_nm=engine_brake,
            gear_ratios=tuple(ratios),
            reverse_ratio=reverse,
            final_drive=final_drive,
            driveline_efficiency=1.0,
            engine_inertia_kgm2=tp.num("Engine", "inertia", 0.2423),
            wheel_inertia_kgm2=wheel_inertia,
            shift_time_s=tp.num("Gearbox", "shift time", 0.2),
            rpm_follows_wheel_spin=True,
            upshift_rpm=upshift,
            downshift_rpm=downshift,
            fuel_tank_l=fuel,
            fuel_l_per_kwh=tp.num("Engine", "fuel cons factor", 0.0622) * 1.0e-7 * 3.6e6,
            gravity_mps2=TORCS_GRAVITY,
        )
    except ValueError as exc:
        raise TorcsCarError(f"{label}: {exc}") from None


BUILTIN_CARS_DIR = Path(__file__).with_name("cars")
"""Snapshots of TORCS cars as kerb maps them (``<name>.json``, :func:`car_snapshot`), used
where TORCS's data is not installed."""


def car_snapshot(params: CarParams, source: str) -> dict[str, Any]:
    """``params`` as a JSON-ready document, with where they came from."""
    return {"source": source, "params": dataclasses.asdict(params)}


def car_from_snapshot(doc: Mapping[str, Any], label: str) -> CarParams:
    """The :class:`CarParams` of a :func:`car_snapshot` document (unknown fields are an error)."""
    params = doc.get("params")
    if not isinstance(params, Mapping):
        raise TorcsCarError(f"{label}: no 'params' mapping")
    names = {f.name for f in dataclasses.fields(CarParams)}
    unknown = sorted(set(params) - names)
    if unknown:
        raise TorcsCarError(f"{label}: unknown car parameters {', '.join(unknown)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}
    try:
        return CarParams(**values)
    except (TypeError, ValueError) as exc:
        raise TorcsCarError(f"{label}: {exc}") from None


def builtin_car(name: str) -> CarParams | None:
    """kerb's snapshot of the TORCS car ``name`` (``cars/<name>.json``), None without one."""
    path = BUILTIN_CARS_DIR / f"{name}.json"
    if not path.is_file():
        return None
    return car_from_snapshot(json.loads(path.read_text()), str(path))


def resolve_car(spec: str | Path) -> CarParams:
    """The car named ``spec``: :data:`KERB_CAR` is kerb's own (``CarParams()``), anything else
    a TORCS car name or XML path (:func:`car_params_from_torcs_xml`, its defaults). A car name
    that the installed TORCS data lacks (or without TORCS data at all) falls back on kerb's
    snapshot of that car (:func:`builtin_car`: car1-stock1, mapped from Debian's torcs-data
    1.3.7), the same parameters."""
    if str(spec) == KERB_CAR:
        return CarParams()
    name = str(spec)
    if (
        isinstance(spec, str)
        and "/" not in name
        and not Path(name).exists()
        and find_torcs_car(name) is None
    ):
        snapshot = builtin_car(name)
        if snapshot is not None:
            return snapshot
    return car_params_from_torcs_xml(spec)


def _track_width(tp: TorcsParams) -> float:
    """Mean distance [m] between the left and right wheels of both axles."""
    ys = [tp.num(sec, "ypos", 0.0) for sec in _WHEELS]
    return abs(ys[1] - ys[0] + ys[3] - ys[2]) / 2.0
