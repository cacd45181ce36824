"""key=value overrides, TrainConfig checks and the config.yaml round trip."""

from __future__ import annotations

import pytest
from train_helpers import small_run

from kerb.agents.registry import make_agent
from kerb.train.config import (
    ConfigError,
    TrainConfig,
    default_steps,
    make_train_config,
    parse_value,
    read_run_config,
    split_overrides,
    write_run_config,
)


def test_overrides_split_between_train_env_and_agent() -> None:
    train, env, agent = split_overrides(
        ["num_envs=4", "steps=1e5", "env.track=oval", "env.max_laps=none", "lr=3e-4",
         "hidden=64,64", "env.obs_keys=[speedX, angle]", "checkpoint_every_s=30"]
    )  # fmt: skip
    assert train == {"num_envs": 4, "steps": 100_000, "checkpoint_every_s": 30.0}
    assert env == {"track": "oval", "max_laps": None, "obs_keys": ("speedX", "angle")}
    assert agent == {"lr": "3e-4", "hidden": "64,64"}


def test_parse_value_types() -> None:
    assert parse_value("true", bool) is True
    assert parse_value("1_000", int) == 1000
    assert parse_value("null", int | None) is None
    assert parse_value("default", str | tuple[str, ...]) == "default"
    assert parse_value("{progress: 2}", tuple[tuple[str, float], ...]) == (("progress", 2.0),)
    with pytest.raises(ValueError, match="integer"):
        parse_value("2.5", int)


@pytest.mark.parametrize(
    ("pairs", "message"),
    [
        (["env.trak=oval"], "unknown env option 'trak'"),
        (["num_envs=two"], "num_envs=two"),
        (["lr"], "not of the form key=value"),
        (["lr=1", "lr=2"], "given twice"),
        (["env_kwargs=x"], "env.KEY=VALUE"),
    ],
)
def test_bad_overrides_are_named(pairs: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        split_overrides(pairs)


def test_invalid_values_and_env_options_are_named() -> None:
    with pytest.raises(ConfigError, match="num_envs=0"):
        make_train_config("dqn", "kerb/LaneKeeping-v0", {"num_envs": 0}, {})
    with pytest.raises(ConfigError, match="gear"):
        make_train_config("dqn", "kerb/LaneKeeping-v0", {}, {"gear": "sideways"})
    with pytest.raises(ConfigError, match="unknown env id"):
        make_train_config("dqn", "kerb/Nope-v0", {}, {})
    with pytest.raises(ConfigError, match="pass --steps"):
        default_steps("nope", "kerb/LaneKeeping-v0")
    assert default_steps("dqn", "kerb/LaneKeeping-v0") > 0


def test_unknown_agent_option_is_named_by_the_registry() -> None:
    cfg, _ = small_run()
    import kerb

    venv = kerb.make_vec(cfg.env_id, 1)
    with pytest.raises(ValueError, match="learning_rat"):
        make_agent("dqn", venv.single_observation_space, venv.single_action_space, 1,
                   {"learning_rat": "1"})  # fmt: skip


def test_config_yaml_round_trip(tmp_path) -> None:
    cfg, overrides = small_run(extra=["env.reward_weights={speed_along: 2.0}", "env.max_laps=null"])
    import kerb

    venv = kerb.make_vec(cfg.env_id, 1, **cfg.env_options)
    agent = make_agent("dqn", venv.single_observation_space, venv.single_action_space, 1,
                       overrides)  # fmt: skip
    write_run_config(tmp_path, cfg, overrides, agent.config)
    run = read_run_config(tmp_path)
    assert run.train == cfg
    assert run.agent_overrides == overrides
    assert run.agent["hidden"] == [32, 32]
    assert dict(run.train.env_kwargs)["reward_weights"] == (("speed_along", 2.0),)


def test_config_yaml_errors(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="not a kerb run directory"):
        read_run_config(tmp_path)
    (tmp_path / "config.yaml").write_text("train: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        read_run_config(tmp_path)
    (tmp_path / "config.yaml").write_text("train:\n  algo: dqn\n  stepz: 3\n")
    with pytest.raises(ConfigError, match="stepz"):
        read_run_config(tmp_path)


def test_train_config_defaults_evaluate_on_the_held_out_track() -> None:
    from kerb.sim.layouts import HELD_OUT_TRACK

    assert TrainConfig(algo="dqn").eval_track == HELD_OUT_TRACK


def test_env_options_are_checked_by_building_the_env() -> None:
    with pytest.raises(ConfigError, match="unknown reward term"):
        make_train_config("dqn", "kerb/LaneKeeping-v0", {}, {"reward_weights": (("x", 1.0),)})
    with pytest.raises(ConfigError, match="atlantis"):
        make_train_config("dqn", "kerb/LaneKeeping-v0", {}, {"track": "atlantis"})
