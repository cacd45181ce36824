"""The traffic demonstrator: it passes a slower car when the other lane is free, follows at the
IDM headway when it is not, and drives whole laps of a held-out track among 5 opponents."""

import numpy as np
import pytest

from kerb.agents.traffic_expert import TrafficExpert, TrafficExpertConfig, env_actions
from kerb.envs.driving_env import DrivingEnv
from kerb.sim import car
from kerb.train.rollout import expert_drive
from kerb.train.traffic_tally import TrafficTally

SLOW_KMH = 50.0


def _oval_with(opponents: list[tuple[float, int]]) -> tuple[DrivingEnv, TrafficExpert]:
    """The 'oval' layout (600 m straights, 15 m wide) with the ego car standing at s = 0 in
    the right lane (index 1) and opponents at (s [m], lane) driving SLOW_KMH."""
    env = DrivingEnv(
        track="oval", start="start_line", num_opponents=len(opponents), speed_limit_kmh=90.0,
        opponent_speed_kmh=(SLOW_KMH, SLOW_KMH), max_steps=100_000,
    )  # fmt: skip
    env.reset(seed=0)
    task = env.task
    offsets = task.traffic_config.lane_offset_array
    half = 7.5
    w = task.world
    w.place(np.array([0]), np.array([0.0]), np.array([offsets[1] * half]), np.array([0.0]))
    for k, (s, lane) in enumerate(opponents, start=1):
        w.place(np.array([k]), np.array([s]), np.array([offsets[lane] * half]),
                np.array([SLOW_KMH / 3.6]))  # fmt: skip
        task.opponent_target_speed[k] = SLOW_KMH / 3.6
        task.opponent_lane[k] = lane
        task.opponent_home_lane[k] = lane
    w.compute_sensors(task.ego)
    expert = TrafficExpert(TrafficExpertConfig(speed_limit_kmh=90.0))
    expert.reset(task)
    return env, expert


def _run(
    env: DrivingEnv, expert: TrafficExpert, steps: int
) -> tuple[TrafficTally, list[float], int]:
    tally = TrafficTally(env.task)
    speeds, hits = [], 0
    for _ in range(steps):
        _, _, term, trunc, info = env.step(expert.act(env.task)[0])
        tally.update()
        speeds.append(info["speed_kmh"])
        hits += int(info["collision"])
        assert not (term or trunc)
    return tally, speeds, hits


def test_passes_a_slower_car_in_the_free_lane_and_returns() -> None:
    env, expert = _oval_with([(60.0, 1)])
    tally, speeds, hits = _run(env, expert, 1500)  # 30 s
    assert hits == 0
    assert tally.overtakes == 1 and tally.overtaken == 0
    assert max(speeds) > 80.0  # it did not queue behind the 50 km/h car
    ego_t = env.task.world.t[0]
    assert ego_t < 0.0  # back in its own (right) lane after passing


def test_follows_at_a_safe_headway_when_both_lanes_are_blocked() -> None:
    # Two slow cars side by side: no lane is free, so it queues behind them.
    env, expert = _oval_with([(80.0, 0), (80.0, 1)])
    task = env.task
    w = task.world
    v_lead = SLOW_KMH / 3.6
    # The IDM equilibrium gap at equal speeds: min_gap + v * time_gap [m].
    idm_gap = task.traffic_config.min_gap + v_lead * task.traffic_config.time_gap
    tally = TrafficTally(task)
    gaps = []
    for _ in range(1500):  # 30 s
        _, _, _, _, info = env.step(expert.act(task)[0])
        tally.update()
        assert not info["collision"]
        gaps.append(w.s[1] - w.s[0] - task.traffic_config.car_length)
    assert tally.overtakes == 0
    assert abs(info["speed_kmh"] - SLOW_KMH) < 4.0  # matched the leaders' speed
    assert min(gaps) > idm_gap  # never closer than the IDM gap, on the way in included
    assert gaps[-1] < 3.0 * idm_gap  # but it closed up on them


def test_env_actions_follow_the_task_layout() -> None:
    rows = np.zeros((2, 5))
    rows[:, car.A_STEER] = [0.3, -0.2]
    rows[:, car.A_ACCEL] = [0.8, 0.0]
    rows[:, car.A_BRAKE] = [0.0, 0.5]
    pedal = DrivingEnv(track="oval", pedal=True).task
    np.testing.assert_allclose(env_actions(pedal, rows[:1]), [[0.3, 0.8]])
    np.testing.assert_allclose(env_actions(pedal, rows[1:]), [[-0.2, -0.5]])
    three = DrivingEnv(track="oval").task
    np.testing.assert_allclose(env_actions(three, rows[1:]), [[-0.2, 0.0, 0.5]])


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="speed_share"):
        TrafficExpertConfig(speed_share=1.5)
    with pytest.raises(ValueError, match="speed_limit_kmh"):
        TrafficExpertConfig(speed_limit_kmh=0.0)


def test_laps_g_track_among_five_opponents_without_contact() -> None:
    summary, _ = expert_drive("g-track-1", 1, 90.0, None, 0, expert="traffic",
                              env_id="kerb/Traffic-v0")  # fmt: skip
    assert summary["laps"] == 1 and not summary["off_track"]
    assert summary["collision_events"] == 0
    assert summary["overtakes"] >= 1
    assert summary["max_speed_kmh"] <= 90.0


def test_dagger_binds_the_traffic_expert_to_a_vector_env() -> None:
    import kerb
    from kerb.agents.dagger import expert_source
    from kerb.errors import ConfigError

    venv = kerb.make_vec("kerb/Traffic-v0", 4, track="oval", pedal=True, speed_limit_kmh=90.0)
    venv.reset(seed=0)
    actions = expert_source("traffic", venv)()
    assert actions.shape == (4, 2)
    assert np.all(actions[:, 1] > 0.0)  # standing at the start: every car accelerates
    two = kerb.make_vec("kerb/Traffic-v0", 4, track="random", tracks_at_once=2)
    with pytest.raises(ConfigError, match="tracks_at_once=1"):
        expert_source("traffic", two)


def test_the_follower_keeps_its_lane_and_queues_instead_of_passing() -> None:
    """``follower`` is the traffic driver that never changes lane: among the 5 slower
    opponents of kerb/Traffic-v0 on ``test`` it laps without contact and passes nobody."""
    summary, _ = expert_drive(
        "test", laps=1, speed_limit_kmh=90.0, render=None, expert="follower",
        env_id="kerb/Traffic-v0",
    )  # fmt: skip
    assert summary["laps"] == 1 and not summary["off_track"]
    assert summary["collision_events"] == 0
    assert summary["overtakes"] == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"lanes": ()}, "lanes"), ({"lanes": (1.0,)}, "lanes"), ({"lanes": (0.0,), "home_lane": 1},
     "home_lane")],
)  # fmt: skip
def test_bad_lanes_are_named(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TrafficExpertConfig(**kwargs)


def test_the_follower_keeps_its_longer_headway_and_the_p_controllers_speed_cap() -> None:
    """Behind a slow car in its lane the follower settles at its own IDM gap (5 m + 1.5 s),
    never passes, and never throttles more nor brakes less than the P-controller would."""
    from kerb.agents.experts import PController, PControllerConfig
    from kerb.agents.traffic_expert import FOLLOWER_MIN_GAP_M, FOLLOWER_TIME_GAP_S

    env, _ = _oval_with([(80.0, 1)])
    follower = TrafficExpert(TrafficExpertConfig.named("follower", 90.0))
    pc = PController(PControllerConfig(speed_limit_kmh=90.0))
    task = env.task
    w = task.world
    tally = TrafficTally(task)
    gaps = []
    for _ in range(2000):  # 40 s
        action = follower.act(task)[0]
        _, pc_accel, pc_brake = pc.act(env.scr_sensors())
        assert action[1] <= pc_accel + 1e-9 and action[2] >= pc_brake - 1e-9
        _, _, _, _, info = env.step(action)
        tally.update()
        assert not info["collision"]
        gaps.append(w.s[1] - w.s[0] - task.traffic_config.car_length)
    v_lead = SLOW_KMH / 3.6
    gap = FOLLOWER_MIN_GAP_M + v_lead * FOLLOWER_TIME_GAP_S
    assert tally.overtakes == 0 and abs(info["speed_kmh"] - SLOW_KMH) < 4.0
    assert min(gaps) > gap and gaps[-1] < 1.5 * gap


def test_the_convoy_drives_eight_cars_in_single_file_round_test_without_contact() -> None:
    """``convoy`` at the wheel of all 8 cars of kerb/MultiCar-v0 from a single-file grid on
    ``test``: every car a lap on the road, no contact, on the centre line."""
    from kerb.envs.parallel_env import MultiCarParallelEnv

    env = MultiCarParallelEnv(
        8, track="test", start="start_line", grid="single_file", pedal=True, max_laps=1,
        speed_limit_kmh=90.0, off_track="remove",
    )  # fmt: skip
    convoy = TrafficExpert(TrafficExpertConfig.named("convoy", 90.0))
    env.reset(seed=0)
    last: dict = {}
    while env.agents:
        acts = convoy.act(env.task)
        _, _, _, _, infos = env.step({a: acts[env.agent_index[a]] for a in env.agents})
        for a, info in infos.items():
            assert not info["collision"] and not info["off_track"]
            assert abs(info["track_pos"]) < 0.25
            last[a] = info
    assert len(last) == 8 and all(info["laps"] == 1 for info in last.values())


def test_without_a_curve_plan_the_p_controllers_cap_is_needed() -> None:
    with pytest.raises(ValueError, match="ray_speed_cap"):
        TrafficExpertConfig(curve_plan=False)
    with pytest.raises(ValueError, match="unknown traffic demonstrator"):
        TrafficExpertConfig.named("racer", 90.0)


def test_the_followers_speed_cap_reads_the_tasks_own_rangefinders() -> None:
    """With straight ahead as the first of 19 rays (the rest 30-90 degrees aside) the follower
    caps its pedals by the P-controller over those angles: on the oval's 600 m straight it
    passes 60 km/h, where reading the default angles' front rays (sideways here) would hold it
    at the P-controller's 40 km/h floor."""
    from kerb.agents.experts import PController, PControllerConfig

    angles = (0.0, *[sign * a for a in (30, 40, 50, 60, 70, 75, 80, 85, 90) for sign in (1, -1)])
    env = DrivingEnv(
        track="oval", start="start_line", speed_limit_kmh=90.0, track_angles_deg=angles
    )
    env.reset(seed=0)
    follower = TrafficExpert(TrafficExpertConfig.named("follower", 90.0))
    pc = PController(PControllerConfig(speed_limit_kmh=90.0), track_angles_deg=angles)
    speeds = []
    for _ in range(600):  # 12 s
        action = follower.act(env.task)[0]
        _, pc_accel, pc_brake = pc.act(env.scr_sensors())
        assert action[1] <= pc_accel + 1e-9 and action[2] >= pc_brake - 1e-9
        _, _, _, _, info = env.step(action)
        speeds.append(info["speed_kmh"])
    assert max(speeds) > 60.0
