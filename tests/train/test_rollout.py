"""kerb.train.rollout: the distance and car-to-car collision metrics of a drive."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import kerb  # noqa: F401  (registers the env ids)
from kerb.sim.scr_fields import COL
from kerb.train.rollout import demonstrator, drive

SPEED_KMH = 72.0  # 20 m/s
DT_S = 0.02  # the world's control period
STRAIGHT = {"track": "oval", "start": "start_line", "max_laps": None}
"""The oval starts with a 300 m straight on its centreline."""


def hold_speed(_obs: np.ndarray, base) -> np.ndarray:
    """Straight ahead (steer 0), throttle or brake to hold SPEED_KMH."""
    err = SPEED_KMH - base.scr_sensors()[COL["speedX"]]
    return np.array([0.0, np.clip(err, 0.0, 1.0), np.clip(-err, 0.0, 1.0)])


class WithoutDistance(gym.Wrapper):
    """An env whose info has no ``dist_raced_m`` (drive integrates the speed instead)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info.pop("dist_raced_m")
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info.pop("dist_raced_m")
        return obs, reward, terminated, truncated, info


class StandingCarAhead(gym.Wrapper):
    """kerb/Traffic-v0 where, after every reset, opponent 1 stands on the centreline
    ``ahead_m`` in front of the ego car (on the start line) and the other opponents stand 1 km
    and more further on; every opponent's target speed is 0, so none drives off."""

    def __init__(self, env: gym.Env, ahead_m: float = 30.0) -> None:
        super().__init__(env)
        self.ahead_m = ahead_m

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        task = self.env.unwrapped.task
        w = task.world
        n = w.num_cars
        s = np.array([self.ahead_m] + [1000.0 + 40.0 * k for k in range(n - 2)])
        w.place(np.arange(1, n), s, np.zeros(n - 1), np.zeros(n - 1))
        task.opponent_target_speed[1:] = 0.0
        return task.observe()[0], task.info(0)


def traffic_env(**kwargs) -> gym.Env:
    env = gym.make(
        "kerb/Traffic-v0", disable_env_checker=True, initial_speed_kmh=SPEED_KMH,
        **STRAIGHT, **kwargs,
    ).unwrapped  # fmt: skip
    return StandingCarAhead(env)


def test_distance_at_constant_speed_on_a_straight_is_speed_times_time() -> None:
    steps = 100
    env = gym.make(
        "kerb/LaneKeeping-v0", disable_env_checker=True, initial_speed_kmh=SPEED_KMH,
        max_steps=steps, **STRAIGHT,
    ).unwrapped  # fmt: skip
    rec = drive(env, hold_speed)
    assert rec.steps == steps and rec.truncated
    assert np.all(np.abs(rec.speeds_kmh - SPEED_KMH) < 0.5)
    by_hand = SPEED_KMH / 3.6 * steps * DT_S  # 20 m/s for 2 s: 40 m
    assert rec.distance_m == pytest.approx(by_hand, abs=0.25)
    # Without the env's own measure, the integral of the speed gives the same distance.
    integrated = drive(WithoutDistance(env), hold_speed)
    assert integrated.distance_m == pytest.approx(by_hand, abs=0.25)
    # Lane keeping has no other cars.
    assert rec.collisions == 0 and rec.collision_events == 0
    summary = rec.summary()
    assert summary["distance_m"] == round(rec.distance_m, 2)
    assert summary["collisions"] == 0 and summary["collision_events"] == 0


def test_driving_into_a_standing_car_counts_every_step_in_contact() -> None:
    rec = drive(traffic_env(max_steps=200), hold_speed)
    assert rec.collision_events >= 1
    # Pushing the car along is one contact lasting several steps: collisions counts steps.
    assert rec.collisions > rec.collision_events
    assert rec.summary()["collisions"] == rec.collisions
    assert rec.distance_m > 0.0


def test_the_first_contact_comes_where_the_bumpers_meet() -> None:
    env = traffic_env(max_steps=200, terminate_on_collision=True)
    rec = drive(env, hold_speed)
    assert rec.terminated and rec.collisions == 1 and rec.collision_events == 1
    # Centres 30 m apart, cars 4.6 m long: the bumpers meet after 25.4 m, 1.27 s at 20 m/s.
    gap = env.ahead_m - env.unwrapped.world.params.length_m
    assert rec.distance_m == pytest.approx(gap, abs=0.5)
    assert rec.steps == pytest.approx(gap / (SPEED_KMH / 3.6) / DT_S, abs=2)


def lane_env(**kwargs) -> gym.Env:
    return gym.make("kerb/LaneKeeping-v0", disable_env_checker=True, **{**STRAIGHT, **kwargs})


def standing(_obs: np.ndarray, _base) -> np.ndarray:
    return np.array([0.0, 0.0, 1.0])


def full_left(_obs: np.ndarray, _base) -> np.ndarray:
    return np.array([1.0, 1.0, 0.0])


def test_a_car_standing_still_ends_stalled_after_the_no_progress_steps() -> None:
    rec = drive(lane_env(no_progress_steps=100), standing, seed=0)
    assert (rec.end, rec.steps, rec.laps) == ("stalled", 100, 0)
    assert rec.end_at_m == pytest.approx(0.0, abs=0.5)


def test_steering_off_the_road_ends_off_track_and_a_step_limit_ends_max_steps() -> None:
    rec = drive(lane_env(), full_left, seed=0)
    assert rec.end == "off_track" and rec.terminated
    assert 0.0 < rec.end_at_m < 100.0
    held = drive(lane_env(max_steps=50), hold_speed, seed=0)
    assert (held.end, held.steps, held.truncated) == ("max_steps", 50, True)


def test_reversing_ends_backward_and_a_finished_lap_ends_laps() -> None:
    def reverse(_obs: np.ndarray, _base) -> np.ndarray:
        return np.array([0.0, 1.0, 0.0, -1.0])

    rec = drive(lane_env(gear="manual"), reverse, seed=0)
    assert rec.end == "backward" and rec.terminated
    lap = drive(lane_env(max_laps=1), demonstrator("pcontroller", 60.0), seed=0)
    assert (lap.end, lap.laps) == ("laps", 1)
    assert lap.summary()["end"] == "laps"
