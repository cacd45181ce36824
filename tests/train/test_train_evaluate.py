"""Evaluation metrics, learning-curve plots and the logger."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from train_helpers import small_run

from kerb.agents.experts import PController
from kerb.sim import car
from kerb.sim.scr_fields import COL
from kerb.train.evaluate import METRIC_KEYS, evaluate, load_agent, summarize
from kerb.train.logger import Logger, read_metrics
from kerb.train.loop import train
from kerb.train.plot import plot_curves

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory) -> list:
    root = tmp_path_factory.mktemp("runs")
    dirs = []
    for name, algo, seed in (("dqn0", "dqn", 0), ("dqn1", "dqn", 1), ("ddac0", "ddac", 0)):
        cfg, agent = small_run(algo, steps=1500, extra=[f"seed={seed}"])
        train(cfg, agent, root / name, progress=False)
        dirs.append(root / name)
    return dirs


class ExpertAgent:
    """The P-controller behind the Agent protocol's act (a known-good driver for evaluate)."""

    algo = "expert"
    discrete = False
    config = None

    def __init__(self, env) -> None:
        self.env = env
        self.expert = PController()

    def act(self, obs, *, explore: bool):
        return self.expert.act(self.env.unwrapped.scr_sensors())[None].astype("float32")


def test_evaluate_a_run_directory(run_dirs) -> None:
    result = evaluate(run_dirs[0], track="oval", episodes=2, max_laps=1)
    for key in METRIC_KEYS:
        assert isinstance(result[key], float), key
    assert result["laps_completed"] == [r["laps"] for r in result["per_episode"]]
    assert len(result["per_episode"]) == 2 and result["checkpoint_step"] == 1500
    per = result["per_episode"]
    assert result["off_track_rate"] == np.mean([r["off_track"] for r in per])
    for r in per:
        # The mean speed agrees with the progress over the episode's time (measured here: 0.995;
        # below 1 when the car leaves at an angle), and the greedy policy steers smoothly
        # (measured 0.001; uniformly random steering tiles give 0.32).
        progress_kmh = r["distance_m"] / (r["steps"] * 0.02) * 3.6
        assert 0.9 < progress_kmh / r["mean_speed_kmh"] <= 1.01
        assert r["steer_jerk"] < 0.05
    # Deterministic: a noiseless env from the start line gives the same episode twice.
    assert result["per_episode"][0]["return"] == result["per_episode"][1]["return"]
    json.dumps(result)
    agent, cfg = load_agent(run_dirs[0])
    assert agent.algo == "dqn" and cfg.eval_track == "test"


def test_evaluate_the_expert_gives_sane_driving_metrics() -> None:
    from kerb.train.evaluate import make_eval_env

    holder = ExpertAgent(None)
    env = make_eval_env("kerb/LaneKeeping-v0", track="oval", max_laps=1, agent=holder)
    holder.env = env
    result = evaluate(holder, "kerb/LaneKeeping-v0", "oval", 1, max_laps=1, env=env)
    assert result["laps_completed"] == [1] and result["off_track_rate"] == 0.0
    assert 40.0 < result["mean_speed_kmh"] < 100.0
    assert 0.0 < result["mean_abs_track_pos"] < 0.5
    assert 0.0 < result["steer_jerk"] < 0.05
    assert 0.5 < result["lateral_accel_mean"] < 10.0
    # One lap of the 2205 m oval, and no other car to touch.
    assert 2.2 < result["distance_km"] < 2.3
    assert result["collisions"] == 0 and result["collisions_per_km"] == 0.0
    assert result["collision_events"] == 0 and result["collision_events_per_km"] == 0.0
    assert "collisions_per_km" not in METRIC_KEYS  # it can be None; the loop logs floats


def test_judged_episodes_start_at_rest_whatever_the_training_started_at() -> None:
    from kerb.train.evaluate import make_eval_env

    trained = {"track": "random", "new_track_every": 500, "tracks_at_once": 4,
               "initial_speed_kmh": 120.0, "speed_limit_kmh": 90.0,
               "track_width_m": (10.0, 16.0)}  # fmt: skip
    env = make_eval_env("kerb/LaneKeeping-v0", env_kwargs=trained, track="oval", max_laps=1,
                        agent=ExpertAgent(None))  # fmt: skip
    cfg = env.unwrapped.config
    assert cfg.initial_speed_kmh == 0.0 and cfg.start == "start_line" and cfg.track == "oval"
    assert cfg.speed_limit_kmh == 90.0 and cfg.new_track_every == 0
    assert cfg.track_width_m == (12.0, 12.0)
    env.reset(seed=0)
    assert env.unwrapped.world.state[0, car.VX] == 0.0


class RamAgent:
    """Straight down the start straight at 72 km/h, whatever is in the way."""

    algo = "ram"
    discrete = False
    config = None

    def __init__(self, env) -> None:
        self.env = env

    def act(self, obs, *, explore: bool):
        err = 72.0 - self.env.unwrapped.scr_sensors()[COL["speedX"]]
        return np.array([[0.0, np.clip(err, 0.0, 1.0), np.clip(-err, 0.0, 1.0)]], np.float32)


class StandingCarAhead(gym.Wrapper):
    """kerb/Traffic-v0 with opponent 1 standing 30 m ahead of the ego car on the centreline
    after every reset, the others 1 km and more further on, none of them driving off."""

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        task = self.env.unwrapped.task
        w = task.world
        n = w.num_cars
        s = np.array([30.0] + [1000.0 + 40.0 * k for k in range(n - 2)])
        w.place(np.arange(1, n), s, np.zeros(n - 1), np.zeros(n - 1))
        task.opponent_target_speed[1:] = 0.0
        return task.observe()[0], task.info(0)


def test_collisions_per_km_is_the_collisions_over_the_distance_of_the_records() -> None:
    base = gym.make(
        "kerb/Traffic-v0", disable_env_checker=True, track="oval", start="start_line",
        max_laps=1, max_steps=200, initial_speed_kmh=72.0,
    ).unwrapped  # fmt: skip
    env = StandingCarAhead(base)
    agent = RamAgent(env)
    result = evaluate(agent, "kerb/Traffic-v0", "oval", 2, max_laps=1, env=env)
    eps = result["per_episode"]
    assert all(r["collisions"] > r["collision_events"] >= 1 for r in eps)
    km = sum(r["distance_m"] for r in eps) / 1000.0
    assert result["distance_km"] == pytest.approx(km) and 0.0 < km < 0.2
    assert result["collisions"] == sum(r["collisions"] for r in eps)
    assert result["collisions_per_km"] == pytest.approx(result["collisions"] / km)
    assert result["collision_events"] == sum(r["collision_events"] for r in eps)
    assert result["collision_events_per_km"] == pytest.approx(result["collision_events"] / km)
    json.dumps(result)


def test_collisions_per_km_is_none_without_progress() -> None:
    record = {
        "return": 0.0, "laps": 0, "off_track": False, "mean_abs_track_pos": 0.0,
        "mean_speed_kmh": 0.0, "max_speed_kmh": 0.0, "steer_jerk": 0.0,
        "lateral_accel_mean": 0.0, "distance_m": 0.0, "collisions": 3, "collision_events": 1,
    }  # fmt: skip
    out = summarize([record, record])
    assert out["distance_km"] == 0.0 and out["collisions"] == 6 and out["collision_events"] == 2
    assert out["collisions_per_km"] is None and out["collision_events_per_km"] is None
    assert out["best_lap_s"] is None and out["best_flying_lap_s"] is None


def test_best_and_flying_laps_are_over_every_episode() -> None:
    record = {
        "return": 0.0, "laps": 3, "off_track": False, "mean_abs_track_pos": 0.0,
        "mean_speed_kmh": 90.0, "max_speed_kmh": 99.0, "steer_jerk": 0.0,
        "lateral_accel_mean": 0.0, "distance_m": 9000.0, "collisions": 0, "collision_events": 0,
    }  # fmt: skip
    first = {**record, "lap_times_s": [40.5, 36.2, 36.9]}
    second = {**record, "laps": 1, "lap_times_s": [39.0]}
    out = summarize([first, second])
    assert out["best_lap_s"] == 36.2 and out["best_flying_lap_s"] == 36.2
    out = summarize([{**first, "lap_times_s": [35.0, 36.2]}, second])
    # The standing-start lap is a best lap, never a flying one.
    assert out["best_lap_s"] == 35.0 and out["best_flying_lap_s"] == 36.2


def test_plot_writes_a_png(run_dirs, tmp_path) -> None:
    out = tmp_path / "curves.png"
    # Throughput is logged by every run (an episode return only once an episode ends).
    result = plot_curves(run_dirs, out, metric="charts/steps_per_s")
    assert out.read_bytes()[:8] == PNG
    assert sorted(g["runs"] for g in result["groups"]) == [1, 2]
    plot_curves(run_dirs, tmp_path / "returns.png")
    names = [f"arm {i}" for i in range(len(run_dirs))]
    named = plot_curves(run_dirs, tmp_path / "n.png", metric="charts/steps_per_s", labels=names)
    assert {g["label"] for g in named["groups"]} <= set(names)
    with pytest.raises(ValueError, match="labels"):
        plot_curves(run_dirs, tmp_path / "n.png", labels=names[:1])
    plot_curves(run_dirs[:1], tmp_path / "t.png", metric="losses/td", x="wall_time_s")
    with pytest.raises(ValueError, match="no run has logged"):
        plot_curves(run_dirs, tmp_path / "x.png", metric="charts/nope")


def test_logger_merges_a_step_and_cuts_back_on_resume(tmp_path) -> None:
    with Logger(tmp_path, tensorboard=False) as log:
        log.log(10, {"charts/a": 1.0}, 0.1)
        log.log(10, {"losses/b": 2.0}, 0.2)
        log.log(20, {"charts/a": float("nan")}, 0.3)
        log.log(30, {"charts/a": 3.0}, 0.4)
        with pytest.raises(ValueError, match="namespaced"):
            log.log(40, {"a": 1.0}, 0.5)
    rows = read_metrics(tmp_path)
    assert rows[0] == {"step": 10, "wall_time_s": 0.2, "charts/a": 1.0, "losses/b": 2.0}
    assert rows[1]["charts/a"] is None
    with Logger(tmp_path, resume_step=20, tensorboard=False) as log:
        with pytest.raises(ValueError, match="after step 20"):
            log.log(15, {"charts/a": 1.0}, 1.0)
        log.log(25, {"charts/a": 5.0}, 1.0)
    assert [r["step"] for r in read_metrics(tmp_path)] == [10, 20, 25]
    with pytest.raises(ValueError, match="exists already"):
        Logger(tmp_path, tensorboard=False)


def test_evaluating_on_an_env_with_other_observations_is_a_named_error(run_dirs) -> None:
    with pytest.raises(ValueError, match=r"shape \(29,\).*kerb/Traffic-v0 gives \(65,\)"):
        evaluate(run_dirs[0], env_id="kerb/Traffic-v0", track="oval", max_laps=1)


def test_a_run_saved_by_an_older_kerb_loads_with_its_own_agent_config(run_dirs, tmp_path) -> None:
    import shutil

    import yaml

    old = tmp_path / "old"
    shutil.copytree(run_dirs[0], old)
    doc = yaml.safe_load((old / "config.yaml").read_text())
    # Written before the `net` field existed, with a learning rate that is no longer the default.
    del doc["agent"]["net"]
    doc["agent"]["lr"] = 0.00123
    (old / "config.yaml").write_text(yaml.safe_dump(doc))
    agent, _ = load_agent(old)
    assert agent.config.lr == 0.00123 and agent.config.net == "mlp"
    assert evaluate(old, track="oval", max_laps=1)["checkpoint_step"] == 1500


def test_eval_budget_grows_with_the_track() -> None:
    """A lap's step budget: 9,000 steps, or the track's length at 12 m/s where that is more."""
    from kerb.sim.track import Track
    from kerb.train.evaluate import EVAL_STEPS_PER_LAP, eval_steps_per_lap

    assert eval_steps_per_lap("random") == EVAL_STEPS_PER_LAP
    assert eval_steps_per_lap("no-such-track") == EVAL_STEPS_PER_LAP
    for name in ("test", "oval"):
        length = Track.load(name).length
        expected = max(EVAL_STEPS_PER_LAP, int(np.ceil(length / 12.0 / 0.02)))
        assert eval_steps_per_lap(name) == expected
    assert eval_steps_per_lap("oval") > EVAL_STEPS_PER_LAP  # 2,205 m: more than 180 s at 12 m/s
