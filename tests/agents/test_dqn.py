"""DQN: learns a tiny steering task with and without replay, is deterministic, resumes exactly;
the DQN / double-DQN targets match hand computations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from steer1d import Steer1D, evaluate, interrupted_run, run

import kerb
from kerb.agents.base import Agent
from kerb.agents.dqn import DQNAgent, DQNConfig
from kerb.agents.losses import dqn_loss, dqn_target
from kerb.envs.actions import ActionTiling

TILES = np.linspace(-1.0, 1.0, 5)


def evaluate_tiles(act, num_envs: int = 64) -> float:  # noqa: ANN001
    return evaluate(act, num_envs, TILES)


def small_config(**kw: object) -> DQNConfig:
    base = DQNConfig(
        hidden=(32, 32),
        lr=1e-3,
        batch_size=64,
        learning_starts=400,
        train_every=2,
        epsilon_decay_steps=1500,
        tau=0.02,
        gamma=0.9,
    )
    return replace(base, **kw)


def make(cfg: DQNConfig, num_envs: int = 8, env_seed: int = 0) -> tuple[DQNAgent, Steer1D]:
    env = Steer1D(num_envs, env_seed, TILES)
    return DQNAgent(env.single_observation_space, env.single_action_space, cfg, num_envs), env


@pytest.mark.parametrize("replay", [True, False])
def test_dqn_learns_the_steering_task(replay: bool) -> None:
    agent, env = make(small_config(replay=replay))
    zero = evaluate_tiles(lambda o: np.full(len(o), 2))
    rng = np.random.default_rng(0)
    random = evaluate_tiles(lambda o: rng.integers(0, 5, len(o)))
    run(agent, env, 500)
    learnt = evaluate_tiles(lambda o: agent.act(o, explore=False))
    assert zero < -12 and random < -12
    assert learnt > -5.0, (learnt, zero, random)


def test_online_mode_updates_on_the_latest_transitions() -> None:
    agent, env = make(small_config(replay=False, learning_starts=0, train_every=2), num_envs=8)
    assert agent.buffer.capacity == 8
    obs = env.obs()
    a = agent.act(obs, explore=True)
    nobs, r, te, tr, final = env.step(a)
    agent.observe(obs, a, r, final, te, tr)
    batch = agent.buffer.recent(agent.buffer.capacity)
    np.testing.assert_array_equal(batch["obs"].numpy(), obs)
    np.testing.assert_array_equal(batch["next_obs"].numpy(), final)
    metrics = agent.update()
    assert agent.updates == 4 and metrics["charts/updates"] == 4.0


def test_protocol_and_tiling() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", num_envs=2, track="training")
    cfg = DQNConfig(steer_tiles=(-0.3, 0.0, 0.3), pedal_tiles=(0.0, 1.0))
    agent = DQNAgent(venv.single_observation_space, venv.single_action_space, cfg, 2)
    assert isinstance(agent, Agent) and agent.algo == "dqn" and agent.discrete
    assert agent.num_actions == 6 == cfg.tiling.n
    assert cfg.tiling == ActionTiling(steer=(-0.3, 0.0, 0.3), pedal=(0.0, 1.0))
    obs, _ = venv.reset(seed=0)
    a = agent.act(obs, explore=True)
    assert a.shape == (2,) and a.dtype == np.int64 and np.all((a >= 0) & (a < 6))
    q = agent.policy()(torch.as_tensor(obs))
    assert q.shape == (2, 6)
    with pytest.raises(ValueError, match="tiles"):
        DQNConfig(steer_tiles=(2.0,))


def test_epsilon_decays_linearly_over_transitions() -> None:
    agent, env = make(small_config(epsilon_decay_steps=80, epsilon_end=0.1), num_envs=8)
    assert agent.epsilon == 1.0
    run(agent, env, 5)
    assert agent.epsilon == pytest.approx(1.0 - 0.9 * 40 / 80)
    run(agent, env, 10)
    assert agent.epsilon == pytest.approx(0.1)


def params(agent: DQNAgent) -> list[torch.Tensor]:
    return [p.detach().clone() for p in agent.q_net.parameters()]


def test_same_seed_same_actions_and_updates_other_seed_differs() -> None:
    a1, e1 = make(small_config(seed=3, learning_starts=100))
    a2, e2 = make(small_config(seed=3, learning_starts=100))
    a3, e3 = make(small_config(seed=4, learning_starts=100))
    acts1, acts2, acts3 = run(a1, e1, 60), run(a2, e2, 60), run(a3, e3, 60)
    assert a1.updates > 0
    np.testing.assert_array_equal(np.stack(acts1), np.stack(acts2))
    for p, q in zip(params(a1), params(a2), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert not np.array_equal(np.stack(acts1), np.stack(acts3))
    assert any(not torch.equal(p, q) for p, q in zip(params(a1), params(a3), strict=True))


@pytest.mark.parametrize("replay", [True, False])
def test_state_round_trip_continues_identically(replay: bool) -> None:
    cfg = small_config(learning_starts=100, replay=replay, target_update="hard")
    cfg = replace(cfg, target_update_every=50)
    straight, fresh, acts_straight, acts_split = interrupted_run(make, cfg, other_seed=99)
    np.testing.assert_array_equal(acts_straight, acts_split)
    assert fresh.updates == straight.updates > 0
    for p, q in zip(params(straight), params(fresh), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    for p, q in zip(straight.target_net.parameters(), fresh.target_net.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_load_state_dict_rejects_mismatches() -> None:
    agent, _ = make(small_config())
    other, _ = make(small_config(hidden=(16, 32)))
    with pytest.raises(ValueError, match=r"q_net\.encoder\.net\.0\.weight"):
        agent.load_state_dict(other.state_dict())
    state = agent.state_dict()
    del state["counters"]
    with pytest.raises(ValueError, match="counters"):
        agent.load_state_dict(state)


def test_dqn_target_by_hand() -> None:
    reward = torch.tensor([1.0, 0.5])
    terminated = torch.tensor([0.0, 1.0])
    next_target = torch.tensor([[1.0, 3.0, 2.0], [5.0, 0.0, 0.0]])
    next_online = torch.tensor([[0.0, 0.0, 9.0], [0.0, 7.0, 0.0]])
    plain = dqn_target(reward, terminated, next_target, gamma=0.9)
    torch.testing.assert_close(plain, torch.tensor([1.0 + 0.9 * 3.0, 0.5]))
    double = dqn_target(reward, terminated, next_target, 0.9, next_q_online=next_online)
    # the online net picks tile 2 in the first row: the target net values it at 2.0
    torch.testing.assert_close(double, torch.tensor([1.0 + 0.9 * 2.0, 0.5]))


class TableQ(torch.nn.Module):
    """Q(s, .) = a fixed row per integer state (a lookup table)."""

    def __init__(self, table: list[list[float]]) -> None:
        super().__init__()
        self.table = torch.nn.Parameter(torch.tensor(table))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.table[obs[:, 0].long()]


def test_dqn_loss_by_hand_and_terminated_does_not_bootstrap() -> None:
    online = TableQ([[1.0, 2.0], [0.0, 4.0], [3.0, 1.0]])
    target = TableQ([[0.5, 0.5], [2.0, 10.0], [6.0, 8.0]])
    batch = {
        "obs": torch.tensor([[0.0], [0.0]]),
        "action": torch.tensor([1, 0]),
        "reward": torch.tensor([1.0, -1.0]),
        "next_obs": torch.tensor([[1.0], [2.0]]),
        "terminated": torch.tensor([0.0, 1.0]),
    }
    loss, metrics = dqn_loss(online, target, batch, gamma=0.5, double=True, huber=False)
    # row 0: online argmax at s'=1 is tile 1, target values it 10 -> y = 1 + 0.5 * 10 = 6,
    # Q(s, a=1) = 2; row 1 terminated -> y = -1, Q(s, a=0) = 1.
    expected = ((2.0 - 6.0) ** 2 + (1.0 - (-1.0)) ** 2) / 2
    assert float(loss.detach()) == pytest.approx(expected)
    assert float(metrics["charts/target_mean"]) == pytest.approx((6.0 - 1.0) / 2)
    plain, _ = dqn_loss(online, target, batch, gamma=0.5, double=False, huber=True)
    # max target at s'=1 is also 10 here; Huber on errors 4 and 2: (4 - 0.5 + 2 - 0.5) / 2
    assert float(plain.detach()) == pytest.approx((3.5 + 1.5) / 2)
    batch["reward"] = torch.tensor([1.0, 100.0])
    loss2, _ = dqn_loss(online, target, batch, gamma=0.5, double=True, huber=False)
    assert float(loss2.detach()) == pytest.approx(((2.0 - 6.0) ** 2 + (1.0 - 100.0) ** 2) / 2)
