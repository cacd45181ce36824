"""``kerb torcs race`` without TORCS: the opponents' speeds, the per-car tally from sensor rows,
and the errors that come before any race starts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kerb.apps.cli.main import main
from kerb.sim.scr_fields import COL, N_SENSORS, SLICES
from kerb.torcs.bridge import write_race_xml
from kerb.torcs.robots import STOCK_CAR, Robot
from kerb.train.torcs_race import (
    CarLog,
    TorcsRaceConfig,
    field_robots,
    opponent_limits_kmh,
    parse_opponents,
    robot_summary,
)

FIXTURE = Path(__file__).resolve().parents[1] / "torcs" / "data" / "traffic_driver"


def test_opponent_limits_are_seeded_draws_in_the_range_sorted_fast_to_slow() -> None:
    cfg = TorcsRaceConfig(opponents=("pcontroller",) * 4, opponent_speed_share=(0.6, 0.8), seed=3)
    limits = opponent_limits_kmh(cfg, 90.0)
    assert limits == sorted(limits, reverse=True) and len(limits) == 4
    assert all(54.0 <= v <= 72.0 for v in limits)
    assert limits == opponent_limits_kmh(cfg, 90.0)
    assert limits != opponent_limits_kmh(TorcsRaceConfig(seed=4), 90.0)


def _row(cur: float, last: float, *, speed: float = 80.0, pos: float = 0.0, damage: float = 0.0,
         race_pos: int = 2, nearest: float = 200.0) -> np.ndarray:  # fmt: skip
    row = np.zeros(N_SENSORS)
    row[COL["curLapTime"]], row[COL["lastLapTime"]] = cur, last
    row[COL["speedX"]], row[COL["trackPos"]], row[COL["damage"]] = speed, pos, damage
    row[COL["racePos"]] = race_pos
    row[SLICES["opponents"]] = 200.0
    row[SLICES["opponents"].start + 18] = nearest
    return row


def test_car_log_counts_laps_at_the_crossing_even_where_curlaptime_reads_below_zero() -> None:
    """TORCS's curLapTime restarts at the line and can read -5e-6 there (measured on g-track-1);
    the grid's -0.98 s countdown is no lap."""
    log = CarLog("learnt")
    for row in (
        _row(-0.98, 0.0, speed=0.0), _row(-0.5, 0.0, speed=0.0), _row(0.0, 0.0),
        _row(93.2, 0.0), _row(0.006, 93.218),  # lap 1 ends
        _row(84.8, 93.218), _row(-5.2e-6, 84.828),  # lap 2 ends a hair below 0
        _row(0.02, 84.828),
    ):  # fmt: skip
        log.see(row)
    out = log.summary()
    assert out["laps"] == 2 and out["lap_times_s"] == [93.218, 84.828]
    assert out["steps"] == 6  # the two rows on the grid are not driving
    assert out["mean_speed_kmh"] == 80.0


def test_car_log_counts_contacts_off_track_positions_and_the_nearest_car() -> None:
    log = CarLog("learnt")
    rows = [
        _row(1.0, 0.0, race_pos=5),
        _row(1.1, 0.0, race_pos=4, nearest=12.5),  # passes one
        _row(1.2, 0.0, race_pos=2, damage=30.0, pos=1.2),  # passes two, a contact, off
        _row(1.3, 0.0, race_pos=2, damage=30.0),
        _row(1.4, 0.0, race_pos=3, damage=45.0),  # overtaken once, a second contact
    ]
    for row in rows:
        log.see(row)
    out = log.summary()
    assert (out["overtakes"], out["overtaken"]) == (3, 1)
    assert (out["race_pos_start"], out["race_pos_end"]) == (5, 3)
    assert (out["contacts"], out["damage"], out["off_track_steps"]) == (2, 45.0, 1)
    assert log.nearest_opponent_m == 12.5


def test_opponents_are_names_with_counts() -> None:
    assert parse_opponents("pcontroller:2") == ("pcontroller", "pcontroller")
    assert parse_opponents("pcontroller, pcontroller:0,pcontroller") == ("pcontroller",) * 2
    assert parse_opponents("") == ()
    assert parse_opponents("berniw:2,pcontroller") == ("berniw", "berniw", "pcontroller")


ROBOTS = [
    Robot("berniw", 3, "berniw 3", "car1-trb1"),
    Robot("berniw", 1, "berniw 1", STOCK_CAR),
    Robot("berniw", 2, "berniw 2", STOCK_CAR),
    Robot("inferno", 1, "Inferno 1", "car1-ow1"),
]


def test_robots_are_fielded_in_the_scr_car_first() -> None:
    assert [r.name for r in field_robots(["berniw", "inferno", "berniw"], ROBOTS)] == [
        "berniw 1",
        "berniw 2",
        "Inferno 1",
    ]
    assert [r.idx for r in field_robots(["berniw"] * 3, ROBOTS)] == [1, 2, 3]
    with pytest.raises(ValueError, match=r"robot berniw has 3 driver\(s\), 4 asked"):
        field_robots(["berniw"] * 4, ROBOTS)
    with pytest.raises(ValueError, match=r"unknown opponent 'bt': .* \(berniw, inferno\)"):
        field_robots(["bt"], ROBOTS)


def test_a_robots_entry_comes_from_the_car_log() -> None:
    def rec(event: str, laps: int, lap_s: float, pos: int, damage: int, car: int = 0) -> dict:
        who = {"car": car, "driver": "berniw 1", "module": "berniw", "off_track_s": 0.4}
        return {**who, "event": event, "laps": laps, "last_lap_s": lap_s, "position": pos,
                "damage": damage}  # fmt: skip

    other = {**rec("lap", 1, 99.0, 3, 0, car=1), "driver": "kerb_scr 0", "module": "kerb_scr"}
    log = [
        rec("lap", 1, 48.81, 2, 0),
        other,
        rec("lap", 2, 43.48, 1, 5),
        rec("end", 2, 43.48, 1, 7),
    ]
    out = robot_summary(ROBOTS[1], 0, log)
    assert out["lap_times_s"] == [48.81, 43.48] and out["best_lap_s"] == 43.48
    assert (out["laps"], out["position"], out["damage"], out["off_track_s"]) == (2, 1, 7.0, 0.4)
    assert (out["robot"], out["car"], out["end_logged"], out["race_pos_start"]) == (
        "berniw:1",
        STOCK_CAR,
        True,
        1,
    )
    no_end = robot_summary(ROBOTS[1], 0, log[:3])
    assert (no_end["end_logged"], no_end["damage"], no_end["error"]) == (False, 5.0, None)
    none = robot_summary(ROBOTS[2], 2, log)
    assert (none["laps"], none["position"], none["best_lap_s"], none["damage"]) == (
        0,
        None,
        None,
        None,
    )
    assert "nothing" in none["error"]


def test_robots_start_in_front_of_the_scr_cars(tmp_path: Path) -> None:
    path = write_race_xml(tmp_path / "race.xml", "g-track-1", "road", cars=2, races=1,
                          robots=[("berniw", 1), ("bt", 0)])  # fmt: skip
    text = path.read_text()
    order = [
        '<section name="1"><attnum name="idx" val="1"/><attstr name="module" val="berniw"/>',
        '<section name="2"><attnum name="idx" val="0"/><attstr name="module" val="bt"/>',
        '<section name="3"><attnum name="idx" val="0"/><attstr name="module" val="kerb_scr"/>',
        '<section name="4"><attnum name="idx" val="1"/><attstr name="module" val="kerb_scr"/>',
    ]
    assert [text.index(o) for o in order] == sorted(text.index(o) for o in order)
    with pytest.raises(ValueError, match="at most 10 cars in all, got 2 \\+ 9 robots"):
        write_race_xml(tmp_path / "r.xml", "g-track-1", "road", cars=2, robots=[("bt", 0)] * 9)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"laps": 0}, "laps must be >= 1"),
        ({"opponents": ("pcontroller",) * 10}, "at most 9 opponents"),
        ({"opponents": ("Berniw!",)}, "bad opponent"),
        ({"opponent_speed_share": (0.8, 0.6)}, "opponent_speed_share"),
        ({"wall_limit_s": 0.0}, "wall_limit_s"),
    ],
)
def test_bad_race_settings_are_named(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TorcsRaceConfig(**kwargs)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--opponents", "pcontroller:12"], "at most 9 opponents"),
        (["--opponents", "no such"], "bad opponent 'no such'"),
        (["--opponents", "pcontroller:x"], "bad opponent count"),
        (["--opponent-speed", "0.9", "0.5"], "opponent_speed_share"),
    ],
)
def test_kerb_torcs_race_reports_bad_arguments_before_loading_anything(
    args: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["torcs", "race", "--policy", str(FIXTURE), *args]) == 2
    assert match in capsys.readouterr().err


def test_kerb_torcs_race_names_a_run_dir_that_is_not_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["torcs", "race", "--policy", str(tmp_path / "nope")]) == 2
    assert "nope" in capsys.readouterr().err


def test_kerb_torcs_race_without_a_policy_fields_robots_only(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["torcs", "race", "--opponents", "berniw,pcontroller:2"]) == 2
    err = capsys.readouterr().err
    assert "without --policy the race is TORCS's robots alone" in err and "--policy DIR" in err
    assert main(["torcs", "race", "--opponents", ""]) == 2
    assert "no robots to race" in capsys.readouterr().err
