"""kerb/MultiCar-v0 as a PettingZoo ParallelEnv: the API test, the start grid against hand
geometry, cars leaving the road removed or put back, the mixed mode, seeding."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import kerb
from kerb.envs.core import GRID_GAP, RESPAWN_CLEAR
from kerb.envs.parallel_env import MultiCarParallelEnv
from kerb.sim import car
from kerb.sim.scr_fields import SLICES


def test_passes_pettingzoo_parallel_api_test() -> None:
    env = kerb.make_parallel("kerb/MultiCar-v0", num_cars=4, track="oval", max_steps=300)
    parallel_api_test(env, num_cycles=400)


def test_grid_is_two_columns_and_the_opponents_sensor_sees_the_car_ahead() -> None:
    # The 'oval' is 15 m wide: columns at t = +-3.75 m, rows GRID_GAP apart, staggered by half.
    env = MultiCarParallelEnv(4, track="oval")
    obs, infos = env.reset(seed=0)
    assert sorted(obs) == ["car_0", "car_1", "car_2", "car_3"]
    assert all(o.shape == (65,) for o in obs.values())
    w = env.task.world
    length = env.task.track.length
    behind = (-w.s[:4]) % length
    np.testing.assert_allclose(behind, [0.0, 8.0, 16.0, 24.0], atol=1e-6)
    assert GRID_GAP == 16.0
    np.testing.assert_allclose(w.t[:4], [3.75, -3.75, 3.75, -3.75], atol=1e-6)
    # car_1 sees car_0 8 m ahead and 7.5 m to the left: sqrt(8^2 + 7.5^2) = 10.97 m.
    seen = w.sensors[1, SLICES["opponents"]]
    assert seen.min() == pytest.approx(np.hypot(8.0, 7.5), abs=0.05)


def test_a_single_file_grid_is_on_the_centre_line_grid_gap_apart() -> None:
    env = MultiCarParallelEnv(4, track="oval", grid="single_file")
    env.reset(seed=0)
    w = env.task.world
    behind = (-w.s[:4]) % env.task.track.length
    np.testing.assert_allclose(behind, [0.0, 16.0, 32.0, 48.0], atol=1e-6)
    np.testing.assert_allclose(w.t[:4], 0.0, atol=1e-9)
    # car_1 sees car_0 straight ahead (sector 18 holds bearing 0) and car_2 straight behind
    # (sector 0 holds 180 degrees), 16 m centre to centre.
    seen = w.sensors[1, SLICES["opponents"]]
    assert seen[18] == pytest.approx(16.0, abs=0.05)
    assert seen[0] == pytest.approx(16.0, abs=0.05)
    assert np.sum(seen < 199.0) == 2
    with pytest.raises(ValueError, match="grid must be one of two_columns, single_file"):
        MultiCarParallelEnv(4, track="oval", grid="diamond")


def _steer_off(env: MultiCarParallelEnv, steps: int) -> tuple[list, list]:
    """car_0 at full left lock and full throttle, the others braking; the step outputs."""
    outs = []
    for _ in range(steps):
        acts = {a: np.array([0.0, -1.0], dtype=np.float32) for a in env.agents}
        if "car_0" in acts:
            acts["car_0"] = np.array([1.0, 1.0], dtype=np.float32)
        outs.append(env.step(acts))
        if "car_0" not in env.agents:
            break
    return outs, list(env.agents)


def test_a_car_that_leaves_the_road_is_removed_and_parked() -> None:
    env = MultiCarParallelEnv(3, track="oval", pedal=True)
    env.reset(seed=0)
    outs, agents = _steer_off(env, 500)
    _, rewards, terms, truncs, _ = outs[-1]
    assert terms["car_0"] and not truncs["car_0"]
    assert rewards["car_0"] < -5.0  # the off-track penalty (10) on its last step
    assert agents == ["car_1", "car_2"]
    w = env.task.world
    far = np.hypot(w.state[0, car.X], w.state[0, car.Y])
    assert far > 1000.0 and w.state[0, car.VX] == 0.0  # parked out of the others' way
    obs, *_ = env.step({a: np.array([0.0, -1.0], dtype=np.float32) for a in env.agents})
    assert sorted(obs) == ["car_1", "car_2"]


def test_with_off_track_reset_the_car_is_put_back_clear_of_the_others() -> None:
    env = MultiCarParallelEnv(3, track="oval", pedal=True, off_track="reset")
    env.reset(seed=0)
    for _ in range(500):
        acts = {a: np.array([0.0, -1.0], dtype=np.float32) for a in env.agents}
        acts["car_0"] = np.array([1.0, 1.0], dtype=np.float32)
        _, rewards, terms, truncs, infos = env.step(acts)
        if infos["car_0"]["respawned"]:
            break
    assert infos["car_0"]["respawned"] and not terms["car_0"] and not truncs["car_0"]
    assert rewards["car_0"] < -5.0
    assert env.agents == ["car_0", "car_1", "car_2"]
    w = env.task.world
    length = env.task.track.length
    gap = np.abs((w.s[1:3] - w.s[0] + 0.5 * length) % length - 0.5 * length)
    assert gap.min() >= RESPAWN_CLEAR
    assert abs(w.t[0]) < 1e-6 and w.state[0, car.VX] == 0.0


def test_mixed_mode_scripted_cars_drive_behind_the_learnt_ones() -> None:
    env = MultiCarParallelEnv(2, num_scripted=3, track="oval", opponent_speed_kmh=(60.0, 60.0))
    obs, _ = env.reset(seed=0)
    assert sorted(obs) == ["car_0", "car_1"]
    for _ in range(400):  # 8 s; the learnt cars drive at half throttle
        env.step({a: np.array([0.0, 0.5, 0.0], dtype=np.float32) for a in env.agents})
    v = env.task.world.state[:5, car.VX] * 3.6
    assert np.all(v[2:] > 20.0)  # the scripted cars pulled away from the grid
    assert env.task.world.collided[:5].sum() == 0


def test_same_seed_same_drive() -> None:
    def run(seed: int) -> np.ndarray:
        env = MultiCarParallelEnv(3, track="random", pedal=True, start="random")
        env.reset(seed=seed)
        rng = np.random.default_rng(0)
        for _ in range(50):
            env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})
        return env.state()

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_bad_arguments_name_the_problem() -> None:
    with pytest.raises(ValueError, match="off_track must be one of remove, reset"):
        MultiCarParallelEnv(2, off_track="explode")
    with pytest.raises(ValueError, match="num_cars must be a positive integer"):
        MultiCarParallelEnv(0)
    env = MultiCarParallelEnv(2, track="oval")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action for car_1"):
        env.step({"car_0": np.zeros(3, dtype=np.float32)})
    with pytest.raises(ValueError, match="unknown parallel env id"):
        kerb.make_parallel("kerb/LaneKeeping-v0")


def test_gymnasium_make_points_to_the_many_car_apis_and_make_vec_has_a_sub_env_per_car() -> None:
    import gymnasium as gym

    with pytest.raises(ValueError, match="kerb.make_parallel"):
        gym.make("kerb/MultiCar-v0")
    venv = kerb.make_vec("kerb/MultiCar-v0", 16, track="oval")
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (16, 65)  # 2 groups of 8 cars in one world
    assert venv.task.num_groups == 2 and venv.task.world.num_cars == 16
    with pytest.raises(ValueError, match="multiple of learnt_cars=8"):
        kerb.make_vec("kerb/MultiCar-v0", 12, track="oval")
