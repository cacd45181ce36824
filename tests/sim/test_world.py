"""The batched world: track coordinates, laps, SCR scalars, groups."""

import math
from dataclasses import replace

import numpy as np
import pytest

from kerb.agents.experts import PController
from kerb.sim import car
from kerb.sim.scr_fields import COL, SLICES
from kerb.sim.track import Segment, Track
from kerb.sim.track import oval as make_oval
from kerb.sim.world import World


def oval() -> Track:
    return make_oval(200.0, 50.0, 12.0)


def test_scalars_match_the_placement() -> None:
    w = World(oval())
    w.place(np.array([0]), np.array([50.0]), np.array([3.0]), np.array([20.0]), yaw_offset=0.1)
    row = w.sensors[0]
    assert row[COL["trackPos"]] == pytest.approx(2 * 3.0 / 12.0)
    assert row[COL["angle"]] == pytest.approx(-0.1)
    assert row[COL["distFromStart"]] == pytest.approx(50.0)
    assert row[COL["speedX"]] == pytest.approx(72.0)
    assert row[COL["racePos"]] == 1
    assert row[COL["gear"]] >= 1
    # Rangefinders: 90 degrees left (-90 in SCR convention) sees the left edge 3 m away,
    # tilted by the yaw offset: 3 / cos(0.1).
    left = row[SLICES["track"]][0]
    assert left == pytest.approx(3.0 / math.cos(0.1), rel=1e-6)


def test_first_crossing_from_the_grid_starts_lap_one() -> None:
    tr = oval()
    w = World(tr)
    w.place(np.array([0]), np.array([tr.length - 30.0]), np.array([0.0]), np.array([20.0]))
    actions = np.zeros((1, 5))
    actions[0, car.A_ACCEL] = 0.3
    steps = 0
    while w.sensors[0, COL["distRaced"]] < 30.0:
        w.step(actions)
        steps += 1
    # Over the line after 30 m: the lap clock starts, no lap is completed yet.
    assert w.laps[0] == 0
    assert w.sensors[0, COL["curLapTime"]] < 0.1
    expert = PController()
    steps = 0
    while w.laps[0] == 0 and steps < 5000:
        w.step(np.pad(expert.act(w.sensors[:1]), ((0, 0), (0, 2))))
        steps += 1
    assert w.laps[0] == 1
    assert w.sensors[0, COL["lastLapTime"]] == pytest.approx(steps * 0.02, abs=0.021)
    assert w.sensors[0, COL["distRaced"]] == pytest.approx(30.0 + tr.length, abs=1.0)
    for _ in range(50):
        w.step(actions)
    assert w.laps[0] == 1


def test_reversing_over_the_line_does_not_count_a_lap() -> None:
    tr = oval()
    w = World(tr)
    w.auto_gear[0] = 0
    w.place(np.array([0]), np.array([0.0]), np.array([0.0]), np.array([0.0]))
    actions = np.zeros((1, 5))
    actions[0, car.A_ACCEL] = 0.3
    actions[0, car.A_GEAR] = -1
    for _ in range(150):
        w.step(actions)
    assert w.laps[0] == -1
    assert w.sensors[0, COL["distRaced"]] < -3.0
    actions[0, car.A_GEAR] = 1
    actions[0, car.A_ACCEL] = 1.0
    for _ in range(500):
        w.step(actions)
    assert w.sensors[0, COL["distRaced"]] > 10.0
    assert w.laps[0] == 0  # back over the line: the lap is not new
    assert w.best_laps[0] == 0


def test_off_track_lowers_grip_and_blanks_rangefinders() -> None:
    w = World(oval())
    w.place(np.array([0]), np.array([50.0]), np.array([8.0]), np.array([10.0]))
    assert w.grip[0] == pytest.approx(w.config.offtrack_grip)
    assert np.all(w.sensors[0, SLICES["track"]] == -1.0)
    assert w.sensors[0, COL["trackPos"]] > 1.0


def test_a_climb_slows_a_coasting_car_by_its_grade() -> None:
    """Two groups, one on a level copy of a track, one on the same layout whose first straight
    climbs 8 %: each car reads the grade of the piece it is on, and coasting up the climb for
    1 s it loses g * 0.08 / sqrt(1.0064) m/s more than on the level."""
    level = Track("level", [Segment("str", length=400.0), Segment("lft", radius=60.0, arc=math.pi),
                            Segment("str", length=400.0), Segment("lft", radius=60.0, arc=math.pi)],
                  width=12.0)  # fmt: skip
    hill = Track("hill", [replace(level.segments[0], grade=0.08), *level.segments[1:2],
                          replace(level.segments[2], grade=-0.08), *level.segments[3:]],
                 width=12.0)  # fmt: skip
    speeds = []
    for track in (level, hill):
        w = World(track)
        w.place(np.array([0]), np.array([50.0]), np.array([0.0]), np.array([25.0]))
        assert w.grade[0] == (0.08 if track is hill else 0.0)
        for _ in range(50):
            w.step(np.array([[0.0, 0.0, 0.0, 0.0, 1.0]]))
        speeds.append(w.state[0, car.VX])
    assert speeds[0] - speeds[1] == pytest.approx(9.80665 * 0.08 / math.sqrt(1.0064), rel=0.02)


def test_groups_do_not_see_each_other() -> None:
    w = World(oval(), num_groups=2, cars_per_group=2)
    # Group 0: cars 0, 1 with car 1 20 m ahead; group 1: cars 2, 3 far apart.
    w.place(np.arange(4), np.array([10.0, 30.0, 11.0, 300.0]), np.zeros(4), np.zeros(4))
    opp = w.sensors[:, SLICES["opponents"]]
    assert opp[0].min() == pytest.approx(20.0)
    assert opp[2].min() > 150.0
    assert w.sensors[0, COL["racePos"]] == 2
    assert w.sensors[1, COL["racePos"]] == 1


def test_world_is_deterministic_and_stable_under_random_actions() -> None:
    def run() -> np.ndarray:
        w = World(oval(), num_groups=64, seed=3)
        rng = np.random.default_rng(3)
        w.place(
            np.arange(64), rng.uniform(0, 700, 64), rng.uniform(-5, 5, 64), rng.uniform(0, 60, 64)
        )
        for _ in range(300):
            a = np.stack(
                [rng.uniform(-1, 1, 64), rng.uniform(0, 1, 64), rng.uniform(0, 1, 64),
                 rng.integers(-1, 7, 64), np.zeros(64)],
                axis=1,
            )  # fmt: skip
            w.step(a)
        return w.sensors.copy()

    a, b = run(), run()
    np.testing.assert_array_equal(a, b)
    assert np.all(np.isfinite(a))


def test_noise_is_seeded() -> None:
    from kerb.sim.world import WorldConfig

    cfg = WorldConfig(noisy=True)
    rows = []
    for seed in (1, 1, 2):
        w = World(oval(), config=cfg, seed=seed)
        w.place(np.array([0]), np.array([50.0]), np.array([1.0]), np.array([10.0]))
        rows.append(w.sensors[0, SLICES["track"]].copy())
    np.testing.assert_array_equal(rows[0], rows[1])
    assert not np.array_equal(rows[0], rows[2])
