"""DAgger and behaviour cloning as training-loop agents: who acts, what is learnt, resume."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from steer1d import Steer1D

from kerb.agents.base import Agent
from kerb.agents.dagger import REGRESSION, BCAgent, DAggerAgent, DAggerConfig
from kerb.agents.imitation import BCConfig
from kerb.agents.registry import make_agent

CFG = DAggerConfig(
    rounds=4, round_steps=800, regression=BCConfig(hidden=(16,), epochs=60, patience=8)
)


def make(cfg: DAggerConfig = CFG, cls: type = DAggerAgent) -> tuple[DAggerAgent, Steer1D]:
    env = Steer1D(8, seed=3)
    agent = cls(env.single_observation_space, env.single_action_space, cfg, num_envs=8)
    # A known linear demonstrator steering back to the centre: u = clip(-2 x, -1, 1).
    agent.bind_expert(lambda: np.clip(-2.0 * env.obs(), -1.0, 1.0))
    return agent, env


def drive(agent: DAggerAgent, env: Steer1D, steps: int) -> list[dict[str, float]]:
    rounds = []
    obs = env.obs()
    for _ in range(steps):
        a = agent.act(obs, explore=True)
        nobs, r, te, tr, final = env.step(a)
        agent.observe(obs, a, r, final, te, tr)
        metrics = agent.update()
        if metrics:
            rounds.append(metrics)
        obs = nobs
    return rounds


def test_dagger_hands_control_over_and_learns_the_demonstrator() -> None:
    agent, env = make()
    assert isinstance(agent, Agent)
    rounds = drive(agent, env, 4 * 100)
    assert [m["charts/epsilon"] for m in rounds] == pytest.approx([1.0, 2 / 3, 1 / 3, 0.0])
    # The demonstrator acted in about epsilon of the 800 transitions of each round.
    for m in rounds:
        eps = m["charts/epsilon"]
        assert abs(m["charts/expert_share"] - eps) <= 4 * np.sqrt(eps * (1 - eps) / 800) + 1e-9
    assert agent.round == 4 and len(agent.labels) == 3200
    # Across the states the rounds visited (5th to 95th percentile):
    seen, _ = agent.labels.as_arrays()
    low, high = np.percentile(seen[:, 0], [5, 95])
    x = np.linspace(low, high, 17, dtype=np.float32)[:, None]
    learnt = agent.act(x, explore=False)
    np.testing.assert_allclose(learnt, -2.0 * x, atol=0.1)


def test_bc_lets_the_demonstrator_drive_every_round() -> None:
    agent, env = make(dataclasses.replace(CFG, schedule="expert"), cls=BCAgent)
    assert agent.algo == "bc" and agent.config.schedule == "expert"
    rounds = drive(agent, env, 2 * 100)
    assert [m["charts/expert_share"] for m in rounds] == [1.0, 1.0]


def test_resume_restores_network_labels_and_round() -> None:
    agent, env = make()
    drive(agent, env, 150)
    state = agent.state_dict()
    labels = {k: v.copy() for k, v in agent.buffer_state().items()}
    fresh, _ = make(dataclasses.replace(CFG, seed=9))
    fresh.load_state_dict(state)
    fresh.load_buffer_state(labels)
    x = np.linspace(-1, 1, 7, dtype=np.float32)[:, None]
    np.testing.assert_array_equal(fresh.act(x, explore=False), agent.act(x, explore=False))
    assert fresh.round == agent.round == 1 and fresh.env_steps == agent.env_steps
    for k, v in agent.buffer_state().items():
        np.testing.assert_array_equal(fresh.buffer_state()[k], v)
    with pytest.raises(ValueError, match="shape"):
        fresh.load_state_dict({**state, "counters": torch.zeros(3, dtype=torch.int64)})


def test_training_without_a_demonstrator_is_a_clear_error() -> None:
    env = Steer1D(2, seed=0)
    agent = make_agent("dagger", env.single_observation_space, env.single_action_space, 2, {})
    with pytest.raises(ValueError, match="--expert pcontroller"):
        agent.act(env.obs(), explore=True)
    with pytest.raises(ValueError, match="unknown expert"):
        DAggerConfig(expert="human")
    with pytest.raises(ValueError, match="schedule"):
        DAggerConfig(schedule="cosine")


def test_rounds_that_do_not_divide_by_the_batch_keep_their_length() -> None:
    # 8 sub-environments, rounds of 100 transitions: a round ends mid vector step, and the
    # overshoot counts towards the next one, so 4 rounds fit exactly in 400 transitions.
    regression = dataclasses.replace(CFG.regression, epochs=2)
    agent, env = make(dataclasses.replace(CFG, round_steps=100, regression=regression))
    rounds = drive(agent, env, 50)
    assert len(rounds) == 4 and agent.round == 4


def test_the_refit_is_a_nested_config_with_dagger_defaults() -> None:
    # The regression fields of kerb 0.1 (flat, with DAgger's own defaults) are one nested
    # BCConfig now: same effective values, and the refit draws from the agent's seed.
    cfg = DAggerConfig(seed=5)
    assert cfg.regression == REGRESSION == BCConfig(epochs=30, patience=4)
    assert cfg.bc == dataclasses.replace(REGRESSION, seed=5)
    assert (cfg.bc.hidden, cfg.bc.lr, cfg.bc.batch_size) == ((64, 64), 1e-3, 256)
    assert (cfg.bc.val_fraction, cfg.bc.weight_decay) == (0.1, 0.0)
    env = Steer1D(2, seed=0)
    spaces = (env.single_observation_space, env.single_action_space)
    agent = make_agent("bc", *spaces, 2, {"regression.hidden": "[8, 8]", "regression.lr": "3e-4"})
    assert agent.config.regression.hidden == (8, 8) and agent.config.bc.lr == 3e-4
    assert agent.config.regression.epochs == 30 and agent.config.schedule == "expert"
    assert [m.out_features for m in agent.model.modules() if hasattr(m, "out_features")][:2] == [
        8,
        8,
    ]
    with pytest.raises(ValueError, match="epochs"):
        make_agent("dagger", *spaces, 2, {"regression.epochs": "0"})
