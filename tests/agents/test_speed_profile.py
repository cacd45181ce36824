"""The speed-profile driver: its profile against the closed forms of an oval, its errors, and
laps driven in the simulator faster than the P-controller."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kerb.agents.speed_profile import SpeedProfileConfig, SpeedProfileDriver, speed_profile
from kerb.envs.driving_env import DrivingEnv
from kerb.sim.scr_fields import COL, N_SENSORS
from kerb.sim.track import Track, oval
from kerb.train.rollout import expert_drive

OVAL = oval(400.0, 50.0, 12.0)
"""Straights of 400 m from s = 0 and s = 400 + 50 pi, half circles of 50 m between them."""


def test_the_profile_is_the_corner_speed_in_the_bends_and_the_braking_line_before_them() -> None:
    cfg = SpeedProfileConfig(lateral_accel_mps2=10.0, brake_decel_mps2=8.0, top_speed_kmh=250.0)
    s, v = speed_profile(OVAL, cfg)
    corner = math.sqrt(10.0 * 50.0)
    in_bend = (s > 400.0 + 1.0) & (s < 400.0 + 50.0 * math.pi - 1.0)
    assert v[in_bend] == pytest.approx(corner, rel=1e-6)
    # d metres before the bend the car may go sqrt(v_c^2 + 2 a d) (within a grid step), under
    # the top speed.
    for d in (10.0, 50.0, 200.0):
        i = int(np.argmin(np.abs(s - (400.0 - d))))
        assert v[i] == pytest.approx(math.sqrt(corner**2 + 2 * 8.0 * (400.0 - s[i])), rel=1e-2)
    assert v.max() == pytest.approx(250.0 / 3.6)
    # Nowhere does the profile ask for more than the planned deceleration.
    ds = s[1] - s[0]
    assert np.all(v[:-1] ** 2 - v[1:] ** 2 <= 2 * 8.0 * ds + 1e-6)
    # A lap that starts in a bend: the end of the last straight brakes for it (the profile
    # wraps round the line).
    turned = Track("turned", [*OVAL.segments[1:], OVAL.segments[0]], width=12.0)
    s2, v2 = speed_profile(turned, cfg)
    assert v2[0] == pytest.approx(corner, rel=1e-3)
    assert v2[-1] == pytest.approx(
        math.sqrt(corner**2 + 2 * 8.0 * (turned.length - s2[-1])), rel=1e-2
    )


def test_the_target_looks_ahead_on_the_profile_at_the_current_speed() -> None:
    cfg = SpeedProfileConfig(lookahead_s=0.5)
    driver = SpeedProfileDriver(OVAL, cfg)
    rows = np.zeros((2, N_SENSORS))
    rows[:, COL["distFromStart"]] = 380.0
    rows[1, COL["speedX"]] = 154.8  # 43 m/s: the target is 21.5 m further, in the bend
    target = driver.target_speed_kmh(rows)
    at = np.interp([380.0, 401.5], driver.grid_m, driver.profile_mps) * 3.6
    assert target == pytest.approx(at, rel=1e-6)
    assert target[1] == pytest.approx(math.sqrt(10.0 * 50.0) * 3.6, rel=1e-3)
    action = driver.act(rows[1])
    assert action.shape == (3,) and action[1] == 0.0 and action[2] == 1.0  # too fast: brake


@pytest.mark.parametrize(
    ("key", "value"), [("lateral_accel_mps2", 0.0), ("brake_decel_mps2", -1.0), ("step_m", 0.0)]
)
def test_bad_settings_are_named(key: str, value: float) -> None:
    with pytest.raises(ValueError, match=key):
        SpeedProfileConfig(**{key: value})


def test_it_laps_faster_than_the_p_controller_without_leaving_the_road() -> None:
    fast, _ = expert_drive("oval", 2, None, None, expert="speedprofile")
    slow, _ = expert_drive("oval", 2, None, None, expert="pcontroller")
    assert fast["laps"] == 2 and not fast["off_track"] and fast["speed_limit_kmh"] is None
    assert slow["speed_limit_kmh"] == 90.0
    assert fast["lap_time_s"] < 0.85 * slow["lap_time_s"]
    capped, _ = expert_drive("oval", 1, 60.0, None, expert="speedprofile")
    assert capped["max_speed_kmh"] < 66.0


def test_each_track_of_a_vector_of_drives_gets_its_own_profile() -> None:
    from kerb.train.rollout import demonstrator

    drive = demonstrator("speedprofile", None)
    first = DrivingEnv(track="oval", start="start_line")
    second = DrivingEnv(track="training", start="start_line")
    for env in (first, second):
        env.reset(seed=0)
        assert drive(None, env).shape == env.action_space.shape


def test_dagger_labels_every_track_of_a_vector_env_with_its_own_profile() -> None:
    import kerb
    from kerb.agents.dagger import expert_source
    from kerb.agents.demos import expert_to_env_actions

    venv = kerb.make_vec("kerb/Racing-v0", 6, track="random", tracks_at_once=2, pedal=True)
    venv.reset(seed=0)
    label = expert_source("speedprofile", venv)
    actions = label()
    assert actions.shape == (6, 2)
    first, second = venv.tasks
    assert first.world.track.length != second.world.track.length
    for task, rows in zip(venv.tasks, (actions[:3], actions[3:]), strict=True):
        own = SpeedProfileDriver(task.world.track).act(task.world.sensors[task.ego])
        assert np.allclose(rows, expert_to_env_actions(own, pedal=True))
    assert np.all(actions[:, 1] > 0.0)  # at rest at the start: every car accelerates


def test_a_pool_track_that_comes_back_keeps_its_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    """A ``track_pool`` track is loaded once and shared: when a task draws it again, the
    demonstrator reuses its profile instead of planning it again."""
    import kerb
    from kerb.agents import speed_profile
    from kerb.agents.dagger import expert_source

    venv = kerb.make_vec("kerb/Racing-v0", 4, track="random", tracks_at_once=2, pedal=True,
                         track_pool=["oval"], track_pool_share=1.0)  # fmt: skip
    venv.reset(seed=0)
    plans: list[int] = []
    real = speed_profile.map_driver

    def counted(*args: object, **kwargs: object) -> object:
        plans.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(speed_profile, "map_driver", counted)
    label = expert_source("speedprofile", venv)
    assert label().shape == (4, 2)
    for task in venv.tasks:
        task.new_track()
    label()
    assert venv.tasks[0].world.track is venv.tasks[1].world.track
    assert len(plans) == 1
