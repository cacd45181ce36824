"""TORCS's own robots timed headless: the result table and lap times read from what TORCS
writes (a results file and its leader lines, checked against byte strings), the robot race
file, and a real race of berniw on g-track-1."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from kerb.torcs import bridge
from kerb.torcs.robots import (
    STOCK_CAR,
    Robot,
    installed_robots,
    leader_lap_times,
    parse_results,
    resolve_robot,
    run_robot_race,
    write_robot_race_xml,
)

RESULTS = b"""<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE params SYSTEM "/usr/share/games/torcs/config/params.dtd">
<params name="Results">
  <section name="CG Speedway number 1">
    <section name="Results">
      <section name="Quick Race">
        <attnum name="laps" val="3"/>
        <section name="Rank">
          <section name="2">
            <attstr name="name" val="bt 1"/><attstr name="car" val="car1-stock1"/>
            <attnum name="laps" val="3"/><attnum name="time" val="137.5"/>
            <attnum name="best lap time" val="0"/><attnum name="top speed" val="68.5"/>
            <attnum name="dammages" val="0"/><attstr name="module" val="bt"/>
            <attnum name="idx" val="0"/>
          </section>
          <section name="1">
            <attstr name="name" val="berniw 1"/><attstr name="car" val="car1-stock1"/>
            <attnum name="laps" val="3"/><attnum name="time" val="134.83"/>
            <attnum name="best lap time" val="43.044"/><attnum name="top speed" val="70"/>
            <attnum name="dammages" val="2"/><attstr name="module" val="berniw"/>
            <attnum name="idx" val="1"/>
          </section>
        </section>
      </section>
    </section>
  </section>
</params>
"""

LOG = """Sim Time:    48.71 [s], Leader Laps:    1, Leader Distance:    2.058 [km]
Sim Time:    91.79 [s], Leader Laps:    2, Leader Distance:    4.115 [km]
Sim Time:   134.83 [s], Leader Laps:    3, Leader Distance:    6.173 [km]
"""

ROBOTS = [
    Robot("berniw", 1, "berniw 1", STOCK_CAR),
    Robot("berniw", 3, "berniw 3", "car1-trb1"),
    Robot("inferno", 1, "Inferno 1", "car1-ow1"),
]


def test_the_result_table_is_read_in_finishing_order(tmp_path: Path) -> None:
    path = tmp_path / "results-1.xml"
    path.write_bytes(RESULTS)
    first, second = parse_results(path)
    assert (first["driver"], first["position"], second["driver"]) == ("berniw 1", 1, "bt 1")
    assert first["best_lap_s"] == 43.044 and first["time_s"] == 134.83 and first["laps"] == 3
    assert first["top_speed_kmh"] == 252.0 and first["damage"] == 2  # 70 m/s
    assert (second["module"], second["idx"], second["car"]) == ("bt", 0, STOCK_CAR)
    assert second["best_lap_s"] is None  # TORCS writes 0 when it kept no best lap


def test_lap_times_are_the_differences_of_the_leader_lines() -> None:
    assert leader_lap_times(LOG) == [48.71, 43.08, 43.04]
    assert leader_lap_times("no race here") == []


def test_a_robot_is_named_by_module_or_module_and_index() -> None:
    assert resolve_robot("berniw", ROBOTS) == ROBOTS[0]
    assert resolve_robot("berniw:3", ROBOTS) == ROBOTS[1]
    assert resolve_robot("inferno", ROBOTS, car=None) == ROBOTS[2]
    with pytest.raises(ValueError, match=r"inferno drives no car1-stock1 \(its cars: car1-ow1\)"):
        resolve_robot("inferno", ROBOTS)
    with pytest.raises(ValueError, match=r"no TORCS robot 'olethros' installed \(robots: berniw"):
        resolve_robot("olethros", ROBOTS)
    with pytest.raises(ValueError, match=r"berniw has no driver 7 \(indices: 1 \(car1-stock1\)"):
        resolve_robot("berniw:7", ROBOTS)
    with pytest.raises(ValueError, match="expected MODULE or MODULE:INDEX"):
        resolve_robot("berniw:x", ROBOTS)


def test_the_race_file_lists_the_robots_in_grid_order(tmp_path: Path) -> None:
    text = write_robot_race_xml(tmp_path / "r.xml", "g-track-1", "road", 5, ROBOTS[:2]).read_text()
    assert '<attstr name="name" val="g-track-1"/>' in text and "@" not in text.split("-->")[1]
    first = '<section name="1"><attnum name="idx" val="1"/><attstr name="module" val="berniw"/>'
    second = '<section name="2"><attnum name="idx" val="3"/><attstr name="module" val="berniw"/>'
    assert text.index(first) < text.index(second)
    assert '<attnum name="laps" val="5"/>' in text and '<attstr name="type" val="race"/>' in text
    with pytest.raises(ValueError, match="laps must be >= 1"):
        write_robot_race_xml(tmp_path / "r.xml", "g-track-1", "road", 0, ROBOTS[:1])
    with pytest.raises(ValueError, match="1 to 10 robots"):
        write_robot_race_xml(tmp_path / "r.xml", "g-track-1", "road", 1, [])


def test_berniw_laps_g_track_1_in_real_torcs(torcs_install: bridge.TorcsInstall) -> None:
    robots = installed_robots(torcs_install)
    berniw = resolve_robot("berniw", robots)
    assert berniw.car == STOCK_CAR
    (row,) = run_robot_race("g-track-1", [berniw], 2, install=torcs_install, timeout_s=120)
    assert row["driver"] == berniw.name and row["laps"] == 2 and row["position"] == 1
    laps = row["lap_times_s"]
    # Two laps of 2,058 m: the race time is their sum, the flying lap the faster one.
    assert len(laps) == 2 and math.isclose(sum(laps), row["time_s"], abs_tol=0.02)
    assert math.isclose(min(laps), row["best_lap_s"], abs_tol=0.02) and laps[1] < laps[0]
    assert 2058 / row["best_lap_s"] * 3.6 < row["top_speed_kmh"]  # mean below top speed


def test_kerb_torcs_race_without_a_policy_races_the_robots_alone(
    torcs_install: bridge.TorcsInstall, capsys: pytest.CaptureFixture[str]
) -> None:
    from kerb.apps.cli.main import main

    argv = ["torcs", "race", "--track", "g-track-1", "--opponents", "berniw", "--laps", "2"]
    assert main([*argv, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["policy"] is None and report["robots"] == ["berniw:1"]
    (car,) = report["cars"]
    assert {"driver", "position", "lap_times_s", "best_lap_s", "damage", "off_track_s"} <= set(car)
    assert car["position"] == 1 and car["laps"] == 2 and not car["kerb_car"]
    assert len(car["lap_times_s"]) == 2 and car["best_lap_s"] == pytest.approx(
        min(car["lap_times_s"]), abs=0.02
    )
    assert car["off_track_s"] is None
