"""DAgger with recurrent networks: windows cut from each sub-environment's time series, an
LSTM refit that learns a label only memory gives, the glimpse locations trained by REINFORCE on
the imitation error alone, and an exact resume of the acting state."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from steer1d import Steer1D

from kerb.agents.dagger import DAggerAgent, DAggerConfig
from kerb.agents.imitation import BCConfig
from kerb.agents.sequence_imitation import (
    SequenceFit,
    _windows_loss,
    sequence_windows,
    train_sequence_regression,
)
from kerb.errors import ConfigError
from kerb.nets.compose import NetSpec, build_actor

ONE = (np.array([-1.0], np.float32), np.array([1.0], np.float32))


def test_windows_cut_each_sub_environments_time_series() -> None:
    # 2 sub-environments, 7 steps (rows t * 2 + b), windows of 3: 2 whole ones each.
    np.testing.assert_array_equal(
        sequence_windows(14, 2, 3), [[0, 2, 4], [6, 8, 10], [1, 3, 5], [7, 9, 11]]
    )
    with pytest.raises(ValueError, match="whole steps"):
        sequence_windows(13, 2, 3)


def delayed_sign_task(steps: int, envs: int, seed: int) -> tuple[np.ndarray, ...]:
    """Observations x_t in {-1, 1}, labels x_{t-1} (0 at an episode start), episodes of 10
    steps: only a network with memory can fit the labels."""
    rng = np.random.default_rng(seed)
    x = rng.choice([-1.0, 1.0], (steps, envs)).astype(np.float32)
    starts = np.zeros((steps, envs), bool)
    starts[::10] = True
    y = np.vstack([np.zeros((1, envs), np.float32), x[:-1]])
    y[starts] = 0.0
    return x.reshape(-1, 1), y.reshape(-1, 1), starts.reshape(-1)


def test_an_lstm_refit_learns_a_label_that_needs_memory() -> None:
    obs, labels, starts = delayed_sign_task(400, 4, seed=0)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = build_actor(NetSpec("lstm", hidden=(16,), rnn_hidden=16), (1,), *ONE)
    config = BCConfig(hidden=(16,), epochs=60, patience=60, lr=1e-2, batch_size=128, seed=1)
    model, history = train_sequence_regression(obs, labels, starts, 4, net, config,
                                               SequenceFit(seq_len=10, burn_in=0))  # fmt: skip
    # The labels' variance is 0.9; a network without memory can do no better than that.
    assert history.best_val_loss < 0.05
    test_obs, test_labels, test_starts = delayed_sign_task(40, 1, seed=7)
    with torch.no_grad():
        pred, _, _ = model(torch.as_tensor(test_obs)[:, None], model.initial_state(1),
                           torch.as_tensor(test_starts)[:, None])  # fmt: skip
    np.testing.assert_allclose(pred[:, 0].numpy(), test_labels, atol=0.3)


def test_only_reinforce_trains_where_the_glimpses_look() -> None:
    spec = NetSpec("glimpse", hidden=(16,), rnn_hidden=16, glimpse_patch=4, glimpse_scales=2)
    net = build_actor(spec, (16, 16, 3), *ONE)
    net.core.generator = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.integers(0, 255, (6, 3, 16, 16, 3)).astype(np.uint8))
    labels = torch.as_tensor(rng.uniform(-1, 1, (6, 3, 1)).astype(np.float32))
    starts = torch.zeros(6, 3, dtype=torch.bool)
    for weight, moves in ((0.0, False), (1.0, True)):
        net.zero_grad(set_to_none=True)
        fit = SequenceFit(seq_len=6, burn_in=0, reinforce_weight=weight)
        loss, _ = _windows_loss(net, obs, labels, starts, fit, glimpse=True)
        loss.backward()
        grad = net.core.location.weight.grad
        assert (grad is not None and float(grad.abs().sum()) > 0) == moves
        assert float(net.core.what.weight.grad.abs().sum()) > 0


def test_a_backprop_glimpse_student_is_refit_by_the_imitation_loss_alone() -> None:
    """``glimpse_learn=backprop``: the refit adds no REINFORCE (the baseline gets no gradient)
    and the imitation loss moves where the glimpses look."""
    spec = NetSpec("glimpse", hidden=(16,), rnn_hidden=16, glimpse_patch=4, glimpse_scales=2,
                   glimpse_learn="backprop")  # fmt: skip
    net = build_actor(spec, (16, 16, 3), *ONE)
    assert net.core.backprop_location
    net.core.generator = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.integers(0, 255, (6, 3, 16, 16, 3)).astype(np.uint8))
    labels = torch.as_tensor(rng.uniform(-1, 1, (6, 3, 1)).astype(np.float32))
    starts = torch.zeros(6, 3, dtype=torch.bool)
    loss, _ = _windows_loss(net, obs, labels, starts, SequenceFit(seq_len=6, burn_in=0),
                            glimpse=False)  # fmt: skip
    loss.backward()
    assert float(net.core.location.weight.grad.abs().sum()) > 0
    assert net.core.baseline.weight.grad is None
    cfg = DAggerConfig(net="glimpse", glimpse_learn="backprop")
    assert cfg.spec.glimpse_learn == "backprop"
    with pytest.raises(ConfigError, match="glimpse_learn"):
        DAggerConfig(net="glimpse", glimpse_learn="gradient")


def make_recurrent(seed: int = 0) -> tuple[DAggerAgent, Steer1D]:
    cfg = DAggerConfig(net="lstm", seed=seed, rounds=3, round_steps=320, rnn_hidden=8,
                       regression=BCConfig(hidden=(8,), epochs=3, patience=3),
                       seq=SequenceFit(seq_len=8, burn_in=2))  # fmt: skip
    env = Steer1D(8, seed=3)
    agent = DAggerAgent(env.single_observation_space, env.single_action_space, cfg, num_envs=8)
    agent.bind_expert(lambda: np.clip(-2.0 * env.obs(), -1.0, 1.0))
    return agent, env


def test_a_recurrent_student_refits_by_windows_and_resumes_exactly() -> None:
    agent, env = make_recurrent()
    obs = env.obs()
    metrics = []
    for _ in range(60):
        a = agent.act(obs, explore=True)
        nobs, r, te, tr, final = env.step(a)
        agent.observe(obs, a, r, final, te, tr)
        metrics.append(agent.update())
        obs = nobs
    assert [m["charts/round"] for m in metrics if m] == [0.0]
    starts = agent.labels.starts.reshape(60, 8)
    assert starts[0].all() and starts[1:].sum() > 0  # the first step and every new episode
    fresh, _ = make_recurrent(seed=4)
    fresh.load_state_dict(agent.state_dict())
    fresh.load_buffer_state(agent.buffer_state())
    np.testing.assert_array_equal(fresh.labels.starts, agent.labels.starts)
    for _ in range(3):  # the carried state gives the same actions step after step
        np.testing.assert_array_equal(fresh.act(obs, explore=False), agent.act(obs, explore=False))
    with pytest.raises(ConfigError, match="unknown net"):
        dataclasses.replace(agent.config, net="transformer")
    with pytest.raises(ConfigError, match="burn_in"):
        SequenceFit(seq_len=4, burn_in=4)
