"""The learnt traffic driver among slower SCR cars in real TORCS (``kerb torcs race``).

``data/traffic_driver`` is a real trained run, kept without its DAgger dataset: ``kerb train
--env kerb/Traffic-v0 --out D --seed 0`` (the tuned default, trained only in kerb's simulator;
its ``config.yaml`` and the final checkpoint's policy). The full version, 3 laps among 4 cars
over 5 seeds, is ``benchmarks/torcs_traffic.py``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from kerb.train.torcs_race import TorcsRaceConfig, race_in_torcs

pytestmark = pytest.mark.usefixtures("torcs_install", "no_leftover_torcs")

DRIVER = Path(__file__).resolve().parent / "data" / "traffic_driver"


def test_the_learnt_driver_passes_two_slower_cars_on_a_lap_of_g_track_1_without_damage(
    port_base: int,
) -> None:
    cfg = TorcsRaceConfig(laps=1, opponents=("pcontroller",) * 2, seed=0, port=port_base)
    report = race_in_torcs(cfg, DRIVER)
    learnt, *others = report["cars"]
    assert report["end"] == "drove 1 lap(s)", report
    assert learnt["error"] is None and all(c["error"] is None for c in others), report
    assert learnt["laps"] == 1 and learnt["off_track_steps"] == 0
    # It started last (3rd) and passed both; no car was touched (TORCS's damage stays 0).
    assert (learnt["race_pos_start"], learnt["race_pos_end"]) == (3, 1)
    assert learnt["overtakes"] == 2
    assert report["every_car_undamaged"] and all(c["contacts"] == 0 for c in report["cars"])
    # The opponents kept to their limits (drawn in 54-72 km/h), the learnt car near its 90.
    for car in others:
        assert car["off_track_steps"] == 0
        assert car["mean_speed_kmh"] < car["speed_limit_kmh"] <= 72.0
    assert learnt["mean_speed_kmh"] > max(c["mean_speed_kmh"] for c in others) + 10.0
    assert 3.0 < learnt["nearest_opponent_m"] < 50.0


def test_a_torcs_robot_races_the_p_controller_and_is_timed_from_the_car_log(
    port_base: int,
) -> None:
    """berniw starts in front of kerb's car (the P-controller without --policy): the bridge's
    car log gives its laps, at racing speed (its flying laps of 2,058 m take about 43 s, the
    P-controller's at 90 km/h about 87 s), its final position and its damage."""
    cfg = TorcsRaceConfig(laps=1, opponents=("berniw",), port=port_base)
    report = race_in_torcs(cfg)
    kerb_car, robot = report["cars"]
    assert report["end"] == "drove 1 lap(s)" and report["robots"] == ["berniw:1"], report
    assert kerb_car["kerb_car"] and kerb_car["laps"] == 1 and kerb_car["error"] is None
    assert robot["driver"] == "berniw 1" and robot["car"] == "car1-stock1"
    assert robot["laps"] == 2 and len(robot["lap_times_s"]) == 2  # lapped kerb's car's lap
    assert 40.0 < robot["lap_times_s"][1] < 50.0 < kerb_car["lap_times_s"][0]
    assert robot["best_lap_s"] == min(robot["lap_times_s"])
    assert (robot["position"], kerb_car["position"]) == (1, 2)
    assert robot["end_logged"] and robot["damage"] == 0.0 and robot["off_track_s"] == 0.0
    assert report["torcs_race_laps"] == 4  # 3 x 1 + 1: the robot never ends the race first
