"""kerb train --algo irl: the projection-method driver over DDAC on the env's reward terms."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kerb.apps.cli import main
from kerb.envs.rewards import TERMS, V_REF_MPS
from kerb.train.irl_driver import IRL_FEATURES, _expert_act, reward_weights, rollout_features

ENV = {"track": "oval", "pedal": True, "speed_limit_kmh": 90.0}


def test_reward_weights_weigh_only_the_features() -> None:
    w = reward_weights(np.array([1.0, -0.5, -0.25, -2.0, -3.0]))
    assert set(w) == set(TERMS)
    assert [w[f] for f in IRL_FEATURES] == [1.0, -0.5, -0.25, -2.0, -3.0]
    assert all(v == 0.0 for k, v in w.items() if k not in IRL_FEATURES)


def test_expert_feature_expectations_are_discounted_progress_on_the_road() -> None:
    mu = rollout_features("kerb/LaneKeeping-v0", ENV, "oval", _expert_act(ENV), 400, 0.99)
    along, off_centre, lateral, over, off = mu
    # Progress: at most sum_t 0.99^t * v / V_ref with v below the 90 km/h limit.
    bound = (1 - 0.99**400) / (1 - 0.99) * (90 / 3.6) / V_REF_MPS
    assert 0.0 < along < bound
    assert off == 0.0 and over > -0.05 and off_centre <= 0.0 and lateral <= 0.0


def test_irl_runs_resumes_and_reports_weights(capsys, tmp_path) -> None:
    out = tmp_path / "irl"
    argv = ["train", "--algo", "irl", "--expert", "pcontroller", "--env", "kerb/LaneKeeping-v0",
            "--out", str(out), "--json", "iterations=1", "iteration_steps=600", "warm_start=none",
            "rollout_steps=100", "num_envs=2", "eval_every=0", "checkpoint_every_s=0",
            "env.track=oval", "env.pedal=true", "env.speed_limit_kmh=90"]  # fmt: skip
    assert main(argv) == 0
    log = json.loads(capsys.readouterr().out)
    assert log["features"] == list(IRL_FEATURES) and len(log["margins"]) == 2
    assert len(log["iterations"]) == 2 and len(log["learnt_weights"]) == len(IRL_FEATURES)
    assert np.linalg.norm(log["learnt_weights"]) == pytest.approx(1.0)
    saved = json.loads((out / "irl.json").read_text())
    assert saved["margins"] == log["margins"]
    latest = out / "iter_0" / "checkpoints" / "latest"
    stamp = latest.stat().st_mtime_ns
    # Started again, it reuses the finished RL problems and reproduces the same result.
    assert main(["train", "--resume", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["margins"] == log["margins"] and latest.stat().st_mtime_ns == stamp
    assert main(["eval", str(out / "iter_1"), "--track", "oval", "--max-laps", "1"]) == 0


def test_warm_start_begins_each_problem_from_the_nearest_policy(tmp_path) -> None:
    import torch

    from kerb.train.checkpoint import load_checkpoint
    from kerb.train.config import make_train_config
    from kerb.train.irl_driver import IRLConfig, irl_train

    cfg = make_train_config(
        "irl", "kerb/LaneKeeping-v0",
        {"steps": 1, "num_envs": 2, "eval_every": 0, "checkpoint_every_s": 0}, ENV,
    )  # fmt: skip
    # Past DDAC's 5,000 learning_starts: the first problem's networks have been updated.
    irl = IRLConfig(iterations=1, iteration_steps=6_000, rollout_steps=100, warm_start="nearest")
    log = irl_train(cfg, irl, tmp_path / "irl", progress=False)
    first, second = log["iterations"]
    assert first["warm_start_from"] is None
    assert second["warm_start_from"] == first["run_dir"]
    assert isinstance(log["stalled"], bool)
    # The second problem's actor started from the first's: its step-0 checkpoint holds it.
    source = load_checkpoint(first["run_dir"], "latest", with_buffer=False).agent_state
    start = load_checkpoint(second["run_dir"], 0, with_buffer=False).agent_state
    init = load_checkpoint(first["run_dir"], 0, with_buffer=False).agent_state
    assert any(not torch.equal(source[k], init[k]) for k in source if k.startswith("actor."))
    for key in (k for k in source if k.startswith("actor.")):
        assert torch.equal(source[key], start[key]), key
    assert any(not torch.equal(source[k], start[k]) for k in source if k.startswith("critic0."))


def test_clone_warm_start_begins_from_the_demonstrator_and_holds_it_in_warmup(tmp_path) -> None:
    import torch

    from kerb.train.checkpoint import load_checkpoint
    from kerb.train.config import make_train_config
    from kerb.train.irl_driver import CLONE_DIR, IRLConfig, irl_train

    cfg = make_train_config(
        "irl", "kerb/LaneKeeping-v0",
        {"steps": 1, "num_envs": 2, "eval_every": 0, "checkpoint_every_s": 0}, ENV,
    )  # fmt: skip
    irl = IRLConfig(iterations=1, iteration_steps=6_000, rollout_steps=100, warm_start="clone",
                    clone_rounds=2, clone_round_steps=400)  # fmt: skip
    root = tmp_path / "irl"
    log = irl_train(cfg, irl, root, progress=False)
    assert log["clone_run_dir"] == str(root / CLONE_DIR)
    clone = load_checkpoint(root / CLONE_DIR, "latest", with_buffer=False).agent_state
    for it in log["iterations"]:
        assert it["warm_start_from"] == str(root / CLONE_DIR)
        assert it["value"] == pytest.approx(np.dot(it["weights"], it["mu"]))
        assert it["expert_value"] == pytest.approx(np.dot(it["weights"], log["mu_expert"]))
        # 250 critic steps, inside the 10,000-step actor warm-up: the actor is still the
        # clone while the critic has learnt.
        end = load_checkpoint(it["run_dir"], "latest", with_buffer=False).agent_state
        start = load_checkpoint(it["run_dir"], 0, with_buffer=False).agent_state
        for name in (k for k in end if k.startswith("actor.")):
            assert torch.equal(end[name], clone["model." + name.removeprefix("actor.")]), name
        assert any(not torch.equal(end[k], start[k]) for k in end if k.startswith("critic0."))


def test_irl_config_names_bad_warm_starts_and_reads_old_booleans() -> None:
    from kerb.train.irl_driver import IRLConfig

    assert IRLConfig(warm_start=True).warm_start == "nearest"
    assert IRLConfig(warm_start="false").warm_start == "none"
    with pytest.raises(ValueError, match="warm_start must be one of none, nearest, clone"):
        IRLConfig(warm_start="expert")
