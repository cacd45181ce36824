"""The P-controller demonstrator keeps the lane on every built-in track and on g-track-1."""

import numpy as np
import pytest

from kerb.agents.experts import PController, PControllerConfig
from kerb.sim import layouts, torcs_xml
from kerb.sim.scr_fields import COL, N_SENSORS
from kerb.train.rollout import expert_drive

TRACKS = list(layouts.builtin_names())
if torcs_xml.find_torcs_track("g-track-1") is not None:
    TRACKS.append("g-track-1")


@pytest.mark.parametrize("track", TRACKS)
def test_expert_completes_a_lap_without_leaving_the_track(track: str) -> None:
    summary, _ = expert_drive(track, laps=1, speed_limit_kmh=90.0, render=None)
    assert summary["laps"] == 1, summary
    assert not summary["off_track"], summary
    assert summary["max_abs_track_pos"] < 1.0
    assert summary["max_speed_kmh"] <= 90.0 * 1.05
    assert summary["mean_speed_kmh"] > 40.0


def test_expert_steers_towards_the_axis() -> None:
    expert = PController()
    row = np.zeros(N_SENSORS)
    row[COL["trackPos"]] = 0.5  # left of the axis: steer right (negative)
    row[COL["speedX"]] = 50.0
    assert expert.act(row)[0] < 0
    row[COL["trackPos"]] = 0.0
    row[COL["angle"]] = 0.2  # track heads left of the car: steer left
    assert expert.act(row)[0] > 0


def test_expert_respects_the_speed_limit_and_brakes_above_it() -> None:
    expert = PController(PControllerConfig(speed_limit_kmh=60.0))
    row = np.zeros(N_SENSORS)
    row[49:68] = 200.0  # open road ahead
    row[COL["speedX"]] = 80.0
    steer, accel, brake = expert.act(row)
    assert accel == 0.0 and brake > 0.0
    row[COL["speedX"]] = 30.0
    steer, accel, brake = expert.act(row)
    assert accel > 0.0 and brake == 0.0


def test_bad_speed_limit_is_named() -> None:
    with pytest.raises(ValueError, match="speed_limit_kmh"):
        PControllerConfig(speed_limit_kmh=-5)
