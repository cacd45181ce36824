"""The tuned defaults table: every pair builds, ``kerb train`` uses it, the recommended
algorithm per env, and settings another one forces are chosen and said."""

from __future__ import annotations

import json

import pytest

from kerb.apps import defaults
from kerb.apps.cli import main
from kerb.apps.protocol import TRAINING_ENV
from kerb.train.config import ConfigError, kerb_env_ids, make_run_config

PAIRS = [(algo, env) for env in kerb_env_ids() for algo in defaults.algos_for(env)]


def test_every_simulator_env_has_tuned_defaults_and_a_recommended_algorithm() -> None:
    from kerb.envs.registration import ENV_IDS

    for env_id in ENV_IDS:
        assert defaults.recommended(env_id) in defaults.algos_for(env_id)
    assert defaults.recommended("kerb/LaneKeeping-v0") == "ppo"
    assert defaults.recommended("kerb/LaneKeepingFlicker-v0") == "drqn"


@pytest.mark.parametrize(("algo", "env_id"), PAIRS)
def test_every_tuned_pair_builds_a_run(algo: str, env_id: str) -> None:
    tuned = defaults.tuned(algo, env_id)
    run = make_run_config(algo, env_id, base=tuned.base)
    assert run.train.steps == tuned.steps
    for key, value in tuned.train.items():
        assert getattr(run.train, key) == value
    assert set(run.train.env_options) >= set(tuned.env)


def test_the_measured_pairs_name_their_evidence_and_it_exists() -> None:
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    measured = [defaults.tuned(a, e) for a, e in PAIRS if defaults.tuned(a, e).evidence]
    assert {(t.algo, t.env_id) for t in measured} >= {
        ("ddac", "kerb/LaneKeeping-v0"),
        ("dqn", "kerb/LaneKeeping-v0"),
        ("dagger", "kerb/LaneKeeping-v0"),
        ("drqn", "kerb/LaneKeepingFlicker-v0"),
    }
    for t in measured:
        assert (root / t.evidence).is_file(), t.evidence


def test_the_demo_and_the_protocol_read_the_table() -> None:
    from kerb.apps.demo import demo_run_config

    run = demo_run_config()
    tuned = defaults.tuned("ppo", "kerb/LaneKeeping-v0")
    assert run.train.algo == "ppo"
    assert run.train.steps == tuned.steps == 16_000_000
    assert run.train.time_limit_s == pytest.approx(540.0 / 3)  # 3 seeds share 9 minutes
    assert defaults.tuned("ddac", "kerb/LaneKeeping-v0").env == TRAINING_ENV


def test_kerb_train_without_algo_uses_the_recommended_one(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    argv = ["train", "--env", "kerb/LaneKeeping-v0", "--out", str(out), "--steps", "200",
            "--json", "--no-progress", "num_envs=4", "eval_every=0", "n_steps=5",
            "minibatches=1", "epochs=1", "checkpoint_every_s=0"]  # fmt: skip
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["algo"] == "ppo"
    assert "--algo ppo on kerb/LaneKeeping-v0 (its tuned default)" in captured.err
    saved = (out / "config.yaml").read_text()
    assert "speed_limit_kmh: 90.0" in saved and "new_track_every: 1000" in saved
    assert "gamma: 0.995" in saved


def test_tuned_tracks_at_once_beyond_num_envs_is_fitted_and_said(tmp_path, capsys) -> None:
    """Racing-v0's DAgger drives 4 circuits at once over 8 cars: with 2 cars it drives 2."""
    base = defaults.tuned("dagger", "kerb/Racing-v0").base
    run = make_run_config("dagger", "kerb/Racing-v0", ["num_envs=2"], base=base)
    assert run.train.env_options["tracks_at_once"] == 2
    assert any("tracks_at_once=2: num_envs=2 drives at most 2" in n for n in run.notes)


def test_tracks_at_once_set_by_the_user_beyond_num_envs_is_refused(tmp_path) -> None:
    with pytest.raises(ConfigError, match="env.tracks_at_once=8 needs num_envs of at least 8"):
        make_run_config(
            "ppo", "kerb/LaneKeeping-v0", ["num_envs=4", "env.tracks_at_once=8"],
            base=defaults.tuned("ppo", "kerb/LaneKeeping-v0").base,
        )  # fmt: skip


def test_a_forced_env_setting_is_chosen_and_said(tmp_path, capsys) -> None:
    tuned = defaults.tuned("ddac", "kerb/LaneKeeping-v0")
    run = make_run_config("ddac", "kerb/LaneKeeping-v0", ["env.track=oval"], base=tuned.base)
    assert run.train.env_options["new_track_every"] == 0
    assert "new_track_every=0: track='oval' is not redrawn" in run.notes
    argv = ["train", "--algo", "ddac", "--env", "kerb/LaneKeeping-v0", "--out",
            str(tmp_path / "r"), "--steps", "50", "--no-progress", "env.track=oval",
            "eval_every=0", "num_envs=1"]  # fmt: skip
    assert main(argv) == 0
    assert "kerb train: new_track_every=0: track='oval' is not redrawn" in capsys.readouterr().err
    assert "new_track_every=0" in (tmp_path / "r" / "config.yaml").read_text().split("forced:")[1]
    with pytest.raises(ConfigError, match="new_track_every=2000 contradicts"):
        make_run_config(
            "ddac", "kerb/LaneKeeping-v0", ["env.track=oval", "env.new_track_every=2000"]
        )


def test_an_unknown_env_id_is_named_before_any_budget(tmp_path, capsys) -> None:
    assert main(["train", "--env", "kerb/NoSuch-v0", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "unknown env id 'kerb/NoSuch-v0'; the kerb env ids: kerb/LaneKeeping-v0" in err
    assert "step budget" not in err


def test_a_pair_without_tuned_defaults_asks_for_steps(tmp_path, capsys) -> None:
    argv = ["train", "--algo", "qlearning", "--env", "kerb/Traffic-v0", "--out", str(tmp_path)]
    assert main(argv) == 2
    assert "no tuned default for --algo qlearning on kerb/Traffic-v0" in capsys.readouterr().err


def test_the_paper_cells_take_their_full_budgets_from_the_table() -> None:
    from kerb.apps.experiments.paper_cells import paper_jobs

    jobs = paper_jobs("full", ("test",))
    lane, flicker, pixels = (
        "kerb/LaneKeeping-v0",
        "kerb/LaneKeepingFlicker-v0",
        "kerb/LaneKeepingPixels-v0",
    )
    assert jobs["ddac"].steps == defaults.steps("ddac", lane)
    assert jobs["dqn"].steps == defaults.steps("dqn", lane)
    assert jobs["drqn_flicker"].steps == defaults.steps("drqn", flicker)
    assert jobs["cnn"].steps == defaults.steps("dagger", pixels)
    dagger = defaults.tuned("dagger", lane)
    assert jobs["dagger"].steps == dagger.agent["rounds"] * dagger.agent["round_steps"]
