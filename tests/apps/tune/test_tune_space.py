"""The search spaces of kerb tune: their file, their draws, and the tuned defaults in them."""

from __future__ import annotations

import optuna
import pytest

from kerb.apps import defaults
from kerb.apps.tune.rungs import validation_score
from kerb.apps.tune.space import Param, override_text, sample, searched_algos, space
from kerb.apps.tune.study import baseline_point, plan_rungs
from kerb.errors import ConfigError
from kerb.train.config import make_run_config

ENVS = ("kerb/LaneKeeping-v0", "kerb/Traffic-v0", "kerb/MultiCar-v0", "kerb/LaneKeepingPixels-v0")


def test_every_space_names_the_algorithms_it_has():
    assert {"ppo", "ddac", "dqn"} <= set(searched_algos())
    with pytest.raises(ConfigError, match="no search space for --algo qlearning.*ppo"):
        space("qlearning")


@pytest.mark.parametrize("env_id", ENVS)
def test_every_tuned_default_is_a_point_of_its_space(env_id):
    """The first trial of a search is the default: it must be drawable."""
    for algo in set(defaults.algos_for(env_id)) & set(searched_algos()):
        tuned = defaults.tuned(algo, env_id)
        run = make_run_config(algo, env_id, {}, base=tuned.base)
        point = baseline_point(space(algo), run)
        assert set(point) == {p.key for p in space(algo)}


def test_baseline_point_reads_the_run_and_the_env_defaults():
    env = {"track": "random", "new_track_every": 500}
    agent = {"hidden": [32, 32], "gamma": 0.995}
    base = {"steps": 1000, "train": {"num_envs": 4}, "env": env, "agent": agent}
    run = make_run_config("ppo", "kerb/LaneKeeping-v0", {"lr": "0.002"}, base=base)
    point = baseline_point(space("ppo"), run)
    assert point["lr"] == 0.002 and point["gamma"] == 0.995
    assert point["hidden"] == "[32,32]"  # lists travel as JSON text
    assert point["epochs"] == 4  # not in the base: PPOConfig's own default
    assert point["env.initial_speed_kmh"] == 0.0  # not set: the env's own default
    assert point["env.new_track_every"] == 500


def test_a_default_outside_the_space_is_named():
    p = Param("lr", "log_uniform", (1e-4, 1e-3))
    with pytest.raises(ConfigError, match=r"lr=0.5 is outside .*\[0.0001, 0.001\]"):
        p.optuna_value(0.5)
    c = Param("hidden", "choice", ([32, 32], [64, 64]))
    with pytest.raises(ConfigError, match=r"hidden=\[16,16\] is not one of"):
        c.optuna_value((16, 16))


def test_draws_are_override_texts_in_the_space_and_repeat_with_the_seed():
    params = (
        Param("lr", "log_uniform", (1e-4, 1e-2)),
        Param("epochs", "int", (1, 4)),
        Param("hidden", "choice", ([32, 32], [64, 64])),
        Param("env.initial_speed_kmh", "choice", (0.0, 100.0)),
    )

    def draws(seed):
        study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
        return [sample(params, study.ask()) for _ in range(20)]

    first = draws(3)
    assert first == draws(3)
    for point in first:
        assert 1e-4 <= float(point["lr"]) <= 1e-2
        assert point["epochs"] in {"1", "2", "3", "4"}
        assert point["hidden"] in {"[32,32]", "[64,64]"}
        assert point["env.initial_speed_kmh"] in {"0.0", "100.0"}
    assert len({p["hidden"] for p in first}) == 2


def test_override_texts():
    assert override_text((64, 64)) == "[64,64]"
    assert override_text(True) == "true"
    assert override_text(0.001) == "0.001"
    assert override_text("relu") == "relu"


def test_validation_score_by_hand():
    full = {"laps_mean": 3.0, "mean_speed_kmh": 84.0}
    assert validation_score(full, 3, 90.0) == 84.0
    # 6 km/h over the limit counts as 6 under it.
    assert validation_score({"laps_mean": 3.0, "mean_speed_kmh": 96.0}, 3, 90.0) == 84.0
    # One lap of three: a third of the speed.
    assert validation_score({"laps_mean": 1.0, "mean_speed_kmh": 90.0}, 3, 90.0) == 30.0
    assert validation_score({"laps_mean": 3.0, "mean_speed_kmh": 150.0}, 3, None) == 150.0
    assert validation_score({"laps_mean": 0.0, "mean_speed_kmh": 40.0}, 3, 90.0) == 0.0


def test_rungs_follow_the_validation_evaluations():
    assert plan_rungs(12_000_000, 4_000_000) == (4_000_000, 8_000_000, 12_000_000)
    assert plan_rungs(10_000, 4_000) == (4_000, 8_000, 10_000)
    with pytest.raises(ConfigError, match="eval_every > 0"):
        plan_rungs(10_000, 0)
