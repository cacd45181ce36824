"""The ``car`` env keyword: kerb's own car by default, a TORCS car by name or path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kerb.envs.driving_env import DrivingEnv
from kerb.sim.car import CarParams
from kerb.sim.torcs_car import TorcsCarError, car_params_from_torcs_xml, find_torcs_car


def test_default_car_is_kerbs() -> None:
    env = DrivingEnv()
    try:
        assert env.task.config.car == "kerb"
        assert env.task.world.params == CarParams()
    finally:
        env.close()


def test_a_missing_car_is_a_named_error(tmp_path: Path) -> None:
    with pytest.raises(TorcsCarError, match="no such file"):
        DrivingEnv(car=str(tmp_path / "none.xml"))
    with pytest.raises(ValueError, match="car must be"):
        DrivingEnv(car="")


def test_torcs_car_by_name_drives() -> None:
    path = find_torcs_car("car1-stock1")
    if path is None:
        pytest.skip("torcs-data is not installed")
    env = DrivingEnv(car="car1-stock1", start="start_line")
    try:
        assert env.task.world.params == car_params_from_torcs_xml(path)
        env.reset(seed=0)
        for _ in range(50):
            env.step(np.array([0.0, 1.0, 0.0], dtype=np.float32))
        assert env.task.world.params.mass_kg == 1610.0
        assert env.task.world.speed_mps[0] > 5.0
    finally:
        env.close()
