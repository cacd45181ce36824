"""key=value overrides, TrainConfig checks and the config.yaml round trip."""

from __future__ import annotations

import pytest
from train_helpers import small_run

from kerb.agents.registry import make_agent
from kerb.train.config import (
    ConfigError,
    RunConfig,
    TrainConfig,
    make_agent_config,
    make_run_config,
    make_train_config,
    read_run_config,
    split_overrides,
    write_run_config,
)


def test_overrides_split_between_train_env_and_agent() -> None:
    pairs = ["num_envs=4", "steps=1e5", "env.track=oval", "env.max_laps=none", "lr=3e-4",
             "hidden=64,64", "env.obs_keys=[speedX, angle]", "checkpoint_every_s=30"]  # fmt: skip
    train, env, agent = split_overrides(pairs)
    assert train == {"num_envs": "4", "steps": "1e5", "checkpoint_every_s": "30"}
    assert agent == {"lr": "3e-4", "hidden": "64,64"}
    run = make_run_config("dqn", "kerb/LaneKeeping-v0", pairs)
    assert (run.train.num_envs, run.train.steps, run.train.checkpoint_every_s) == (4, 100_000, 30.0)
    assert run.train.env_options == {"track": "oval", "max_laps": None,
                                     "obs_keys": ("speedX", "angle")}  # fmt: skip
    assert run.agent.lr == 3e-4 and run.agent.hidden == (64, 64)


def test_env_and_agent_keys_share_one_vocabulary() -> None:
    """The same text means the same value for a loop, an env and an agent key."""
    run = make_run_config(
        "ddac", "kerb/LaneKeeping-v0",
        ["env.obs_keys=[angle,trackPos]", "obs_keys=[angle,trackPos]", "env.max_laps=~",
         "grad_clip=~", "env.track=oval"],
    )  # fmt: skip
    assert run.train.env_options["obs_keys"] == ("angle", "trackPos")
    assert run.agent.obs_keys == ("angle", "trackPos")
    assert run.train.env_options["max_laps"] is None and run.agent.grad_clip is None
    with pytest.raises(ConfigError, match="grad_clip='': Input should be a valid number"):
        make_agent_config("ddac", {"grad_clip": ""})
    with pytest.raises(ConfigError, match="eval_every='': Input should be a valid integer"):
        make_run_config("ddac", "kerb/LaneKeeping-v0", ["eval_every="])


@pytest.mark.parametrize(
    ("pairs", "message"),
    [
        (["env.trak=oval"], "unknown env option 'trak'"),
        (["lr"], "not of the form key=value"),
        (["lr=1", "lr=2"], "given twice"),
        (["env_kwargs=x"], "env.KEY=VALUE"),
    ],
)
def test_bad_overrides_are_named(pairs: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make_run_config("dqn", "kerb/LaneKeeping-v0", pairs)


def test_a_bad_loop_value_is_named() -> None:
    with pytest.raises(ConfigError, match="num_envs='two'"):
        make_run_config("dqn", "kerb/LaneKeeping-v0", ["num_envs=two"])


def test_invalid_values_and_env_options_are_named() -> None:
    with pytest.raises(ConfigError, match="num_envs=0"):
        make_train_config("dqn", "kerb/LaneKeeping-v0", {"num_envs": 0}, {})
    with pytest.raises(ConfigError, match="gear"):
        make_train_config("dqn", "kerb/LaneKeeping-v0", {}, {"gear": "sideways"})
    with pytest.raises(ConfigError, match="unknown env id"):
        make_train_config("dqn", "kerb/Nope-v0", {}, {})


def test_unknown_agent_option_is_named_by_the_registry() -> None:
    cfg, _ = small_run()
    import kerb

    venv = kerb.make_vec(cfg.env_id, 1)
    with pytest.raises(ConfigError, match="learning_rat"):
        make_agent("dqn", venv.single_observation_space, venv.single_action_space, 1,
                   {"learning_rat": "1"})  # fmt: skip


def test_config_yaml_round_trip(tmp_path) -> None:
    cfg, overrides = small_run(extra=["env.reward_weights={speed_along: 2.0}", "env.max_laps=null"])
    agent, _ = make_agent_config("dqn", overrides, train=cfg)
    write_run_config(tmp_path, RunConfig(cfg, agent))
    run = read_run_config(tmp_path)
    assert run.train == cfg
    assert run.agent == agent
    assert run.agent.hidden == (32, 32)
    assert dict(run.train.env_kwargs)["reward_weights"] == (("speed_along", 2.0),)


OLD_DAGGER_CONFIG = """# kerb run (written by kerb 0.1.0)
kerb_version: 0.1.0
train:
  algo: dagger
  env_id: kerb/LaneKeeping-v0
  steps: 2400
  seed: 3
  num_envs: 2
  env_kwargs:
    track: oval
    pedal: true
agent_overrides:
  hidden: 16,16
  rounds: '2'
agent:
  seed: 3
  expert: pcontroller
  rounds: 2
  round_steps: 1200
  schedule: linear
  decay: 0.5
  hidden:
  - 16
  - 16
  lr: 0.001
  batch_size: 256
  epochs: 30
  val_fraction: 0.1
  patience: 4
  weight_decay: 0.0
"""


def test_a_config_written_by_kerb_0_1_0_loads(tmp_path) -> None:
    (tmp_path / "config.yaml").write_text(OLD_DAGGER_CONFIG)
    run = read_run_config(tmp_path)
    assert run.train.seed == 3 and run.train.env_options == {"track": "oval", "pedal": True}
    assert run.agent.rounds == 2 and run.agent.regression.hidden == (16, 16)
    assert run.agent.regression.patience == 4


def test_a_config_of_a_newer_format_is_refused_naming_the_version(tmp_path) -> None:
    (tmp_path / "config.yaml").write_text(
        "kerb_version: 9.0.0\nconfig_format: 99\ntrain:\n  algo: dqn\n"
    )
    with pytest.raises(ConfigError, match="written by kerb 9.0.0 .*upgrade kerb"):
        read_run_config(tmp_path)


def test_an_unreadable_old_config_names_the_version_that_wrote_it(tmp_path) -> None:
    (tmp_path / "config.yaml").write_text(
        "kerb_version: 0.1.0\ntrain:\n  algo: dqn\nagent:\n  bogus_field: 1\n"
    )
    with pytest.raises(ConfigError, match=r"written by kerb 0.1.0.*bogus_field"):
        read_run_config(tmp_path)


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


def test_an_old_config_gets_the_layout_its_weights_were_built_with(tmp_path) -> None:
    """kerb 0.1.0 saved ``obs_keys: auto`` and guessed the layout from the vector's size: the
    migration writes that guess out, so the saved weights are rebuilt with the same layout."""
    (tmp_path / "config.yaml").write_text(
        "kerb_version: 0.1.0\ntrain:\n  algo: darqn\n  env_kwargs:\n    track: oval\n"
        "agent:\n  net: soft_attention\n  obs_keys: auto\n"
    )
    run = read_run_config(tmp_path)
    assert run.agent.net == "soft_attention" and run.agent.obs_keys == "default"


def test_a_format_2_soft_attention_keeps_its_map_without_coordinates(tmp_path) -> None:
    """Format 2 had no coordinate channels on the attention map: such a run is read with
    ``attention_coords: false`` (its weights have that width), a new one gets them."""
    text = (
        "kerb_version: 0.2.0\nconfig_format: {fmt}\ntrain:\n  algo: darqn\n  env_id: "
        "kerb/LaneKeepingPixels-v0\n  env_kwargs:\n    track: oval\nagent:\n  net: soft_attention\n"
    )
    (tmp_path / "config.yaml").write_text(text.format(fmt=2))
    assert read_run_config(tmp_path).agent.attention_coords is False
    (tmp_path / "config.yaml").write_text(text.format(fmt=3))
    assert read_run_config(tmp_path).agent.attention_coords is True
