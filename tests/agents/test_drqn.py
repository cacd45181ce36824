"""DRQN / DARQN: memory, the hidden-state reset, determinism, resume, glimpse REINFORCE."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from memory_task import ACTION_SPACE, OBS_SPACE, train_and_score
from steer1d import Steer1D, interrupted_run

from kerb.agents.base import Agent
from kerb.agents.dqn import DQNAgent, DQNConfig
from kerb.agents.drqn import DRQNAgent, DRQNConfig, dqn_agent
from kerb.agents.registry import make_agent

SMALL = DRQNConfig(
    hidden=(16,),
    rnn_hidden=16,
    seq_len=8,
    batch_size=16,
    learning_starts=200,
    train_every=8,
    epsilon_decay_steps=3000,
    lr=3e-3,
    buffer_size=8000,
    tau=0.05,
)


@pytest.mark.parametrize(("net", "mode", "burn_in"), [("lstm", "zero", 0), ("gru", "stored", 2)])
def test_recurrent_agent_remembers_a_cue_that_dqn_cannot(net: str, mode: str, burn_in: int) -> None:
    cfg = dataclasses.replace(SMALL, net=net, seq_mode=mode, burn_in=burn_in)
    drqn = DRQNAgent(OBS_SPACE, ACTION_SPACE, cfg, num_envs=8)
    assert isinstance(drqn, Agent)
    assert train_and_score(drqn, 1000, delay=3) == 1.0
    dqn_cfg = DQNConfig(
        hidden=(16, 16), batch_size=64, learning_starts=200, train_every=8,
        epsilon_decay_steps=3000, lr=3e-3, buffer_size=8000, tau=0.05,
    )  # fmt: skip
    dqn = DQNAgent(OBS_SPACE, ACTION_SPACE, dqn_cfg, num_envs=8)
    # The answer step looks the same whatever the cue: chance level, expected reward 0.
    assert abs(train_and_score(dqn, 1000, delay=3)) < 0.3


def _q_first_step(agent: DRQNAgent, obs: np.ndarray) -> torch.Tensor:
    starts = torch.ones(1, obs.shape[0], dtype=torch.bool)
    with torch.no_grad():
        q, _, _ = agent.q_net(torch.as_tensor(obs)[None], agent.q_net.initial_state(1), starts)
    return q[0]


def test_acting_state_resets_only_where_an_episode_starts() -> None:
    agent = DRQNAgent(OBS_SPACE, ACTION_SPACE, SMALL, num_envs=2)
    rng = np.random.default_rng(0)
    for _ in range(5):
        agent.act(rng.uniform(-1, 1, (2, 2)).astype(np.float32), explore=False)
    carried = agent.acting.state.clone()
    assert carried.abs().sum() > 0
    agent.start_episodes(np.array([True, False]))
    obs = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
    agent.act(obs, explore=False)
    # Row 0 restarted from zero: its state after one step is that of a fresh episode.
    fresh = DRQNAgent(OBS_SPACE, ACTION_SPACE, SMALL, num_envs=1)
    fresh.q_net.load_state_dict(agent.q_net.state_dict())
    fresh.act(obs[:1], explore=False)
    torch.testing.assert_close(agent.acting.state[0], fresh.acting.state[0])
    # Row 1 carried its state on: it differs from a fresh start on the same observation.
    fresh.start_episodes(np.array([True]))
    fresh.act(obs[1:], explore=False)
    assert not torch.allclose(agent.acting.state[1], fresh.acting.state[0])
    assert np.all(agent.acting.state_in[0] == 0.0) and np.any(agent.acting.state_in[1] != 0.0)


def test_observe_marks_ended_episodes_for_the_next_act() -> None:
    agent = DRQNAgent(OBS_SPACE, ACTION_SPACE, SMALL, num_envs=2)
    obs = np.full((2, 2), 0.5, dtype=np.float32)
    a = agent.act(obs, explore=True)
    agent.observe(obs, a, np.zeros(2), obs, np.array([True, False]), np.array([False, False]))
    agent.act(obs, explore=True)
    assert np.all(agent.acting.state_in[0] == 0.0) and np.any(agent.acting.state_in[1] != 0.0)


def test_evaluation_batches_of_one_get_their_own_state() -> None:
    agent = DRQNAgent(OBS_SPACE, ACTION_SPACE, SMALL, num_envs=4)
    agent.start_episodes(np.ones(1, dtype=np.bool_))
    obs = np.array([[1.0, 0.0]], dtype=np.float32)
    agent.act(obs, explore=False)
    assert agent.acting.state.shape == (1, agent.state_size)
    torch.testing.assert_close(
        agent.acting.state, _state_after(agent, obs), msg="a batch of one from the zero state"
    )


def _state_after(agent: DRQNAgent, obs: np.ndarray) -> torch.Tensor:
    starts = torch.ones(1, 1, dtype=torch.bool)
    with torch.no_grad():
        _, state, _ = agent.q_net(torch.as_tensor(obs)[None], agent.q_net.initial_state(1), starts)
    return state


def _make(cfg: DRQNConfig) -> tuple[DRQNAgent, Steer1D]:
    tiles = np.linspace(-1.0, 1.0, 5)
    env = Steer1D(4, seed=7, tiles=tiles)
    return DRQNAgent(env.single_observation_space, env.single_action_space, cfg, 4), env


@pytest.mark.parametrize("mode", ["zero", "stored"])
def test_same_seed_same_run_and_resume_continues_it_exactly(mode: str) -> None:
    cfg = dataclasses.replace(SMALL, learning_starts=100, seq_mode=mode, burn_in=2)
    straight, resumed, acts_a, acts_b = interrupted_run(_make, cfg, other_seed=99)
    np.testing.assert_array_equal(acts_a, acts_b)
    for p, q in zip(straight.q_net.parameters(), resumed.q_net.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert straight.updates == resumed.updates > 0


def test_mismatched_state_is_a_clear_error() -> None:
    agent, _ = _make(SMALL)
    other, _ = _make(dataclasses.replace(SMALL, rnn_hidden=8))
    with pytest.raises(ValueError, match="shape"):
        agent.load_state_dict(other.state_dict())


def test_bad_configs_are_named() -> None:
    with pytest.raises(ValueError, match="not a recurrent net"):
        DRQNConfig(net="mlp")
    with pytest.raises(ValueError, match="seq_mode=stored"):
        DRQNConfig(net="glimpse")
    with pytest.raises(ValueError, match="seq_mode"):
        DRQNConfig(seq_mode="random")
    with pytest.raises(ValueError, match="glimpse needs an image"):
        DRQNAgent(OBS_SPACE, ACTION_SPACE, DRQNConfig(net="glimpse", seq_mode="stored"))


def test_darqn_defaults_to_soft_attention_over_sensor_groups() -> None:
    space = gym.spaces.Box(-1.0, 1.0, (29,), np.float32)
    agent = make_agent(
        "darqn", space, gym.spaces.Discrete(21), 2, {"rnn_hidden": "16", "obs_keys": "default"}
    )
    assert isinstance(agent, DRQNAgent) and agent.algo == "darqn"
    assert agent.config.net == "soft_attention"
    obs = np.random.default_rng(0).uniform(-1, 1, (3, 2, 29)).astype(np.float32)
    with torch.no_grad():
        _, _, info = agent.q_net(
            torch.as_tensor(obs), agent.q_net.initial_state(2), torch.zeros(3, 2, dtype=bool)
        )
    weights = info["attention"]
    # One weight per sensor group of the default preset (car state, rangefinders).
    assert weights.shape == (3, 2, 2)
    torch.testing.assert_close(weights.sum(-1), torch.ones(3, 2))


def test_glimpse_agent_trains_its_location_network_with_reinforce() -> None:
    space = gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)
    cfg = dataclasses.replace(
        SMALL, net="glimpse", seq_mode="stored", burn_in=1, glimpse_patch=4, glimpse_scales=2,
        learning_starts=40, train_every=4, seq_len=4, batch_size=4,
    )  # fmt: skip
    agent = DRQNAgent(space, gym.spaces.Discrete(3), cfg, num_envs=2)
    core = agent.q_net.core
    loc_before = core.location.weight.detach().clone()
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    metrics: dict[str, float] = {}
    for _ in range(40):
        a = agent.act(obs, explore=True)
        nxt = rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
        agent.observe(obs, a, rng.standard_normal(2), nxt, np.zeros(2, bool), np.zeros(2, bool))
        metrics = agent.update() or metrics
        obs = nxt
    assert "losses/reinforce" in metrics and "losses/baseline" in metrics
    assert not torch.equal(core.location.weight, loc_before)
    # The replayed windows carry the actor's locations (part of the stored state).
    batch = agent.buffer.sample(2)
    assert batch["states"].shape == (cfg.burn_in + cfg.seq_len, 2, agent.state_size)
    assert np.any(batch["states"][1:, :, -2:] != 0.0)
    # Evaluation glimpses at the mean location: two greedy runs agree.
    agent.start_episodes(np.ones(1, bool))
    first = [agent.act(obs[:1], explore=False) for _ in range(3)]
    agent.start_episodes(np.ones(1, bool))
    second = [agent.act(obs[:1], explore=False) for _ in range(3)]
    np.testing.assert_array_equal(first, second)


# --- recurrence is a net= choice of --algo dqn ----------------------------------------------


def test_dqn_with_a_recurrent_net_is_drqn() -> None:
    shared = {"hidden": "16", "rnn_hidden": "8", "lr": "1e-3", "batch_size": "8",
              "buffer_size": "2000", "train_every": "8", "learning_starts": "40",
              "seq_len": "4"}  # fmt: skip
    dqn = make_agent("dqn", OBS_SPACE, ACTION_SPACE, 2, {"net": "lstm", **shared})
    drqn = make_agent("drqn", OBS_SPACE, ACTION_SPACE, 2, shared)
    assert type(dqn) is type(drqn) is DRQNAgent
    assert (dqn.algo, drqn.algo) == ("dqn", "drqn")  # what its checkpoints are checked against
    rng = np.random.default_rng(0)
    for _ in range(60):
        obs = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
        steps = [agent.act(obs, explore=True) for agent in (dqn, drqn)]
        np.testing.assert_array_equal(*steps)
        for agent, a in zip((dqn, drqn), steps, strict=True):
            agent.observe(obs, a, np.ones(2), obs, np.zeros(2, bool), np.zeros(2, bool))
            agent.update()
    assert dqn.updates == drqn.updates > 0
    a, b = dqn.state_dict(), drqn.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert type(dqn_agent(OBS_SPACE, ACTION_SPACE, DQNConfig())) is DQNAgent
    with pytest.raises(ValueError, match="net=lstm is recurrent"):
        DQNAgent(OBS_SPACE, ACTION_SPACE, DQNConfig(net="lstm"))
    with pytest.raises(ValueError, match="net=mlp is feed-forward"):
        DRQNAgent(OBS_SPACE, ACTION_SPACE, DQNConfig())


def test_glimpse_forces_stored_sequences_and_recurrence_forces_replay() -> None:
    from kerb.agents.registry import make_config
    from kerb.errors import ConfigError
    from kerb.typed_config import build

    reason = DRQNConfig.implied({"net": "glimpse", "seq_mode": "zero"})["seq_mode"]
    assert reason[0] == "stored" and "net=glimpse" in reason[1]
    assert DRQNConfig.implied({"net": "lstm", "seq_mode": "zero"}) == {}
    assert make_config("darqn", {"net": "glimpse"}).seq_mode == "stored"
    assert make_config("dqn", {"net": "glimpse"}).seq_mode == "stored"
    with pytest.raises(ConfigError, match="seq_mode.*net=glimpse"):
        make_config("darqn", {"net": "glimpse", "seq_mode": "zero"})
    # A tuned default without replay (the paper's online cell) and a recurrent net: replay on.
    cfg, notes = build(DQNConfig, {"net": "gru"}, base={"replay": False}, where="dqn")
    assert (
        cfg.replay is True
        and cfg.net == "gru"
        and notes == ["replay=True: net=gru learns from sequence replay"]
    )
    with pytest.raises(ConfigError, match="replay"):
        DQNConfig(net="lstm", replay=False)
    with pytest.raises(ConfigError, match="replay"):
        make_config("dqn", {"net": "lstm", "replay": "false"})
