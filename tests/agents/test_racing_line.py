"""The racing line: the minimum-curvature line of a circle (the outer edge), its bounds, the speed
profile against the closed form on a constant radius, the driver's determinism and sign
convention, and laps driven in kerb faster than the centre-line speed profile."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from kerb.agents.racing_line import (
    RacingLineConfig,
    RacingLineDriver,
    corner_speed_mps,
    lateral_grip_mps2,
    min_curvature_offsets,
    racing_line,
    racing_speed_profile,
)
from kerb.agents.speed_profile import MAP_DRIVERS, SpeedProfileDriver, map_driver
from kerb.sim.car import CarParams
from kerb.sim.scr_fields import COL, N_SENSORS
from kerb.sim.track import Segment, Track, oval
from kerb.train.rollout import expert_drive

R, W, MARGIN = 60.0, 12.0, 1.5
CIRCLE = Track("circle", [Segment("lft", radius=R, arc=2.0 * math.pi)], width=W)
"""A left-hand circle of radius R [m] and width W [m]: every concentric circle has curvature
1/r, so the integral of curvature squared (2 pi / r) is least on the widest one allowed, the
outer (right, negative offset) edge less the margin."""
OVAL = oval(400.0, 50.0, 12.0)
CAR = CarParams()
"""kerb's own car: no downforce, no load sensitivity (the closed forms hold)."""


def test_the_minimum_curvature_line_of_a_circle_hugs_its_outer_edge() -> None:
    s, n = min_curvature_offsets(CIRCLE, step_m=3.0, margin_m=MARGIN)
    assert s.size % 3 == 0 and s[0] == 0.0
    assert n == pytest.approx(np.full_like(n, -(W / 2 - MARGIN)), abs=1e-6)
    line = racing_line(CIRCLE, CAR, RacingLineConfig(margin_m=MARGIN))
    r_line = R + W / 2 - MARGIN
    assert line.curvature == pytest.approx(np.full_like(s, 1.0 / r_line), rel=1e-3)
    assert line.heading_rel_rad == pytest.approx(np.zeros_like(s), abs=1e-9)


def test_the_line_stays_within_the_margins_and_cuts_the_curvature() -> None:
    for margin in (0.5, 2.0):
        s, n = min_curvature_offsets(OVAL, step_m=2.0, margin_m=margin)
        assert np.all(np.abs(n) <= OVAL.width / 2 - margin + 1e-9)
        line = racing_line(OVAL, CAR, RacingLineConfig(step_m=2.0, margin_m=margin))
        centre = np.sum(np.asarray(OVAL.curvature(s)) ** 2) * (s[1] - s[0])
        ds = OVAL.length / s.size
        assert np.sum(line.curvature**2) * ds < 0.9 * centre
    # No margin left on the road: the centre line.
    _, n0 = min_curvature_offsets(OVAL, step_m=2.0, margin_m=OVAL.width / 2)
    assert np.all(n0 == 0.0)


def test_the_corner_speed_is_sqrt_mu_g_r_without_downforce() -> None:
    cfg = RacingLineConfig(grip_scale=0.6)
    radius = 80.0
    kappa = np.full(300, 1.0 / radius)
    v = racing_speed_profile(kappa, np.full(300, 2.0), CAR, cfg)
    closed = math.sqrt(0.6 * CAR.tyre_mu * CAR.gravity_mps2 * radius)
    assert v == pytest.approx(np.full(300, closed), rel=1e-6)
    assert corner_speed_mps(np.array([0.0]), CAR, cfg)[0] == pytest.approx(cfg.top_speed_kmh / 3.6)


def test_downforce_and_load_sensitivity_set_the_grip() -> None:
    cfg = RacingLineConfig(grip_scale=1.0)
    winged = dataclasses.replace(CAR, lift_area_front_m2=1.0, lift_area_rear_m2=1.0)
    v = np.array([0.0, 30.0, 60.0])
    plain = lateral_grip_mps2(CAR, v, cfg)
    assert plain == pytest.approx(np.full(3, CAR.tyre_mu * CAR.gravity_mps2))
    grip = lateral_grip_mps2(winged, v, cfg)
    assert grip[0] == pytest.approx(plain[0]) and np.all(np.diff(grip) > 0)
    # The corner speed solves v^2 k = a_max(v), faster than without wings.
    kappa = np.array([1 / 40.0, 1 / 150.0])
    vc = corner_speed_mps(kappa, winged, cfg)
    assert vc**2 * kappa == pytest.approx(lateral_grip_mps2(winged, vc, cfg), rel=1e-6)
    assert np.all(vc > corner_speed_mps(kappa, CAR, cfg))
    # Load sensitivity (TORCS's): the friction coefficient falls as the load rises.
    sensitive = dataclasses.replace(
        winged,
        tyre_load_factor_min=0.8,
        tyre_load_factor_max=1.6,
        tyre_ref_load_front_n=5000.0,
        tyre_ref_load_rear_n=5000.0,
    )
    assert np.all(lateral_grip_mps2(sensitive, v, cfg) / grip > 0.0)
    assert np.all(np.diff(lateral_grip_mps2(sensitive, v, cfg) / grip) < 0)


def test_the_profile_brakes_and_accelerates_within_the_limits() -> None:
    cfg = RacingLineConfig(brake_decel_mps2=8.0)
    line = racing_line(OVAL, CAR, cfg)
    v, edge = line.speed_mps, np.diff(np.append(line.grid_m, OVAL.length))
    drag = 0.5 * CAR.air_density_kgm3 * CAR.drag_area_m2 / CAR.mass_kg * v**2
    decel = (v**2 - np.roll(v, -1) ** 2) / (2 * edge * 1.2)  # path edges are up to 20% longer
    assert np.all(decel <= 8.0 + np.roll(drag, -1) + 1e-6)
    assert v.min() > 0 and v.max() <= cfg.top_speed_kmh / 3.6 + 1e-9
    assert 0 < line.lap_time_s < OVAL.length / v.min()


def test_the_driver_steers_to_the_line_in_scr_conventions_and_is_deterministic() -> None:
    driver = RacingLineDriver(CIRCLE, RacingLineConfig(margin_m=MARGIN), CAR)
    rows = np.zeros((3, N_SENSORS))
    rows[:, COL["distFromStart"]] = [10.0, 100.0, 200.0]
    rows[:, COL["speedX"]] = [80.0, 80.0, 0.0]
    target = driver.target_track_pos(rows)
    # The outer edge of a left-hand circle is on the right: trackPos < 0 (SCR: + left).
    assert target == pytest.approx(np.full(3, -(W / 2 - MARGIN) / (W / 2)), abs=1e-6)
    rows[:, COL["trackPos"]] = target
    on_line = driver.act(rows)
    assert np.all(on_line[:2, 0] > 0)  # on the line the feed-forward turns left
    rows[0, COL["trackPos"]] = 0.5  # left of the line: steer right of the feed-forward
    assert driver.act(rows)[0, 0] < on_line[0, 0]
    again = RacingLineDriver(CIRCLE, RacingLineConfig(margin_m=MARGIN), CAR).act(rows)
    assert np.array_equal(driver.act(rows), again)
    assert np.array_equal(driver.act(rows[1]), driver.act(rows)[1])
    assert driver.act(rows).shape == (3, 3)


@pytest.mark.parametrize(
    ("key", "value"), [("grip_scale", 0.0), ("step_m", -1.0), ("margin_m", -1.0)]
)
def test_bad_settings_are_named(key: str, value: float) -> None:
    with pytest.raises(ValueError, match=key):
        RacingLineConfig(**{key: value})


def test_map_drivers_by_name() -> None:
    assert MAP_DRIVERS == ("speedprofile", "racingline")
    assert isinstance(map_driver("speedprofile", OVAL), SpeedProfileDriver)
    capped = map_driver("racingline", OVAL, CAR, top_speed_kmh=100.0)
    assert isinstance(capped, RacingLineDriver) and capped.line.speed_mps.max() <= 100 / 3.6
    with pytest.raises(ValueError, match="racingline"):
        map_driver("berniw", OVAL)


def test_it_laps_faster_than_the_centre_line_profile_without_leaving_the_road() -> None:
    fast, _ = expert_drive("oval", 2, None, None, expert="racingline")
    centre, _ = expert_drive("oval", 2, None, None, expert="speedprofile")
    assert fast["laps"] == 2 and not fast["off_track"] and fast["speed_limit_kmh"] is None
    assert fast["max_abs_track_pos"] < 1.0
    assert fast["lap_time_s"] < 0.95 * centre["lap_time_s"]


def test_dagger_and_the_drives_name_the_racing_line() -> None:
    import kerb
    from kerb.agents.dagger import expert_source
    from kerb.agents.demos import expert_to_env_actions
    from kerb.envs.driving_env import DrivingEnv
    from kerb.train.rollout import demonstrator

    venv = kerb.make_vec("kerb/Racing-v0", 2, track="oval", pedal=True)
    venv.reset(seed=0)
    actions = expert_source("racingline", venv)()
    task = venv.tasks[0]
    own = RacingLineDriver(task.world.track, car=task.car_params).act(task.world.sensors[task.ego])
    assert np.allclose(actions, expert_to_env_actions(own, pedal=True))
    env = DrivingEnv(track="oval", start="start_line")
    env.reset(seed=0)
    assert demonstrator("racingline", None)(None, env).shape == env.action_space.shape


def test_dagger_sets_the_racing_lines_grip_and_margin() -> None:
    import kerb
    from kerb.agents.dagger import DAggerConfig, expert_source
    from kerb.agents.demos import expert_to_env_actions
    from kerb.errors import ConfigError

    venv = kerb.make_vec("kerb/Racing-v0", 1, track="oval", pedal=True)
    venv.reset(seed=0)
    task = venv.tasks[0]
    line = {"grip_scale": 0.5, "margin_m": 3.0}
    cautious = RacingLineDriver(task.world.track, RacingLineConfig(**line), task.car_params)
    assert cautious.line.speed_mps.max() > 0
    assert np.abs(cautious.line.offset_m).max() <= 0.5 * task.world.track.width - 3.0 + 1e-6
    sensors = task.world.sensors[task.ego]
    got = expert_source("racingline", venv, line)()
    assert np.allclose(got, expert_to_env_actions(cautious.act(sensors), pedal=True))
    default = RacingLineDriver(task.world.track, car=task.car_params)
    assert cautious.line.speed_mps.mean() < default.line.speed_mps.mean()
    assert DAggerConfig(expert="racingline", expert_grip_scale=0.6).expert_grip_scale == 0.6
    with pytest.raises(ConfigError, match="racingline expert's line, not pcontroller"):
        DAggerConfig(expert_grip_scale=0.6)
    with pytest.raises(ConfigError, match="expert_margin_m must be >= 0"):
        DAggerConfig(expert="racingline", expert_margin_m=-1.0)
    with pytest.raises(ValueError, match="racingline driver only"):
        map_driver("speedprofile", OVAL, grip_scale=0.5)
