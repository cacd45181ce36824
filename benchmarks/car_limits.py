"""Top speed, 0-100 km/h time and braking distance of kerb's car model, simulated and closed form.

The car of :mod:`kerb.sim.car` (default :class:`~kerb.sim.car.CarParams`, near TORCS's
``car1-stock1``) alone on a flat, straight, infinite road (the car kernel itself, no track), at
the simulator's 50 Hz with 10 physics sub-steps:

- full throttle from rest in the automatic gearbox for ``--seconds`` (default 120 s): the speed
  it settles at, the gears it went through and the time to 100 km/h, against
  :func:`~kerb.sim.car.closed_form_top_speed_mps` (drive force = drag + rolling resistance);
- full brake from 100 km/h on tarmac (grip 1) and at grip 0.6: the distance to a stop, against
  :func:`~kerb.sim.car.closed_form_braking_distance_m`.

The same checks, with tolerances, are tests (``tests/sim/test_car.py``); this script writes the
numbers the README quotes. Run: ``.venv/bin/python benchmarks/car_limits.py``; writes
``benchmarks/results/car_limits.json`` (with ``provenance``). A few seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from kerb.apps.provenance import finish, provenance
from kerb.fileio import atomic_write_text
from kerb.sim import car

DT = 0.02
SUBSTEPS = 10


def _cars(n: int, params: car.CarParams, grip: float) -> dict:
    state, gear = car.make_state(n, params)
    return {
        "state": state,
        "gear": gear,
        "actions": np.zeros((n, car.N_ACTION)),
        "grip": np.full(n, grip),
        "extra": np.zeros(n),
        "grade": np.zeros(n),
        "auto": np.ones(n, dtype=np.bool_),
        "pa": params.to_array(),
    }


def _step(c: dict) -> None:
    car.step_cars_serial(
        c["state"], c["gear"], c["actions"], c["grip"], c["extra"], c["grade"], c["auto"],
        c["pa"],
        DT, SUBSTEPS,
    )  # fmt: skip


def top_speed(params: car.CarParams, seconds: float) -> dict:
    c = _cars(1, params, 1.0)
    c["actions"][:, car.A_ACCEL] = 1.0
    gears = [int(c["gear"][0])]
    t_100 = None
    steps = int(round(seconds / DT))
    for k in range(steps):
        _step(c)
        if int(c["gear"][0]) != gears[-1]:
            gears.append(int(c["gear"][0]))
        if t_100 is None and c["state"][0, car.VX] >= 100.0 / 3.6:
            t_100 = (k + 1) * DT
    v = float(c["state"][0, car.VX])
    closed = car.closed_form_top_speed_mps(params)
    return {
        "seconds_full_throttle": seconds,
        "simulated_kmh": round(v * 3.6, 3),
        "closed_form_kmh": round(closed * 3.6, 3),
        "relative_difference": float(v / closed - 1.0),
        "rpm_at_end": round(float(c["state"][0, car.RPM]), 1),
        "gears": gears,
        "time_0_100_kmh_s": t_100,
    }


def braking(params: car.CarParams, grip: float, v0_kmh: float = 100.0) -> dict:
    v0 = v0_kmh / 3.6
    c = _cars(1, params, grip)
    car.place_cars(c["state"], c["gear"], np.arange(1), 0.0, 0.0, 0.0, v0, params=params)
    c["actions"][:, car.A_BRAKE] = 1.0
    t_stop = None
    for k in range(1000):
        _step(c)
        if c["state"][0, car.VX] < 1e-3:
            t_stop = (k + 1) * DT
            break
    d = float(c["state"][0, car.X])
    closed = car.closed_form_braking_distance_m(params, v0, grip)
    return {
        "from_kmh": v0_kmh,
        "grip": grip,
        "simulated_m": round(d, 3),
        "closed_form_m": round(closed, 3),
        "relative_difference": d / closed - 1.0,
        "time_to_stop_s": t_stop,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", default="car_limits.json")
    args = parser.parse_args()
    prov = provenance()
    params = car.CarParams()
    result = {
        "car": "kerb.sim.car.CarParams() defaults",
        "dt_s": DT,
        "substeps": SUBSTEPS,
        "params": {
            k: v
            for k, v in dataclasses.asdict(params).items()
            if k
            in (
                "mass_kg",
                "tyre_mu",
                "drag_area_m2",
                "rolling_resistance",
                "gear_ratios",
                "final_drive",
                "redline_rpm",
                "brake_force_max_n",
                "brake_front_bias",
            )
        },  # fmt: skip
        "peak_torque_nm": max(params.torque_curve_nm),
        "top_speed": top_speed(params, args.seconds),
        "braking": [braking(params, 1.0), braking(params, 0.6)],
    }
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / args.name, json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("top_speed", "braking")}, indent=2))


if __name__ == "__main__":
    main()
