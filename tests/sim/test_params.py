"""Packed parameter vectors derived from config fields, and the numba cache keys of kernels
that read constants of other modules."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kerb.sim import _jit, car, render
from kerb.sim import traffic as tr
from kerb.sim._params import ParamLayout
from kerb.sim.traffic import driver


@dataclasses.dataclass(frozen=True)
class Demo:
    a: float = 1.5
    flag: bool = True
    pair: tuple[float, ...] = (2.0, 3.0)
    name: str = "x"
    b: int = 7


def test_layout_numbers_fields_in_order_then_blocks_then_derived() -> None:
    layout = ParamLayout(Demo, skip=("name",), blocks={"pair": 3}, derived=("twice_a",))
    assert layout.columns == {"a": 0, "flag": 1, "pair": 2, "b": 5, "twice_a": 6}
    assert layout.size == 7
    p = layout.pack(Demo(), twice_a=3.0)
    np.testing.assert_array_equal(p, [1.5, 1.0, 2.0, 3.0, 0.0, 7.0, 3.0])
    assert p.dtype == np.float64


def test_layout_refuses_what_it_cannot_pack() -> None:
    with pytest.raises(TypeError, match="name"):
        ParamLayout(Demo, blocks={"pair": 2}).pack(Demo())
    layout = ParamLayout(Demo, skip=("name",), blocks={"pair": 1})
    with pytest.raises(ValueError, match="pair has 2 values"):
        layout.pack(Demo())
    with pytest.raises(ValueError, match="no field"):
        ParamLayout(Demo, skip=("nope",))
    with pytest.raises(ValueError, match="named like fields"):
        ParamLayout(Demo, skip=("name", "pair"), derived=("a",))
    with pytest.raises(ValueError, match="exactly the derived"):
        ParamLayout(Demo, skip=("name", "pair"), derived=("c",)).pack(Demo())
    with pytest.raises(KeyError, match="packs no"):
        ParamLayout(Demo, skip=("name", "pair"))["name"]


def test_car_vector_holds_every_field_at_its_column() -> None:
    params = car.CarParams(mass_kg=1234.0, gear_ratios=(3.1, 2.2, 1.7, 1.3, 1.1, 0.9))
    p = params.to_array()
    assert p.shape == (car.N_PARAMS,) == (car.PARAMS.size,)
    for f in dataclasses.fields(car.CarParams):
        value = getattr(params, f.name)
        col = car.PARAMS[f.name]
        if isinstance(value, tuple):
            np.testing.assert_array_equal(p[col : col + len(value)], value)
        else:
            assert p[col] == value, f.name
    assert p[car.P_MASS] == 1234.0 and p[car.P_GEAR_RATIOS + 1] == 2.2
    assert (p[car.P_TYRE_P], p[car.P_TYRE_Q], p[car.P_TYRE_R]) == car.tyre_curve_coefficients(
        params.tyre_c
    )
    assert p[car.P_TQ_INV_STEP] == pytest.approx(1.0 / 1000.0)


def test_traffic_vector_holds_fields_and_si_values() -> None:
    cfg = tr.TrafficConfig(mu_safe=1.1, recovery_speed_kmh=36.0, overtake=False, time_gap=1.4)
    p = cfg.driver_params
    assert p.shape == (tr.N_PARAMS,) and not p.flags.writeable
    assert p[driver.P_TIME_GAP] == 1.4
    assert p[driver.P_OVERTAKE] == 0.0
    assert p[driver.P_MU_G] == pytest.approx(1.1 * tr.G)
    assert p[driver.P_RECOVERY_SPEED] == pytest.approx(10.0)
    assert p[driver.P_OT_MARGIN] == pytest.approx(cfg.overtake_margin_kmh / 3.6)
    for name in tr.PARAMS.fields:
        assert p[tr.PARAMS[name]] == float(getattr(cfg, name)), name


def test_view_vector_columns() -> None:
    view = render.EgoView()
    p = view.params
    assert p[render._V_H] == view.height_px and p[render._V_SIDE] == view.side_m
    assert p[render._V_MARK_HW] == pytest.approx(max(0.1, 0.5 * 2.0 * view.side_m / view.width_px))


def test_one_steering_lock_and_one_set_of_action_columns() -> None:
    assert car.STEER_LOCK_RAD == 0.366  # TORCS: about 21 degrees
    assert car.CarParams().steer_lock_rad == car.STEER_LOCK_RAD
    assert tr.TrafficConfig().max_steer_rad == car.STEER_LOCK_RAD
    assert (driver.A_STEER, driver.A_BRAKE) == (car.A_STEER, car.A_BRAKE)


def test_cache_key_names_the_compilation() -> None:
    assert _jit.fingerprint(1, (2, 3)) == _jit.fingerprint(1, (2, 3))
    assert _jit.fingerprint({"a": 0}) != _jit.fingerprint({"a": 1})

    def add_one(x: float) -> float:
        return x + 1.0

    keyed = _jit.cached_njit("abc123")(add_one)
    assert keyed.py_func.__qualname__.endswith("add_one_abc123")
    assert driver._drive_one.py_func.__name__ == f"_drive_one_{driver._CACHE_KEY}"
    assert driver.opponent_actions_serial.py_func.__name__.endswith(f"_serial_{driver._CACHE_KEY}")
