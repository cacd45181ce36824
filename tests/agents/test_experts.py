"""The P-controller demonstrator keeps the lane on every built-in track and on g-track-1."""

import gymnasium as gym
import numpy as np
import pytest

import kerb  # noqa: F401  (registers the envs)
from kerb.agents.demos import expert_to_env_actions
from kerb.agents.experts import PController, PControllerConfig
from kerb.sim import layouts, torcs_xml
from kerb.sim.car import STEER_LOCK_RAD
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


def test_a_lane_target_steers_to_that_lane_and_holds_it_in_the_simulator() -> None:
    """With ``track_pos_target`` 0.5 the controller steers left from the axis and not at all at
    0.5; at 72 km/h (the fastest opponent of the traffic task) it laps the test track in that
    lane, within 0.05 of it on average and never nearer the axis or the edge than 0.2."""
    lane = PController(PControllerConfig(speed_limit_kmh=72.0, track_pos_target=0.5))
    row = np.zeros(N_SENSORS)
    row[COL["speedX"]] = 50.0
    assert lane.act(row)[0] == pytest.approx(0.35 * 0.5 / STEER_LOCK_RAD)
    row[COL["trackPos"]] = 0.5
    assert lane.act(row)[0] == 0.0
    env = gym.make("kerb/LaneKeeping-v0", track="test", start="start_line", max_laps=1)
    env.reset(seed=0)
    base = env.unwrapped
    positions, info = [], {}
    terminated = truncated = False
    while not (terminated or truncated):
        action = expert_to_env_actions(lane.act(base.scr_sensors()[None]), pedal=False)[0]
        _, _, terminated, truncated, info = env.step(action)
        positions.append(base.scr_sensors()[COL["trackPos"]])
    assert info["laps"] == 1 and not terminated
    settled = np.asarray(positions[300:])
    assert abs(settled.mean() - 0.5) < 0.05
    assert settled.min() > 0.2 and settled.max() < 0.8


@pytest.mark.parametrize("target", [1.0, -1.2, float("nan")])
def test_a_lane_target_off_the_road_is_refused(target: float) -> None:
    with pytest.raises(ValueError, match="track_pos_target"):
        PControllerConfig(track_pos_target=target)
