"""Recurrent DDAC: memory of a continuous cue, the critic target and actor loss against a
step-by-step reference, the acting-state reset, determinism, exact resume, soft attention on
sensor vectors, the registry's choice of agent and clear state-dict errors."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from memory_task import CONTINUOUS_ACTION_SPACE, OBS_SPACE, train_and_score
from steer1d import Steer1D, interrupted_run

from kerb.agents.base import Agent
from kerb.agents.ddac import DDACAgent, DDACConfig
from kerb.agents.recurrent_ddac import RecurrentDDACAgent
from kerb.agents.registry import ALGOS, ddac_agent, make_agent, register_algo
from kerb.nets.compose import RecurrentActor, RecurrentCritic, RecurrentPolicy

ACTION_SPACE = CONTINUOUS_ACTION_SPACE

SMALL = DDACConfig(
    net="lstm",
    actor_hidden=(16,),
    critic_hidden=(16,),
    rnn_hidden=16,
    seq_len=8,
    batch_size=16,
    learning_starts=200,
    train_every=8,
    buffer_size=8000,
    noise_sigma=0.5,
    noise_sigma_end=0.1,
    noise_decay_steps=3000,
    tau=0.05,
    actor_lr=3e-3,
    critic_lr=3e-3,
    gamma=0.9,
)


def test_recurrent_ddac_remembers_a_continuous_cue_that_ddac_cannot() -> None:
    # Seeds 0-3: -0.002, -0.002, -0.044, -0.006 after 600 vector steps (576 updates).
    agent = RecurrentDDACAgent(OBS_SPACE, ACTION_SPACE, SMALL, num_envs=8)
    assert isinstance(agent, Agent) and agent.algo == "ddac" and not agent.discrete
    assert train_and_score(agent, 600, delay=3, continuous=True) > -0.2
    ff_cfg = dataclasses.replace(SMALL, net="mlp", actor_hidden=(16, 16), critic_hidden=(16, 16))
    ff = DDACAgent(OBS_SPACE, ACTION_SPACE, dataclasses.replace(ff_cfg, batch_size=64), 8)
    # The answer step looks the same whatever the cue: at best a = 0, reward -1.
    assert train_and_score(ff, 600, delay=3, continuous=True) < -0.6


# --- the losses against a step-by-step reference -----------------------------------------


def _read(
    net: RecurrentActor | RecurrentCritic, seq: list[torch.Tensor], state: torch.Tensor
) -> torch.Tensor:
    """The state (1, S) after feeding the observations ``seq`` (each (1, ...)) one at a time."""
    no_start = torch.zeros(1, 1, dtype=torch.bool)
    for o in seq:
        if isinstance(net, RecurrentCritic):
            _, state, _ = net.features(o[None], state, no_start)
        else:
            _, state, _ = net(o[None], state, no_start)
    return state


def _history(
    b: dict[str, torch.Tensor], t: int, n: int, from_init: bool
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The observations of window ``n`` from its episode's start (or the window's first step)
    up to step ``t`` inclusive, and the state to read them from: zero after an episode start
    inside the window, else the window's ``init_state`` (``from_init``) or zero."""
    first = max([s for s in range(t + 1) if bool(b["starts"][s, n])], default=0)
    seq = [b["obs"][s, n : n + 1] for s in range(first, t + 1)]
    init = b["init_state"][n : n + 1]
    if bool(b["starts"][first, n]) or not from_init:
        init = torch.zeros_like(init)
    return seq, init


def test_critic_target_and_actor_loss_follow_each_state_step_by_step() -> None:
    cfg = dataclasses.replace(
        SMALL, seq_mode="stored", seq_len=3, burn_in=1, target_smoothing=False, rnn_hidden=4,
        actor_hidden=(5,), critic_hidden=(6,),
    )  # fmt: skip
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    agent = RecurrentDDACAgent(OBS_SPACE, space, cfg, num_envs=2)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():  # targets unlike the online nets: a mix-up would show
        for p in [p for m in (agent.target_actor, *agent.target_critics) for p in m.parameters()]:
            p.add_(0.3 * torch.randn(p.shape, generator=gen))
    steps, n = 4, 3
    starts = torch.zeros(steps, n, dtype=torch.bool)
    starts[2, 0] = starts[0, 1] = True
    b = {
        "obs": torch.randn(steps, n, 2, generator=gen),
        "next_obs": torch.randn(steps, n, 2, generator=gen),
        "action": torch.rand(steps, n, 2, generator=gen) * 2 - 1,
        "reward": torch.randn(steps, n, generator=gen),
        "terminated": torch.zeros(steps, n),
        "starts": starts,
        "mask": torch.tensor([[0.0] * n] + [[1.0] * n] * 3),
        "init_state": torch.randn(n, agent.state_size, generator=gen),
    }
    b["terminated"][1, 0] = 1.0
    with torch.no_grad():
        loss, metrics = agent.critic_loss(b)
        a_loss, _ = agent.actor_loss(b)
        sq = torch.zeros(2, steps, n)
        q_pi = torch.zeros(steps, n)
        target = torch.zeros(steps, n)
        for t in range(steps):
            for k in range(n):
                seq, s_actor = _history(b, t, k, from_init=True)
                _, s_critic = _history(b, t, k, from_init=False)
                nxt = b["next_obs"][t, k : k + 1]
                a_next = agent.target_actor.step_from(nxt, _read(agent.target_actor, seq, s_actor))
                q1, q2 = (
                    tc.step_from(nxt, a_next, _read(tc, seq, s_critic))
                    for tc in agent.target_critics
                )
                q_next = torch.minimum(q1, q2)
                y = b["reward"][t, k] + cfg.gamma * (1 - b["terminated"][t, k]) * q_next[0]
                target[t, k] = y
                prev_actor = _read(agent.actor, seq[:-1], s_actor)
                for i, c in enumerate(agent.critics):
                    prev = _read(c, seq[:-1], s_critic)
                    q = c.step_from(seq[-1], b["action"][t, k : k + 1], prev)
                    sq[i, t, k] = (q[0] - y) ** 2
                    if i == 0:
                        a = agent.actor.step_from(seq[-1], prev_actor)
                        q_pi[t, k] = c.step_from(seq[-1], a, prev)[0]
    mask = b["mask"]
    expected = (sq * mask).sum() / mask.sum()
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(metrics["charts/target_mean"], (target * mask).sum() / mask.sum())
    torch.testing.assert_close(a_loss, -(q_pi * mask).sum() / mask.sum(), rtol=1e-5, atol=1e-6)
    assert float(loss) > 0.0


def test_smoothing_noise_is_clipped_and_from_the_agents_generator() -> None:
    cfg = dataclasses.replace(SMALL, target_noise=0.4, target_noise_clip=0.5)
    box = gym.spaces.Box(np.float32([-1.0, 0.0]), np.float32([1.0, 4.0]))
    agent = RecurrentDDACAgent(OBS_SPACE, box, cfg, num_envs=1)
    before = agent.torch_rng.get_state()
    eps = agent._smoothing_noise(20_000)
    assert eps is not None and eps.shape == (20_000, 2)
    # Fractions of the half-ranges (1 and 2): clipped at 0.5 and 1.0.
    np.testing.assert_allclose(eps.abs().amax(0).numpy(), [0.5, 1.0])
    agent.torch_rng.set_state(before)
    torch.testing.assert_close(agent._smoothing_noise(20_000), eps, rtol=0, atol=0)


# --- acting ------------------------------------------------------------------------------


def test_acting_state_resets_only_where_an_episode_starts() -> None:
    agent = RecurrentDDACAgent(OBS_SPACE, ACTION_SPACE, SMALL, num_envs=2)
    rng = np.random.default_rng(0)
    for _ in range(5):
        agent.act(rng.uniform(-1, 1, (2, 2)).astype(np.float32), explore=False)
    assert agent.acting.state.abs().sum() > 0
    agent.start_episodes(np.array([True, False]))
    obs = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
    actions = agent.act(obs, explore=False)
    # Row 0 restarted from zero: its state and action are those of a fresh episode.
    fresh = RecurrentDDACAgent(OBS_SPACE, ACTION_SPACE, SMALL, num_envs=1)
    fresh.actor.load_state_dict(agent.actor.state_dict())
    fresh_actions = fresh.act(obs[:1], explore=False)
    torch.testing.assert_close(agent.acting.state[0], fresh.acting.state[0])
    np.testing.assert_allclose(actions[0], fresh_actions[0], atol=1e-6)
    # Row 1 carried its state on: it differs from a fresh start on the same observation.
    fresh.start_episodes(np.array([True]))
    fresh.act(obs[1:], explore=False)
    assert not torch.allclose(agent.acting.state[1], fresh.acting.state[0])
    assert np.all(agent.acting.state_in[0] == 0.0) and np.any(agent.acting.state_in[1] != 0.0)


def test_observe_marks_ended_episodes_and_restarts_their_ou_noise() -> None:
    agent = RecurrentDDACAgent(OBS_SPACE, ACTION_SPACE, dataclasses.replace(SMALL, noise="ou"), 2)
    obs = np.full((2, 2), 0.5, dtype=np.float32)
    a = agent.act(obs, explore=True)
    assert a.shape == (2, 1) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
    assert np.all(agent.noise.x != 0.0)
    agent.observe(obs, a, np.zeros(2), obs, np.array([True, False]), np.array([False, False]))
    assert agent.noise.x[0, 0] == 0.0 and agent.noise.x[1, 0] != 0.0
    agent.act(obs, explore=True)
    assert np.all(agent.acting.state_in[0] == 0.0) and np.any(agent.acting.state_in[1] != 0.0)
    with pytest.raises(ValueError, match="sub-environment"):
        agent.act(obs[:1], explore=True)


def test_policy_module_steps_like_act_and_initial_action_sets_the_output() -> None:
    box = gym.spaces.Box(np.float32([-1, 0, 0]), np.float32([1, 1, 1]))
    cfg = dataclasses.replace(SMALL, initial_action=(0.0, 0.5, 0.0))
    agent = RecurrentDDACAgent(OBS_SPACE, box, cfg, num_envs=2)
    policy = agent.policy()
    assert isinstance(policy, RecurrentPolicy)
    obs = np.random.default_rng(1).uniform(-1, 1, (4, 1, 2)).astype(np.float32)
    agent.start_episodes(np.ones(1, dtype=np.bool_))
    state = agent.actor.initial_state(1)
    for o in obs:
        with torch.no_grad():
            out, state = policy(torch.as_tensor(o), state)
        np.testing.assert_allclose(out.numpy(), agent.act(o, explore=False), rtol=1e-6)
    assert state.shape == (1, agent.state_size)
    a = out.numpy()[0]
    assert abs(a[0]) < 0.1 and abs(a[1] - 0.5) < 0.05 and a[2] < 0.1
    with pytest.raises(ValueError, match="initial_action"):
        RecurrentDDACAgent(OBS_SPACE, box, dataclasses.replace(SMALL, initial_action=(0.0,)))


# --- determinism and resume ---------------------------------------------------------------

TINY = dataclasses.replace(
    SMALL, actor_hidden=(8,), critic_hidden=(8,), rnn_hidden=8, seq_len=4, burn_in=2,
    batch_size=8, learning_starts=100, train_every=16, buffer_size=2000,
)  # fmt: skip


def _make(cfg: DDACConfig) -> tuple[RecurrentDDACAgent, Steer1D]:
    env = Steer1D(4, seed=7)
    agent = RecurrentDDACAgent(env.single_observation_space, env.single_action_space, cfg, 4)
    return agent, env


def _params(agent: RecurrentDDACAgent) -> list[torch.Tensor]:
    mods = [agent.actor, *agent.critics, agent.target_actor, *agent.target_critics]
    return [p.detach() for m in mods for p in m.parameters()]


@pytest.mark.parametrize(("mode", "noise"), [("zero", "gaussian"), ("stored", "ou")])
def test_same_seed_same_run_and_resume_continues_it_exactly(mode: str, noise: str) -> None:
    cfg = dataclasses.replace(TINY, seq_mode=mode, noise=noise)
    straight, resumed, acts_a, acts_b = interrupted_run(_make, cfg, other_seed=99)
    np.testing.assert_array_equal(acts_a, acts_b)
    for p, q in zip(_params(straight), _params(resumed), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert straight.updates == resumed.updates > 0
    np.testing.assert_array_equal(straight.noise.state(), resumed.noise.state())
    other, env = _make(dataclasses.replace(cfg, seed=99))
    assert not np.array_equal(other.act(env.obs(), explore=True), acts_a[0])


# --- networks, registry, errors -----------------------------------------------------------


def _named_params(agent: RecurrentDDACAgent) -> dict[str, torch.Tensor]:
    return {
        f"{name}.{k}": p.detach().clone()
        for name, module in agent._modules().items()
        for k, p in module.named_parameters()
    }


def test_soft_attention_over_sensor_groups_builds_and_updates() -> None:
    space = gym.spaces.Box(-1.0, 1.0, (29,), np.float32)
    box = gym.spaces.Box(np.float32([-1, 0, 0]), np.float32([1, 1, 1]))
    overrides = {"net": "soft_attention", "obs_keys": "default", "rnn_hidden": "8",
                 "actor_hidden": "8", "critic_hidden": "8", "seq_len": "3", "batch_size": "4",
                 "learning_starts": "8", "train_every": "2", "policy_delay": "1",
                 "buffer_size": "200"}  # fmt: skip
    agent = make_agent("ddac", space, box, 2, overrides)
    assert isinstance(agent, RecurrentDDACAgent)
    obs = np.random.default_rng(0).uniform(-1, 1, (3, 2, 29)).astype(np.float32)
    with torch.no_grad():
        _, _, info = agent.actor(
            torch.as_tensor(obs), agent.actor.initial_state(2), torch.zeros(3, 2, dtype=torch.bool)
        )
    # One attention weight per sensor group of the 29-value preset (car state, rangefinders).
    assert info["attention"].shape == (3, 2, 2)
    torch.testing.assert_close(info["attention"].sum(-1), torch.ones(3, 2))
    before = _named_params(agent)
    rng = np.random.default_rng(1)
    o = obs[0]
    metrics: dict[str, float] = {}
    for _ in range(12):
        a = agent.act(o, explore=True)
        assert a.shape == (2, 3) and np.all(a >= box.low) and np.all(a <= box.high)
        nxt = rng.uniform(-1, 1, (2, 29)).astype(np.float32)
        agent.observe(o, a, rng.standard_normal(2), nxt, np.zeros(2, bool), np.zeros(2, bool))
        metrics = agent.update() or metrics
        o = nxt
    assert {"losses/critic", "losses/actor", "charts/q_mean", "charts/noise_sigma"} <= set(metrics)
    assert metrics["charts/updates"] == agent.updates > 0
    assert all(np.isfinite(v) for v in metrics.values())
    # Every weight trains (attention over the group embeddings has no fusion layer).
    unchanged = [k for k, v in _named_params(agent).items() if torch.equal(v, before[k])]
    assert not unchanged


def test_registry_builds_the_ddac_of_the_net() -> None:
    config_cls, factory = ALGOS["ddac"]
    assert config_cls is DDACConfig and factory is ddac_agent
    register_algo("ddac", DDACConfig, ddac_agent)  # the same entry again is fine
    assert type(make_agent("ddac", OBS_SPACE, ACTION_SPACE, 1, {})) is DDACAgent
    lstm = make_agent("ddac", OBS_SPACE, ACTION_SPACE, 1, {"net": "lstm", "rnn_hidden": "4"})
    assert type(lstm) is RecurrentDDACAgent and lstm.state_size == 8
    with pytest.raises(ValueError, match="recurrent"):
        DDACAgent(OBS_SPACE, ACTION_SPACE, SMALL)
    with pytest.raises(ValueError, match="net=mlp"):
        RecurrentDDACAgent(OBS_SPACE, ACTION_SPACE, DDACConfig())


def test_mismatched_state_is_a_clear_error() -> None:
    agent, _ = _make(TINY)
    narrower, _ = _make(dataclasses.replace(TINY, rnn_hidden=4))
    with pytest.raises(ValueError, match=r"actor\.core\.cell\.weight_ih.*shape"):
        agent.load_state_dict(narrower.state_dict())
    single, _ = _make(dataclasses.replace(TINY, twin_critics=False))
    with pytest.raises(ValueError, match="critic1"):
        agent.load_state_dict(single.state_dict())
    state = agent.state_dict()
    del state["acting/state_in"]
    with pytest.raises(ValueError, match="acting/state_in"):
        agent.load_state_dict(state)
    ff = DDACAgent(Steer1D(4, 0).single_observation_space, ACTION_SPACE, DDACConfig(), 4)
    with pytest.raises(ValueError, match="actor.encoder"):
        agent.load_state_dict(ff.state_dict())


# --- glimpses -----------------------------------------------------------------------------


def _glimpse_agent(seed: int = 0) -> RecurrentDDACAgent:
    space = gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)
    box = gym.spaces.Box(np.float32([-1, 0]), np.float32([1, 1]))
    overrides = {"net": "glimpse", "glimpse_patch": "4", "glimpse_scales": "2", "seed": str(seed),
                 "rnn_hidden": "8", "actor_hidden": "8", "critic_hidden": "8", "seq_len": "4",
                 "burn_in": "1", "batch_size": "4", "learning_starts": "24", "train_every": "4",
                 "policy_delay": "1", "buffer_size": "400"}  # fmt: skip
    agent = make_agent("ddac", space, box, 2, overrides)
    assert isinstance(agent, RecurrentDDACAgent) and agent.config.seq_mode == "stored"
    return agent


def _drive_glimpses(agent: RecurrentDDACAgent, steps: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    metrics: dict[str, float] = {}
    for _ in range(steps):
        a = agent.act(obs, explore=True)
        nxt = rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
        agent.observe(obs, a, rng.standard_normal(2), nxt, np.zeros(2, bool), np.zeros(2, bool))
        metrics = agent.update() or metrics
        obs = nxt
    return metrics


def test_ddac_with_glimpses_trains_the_location_network_with_reinforce() -> None:
    agent = _glimpse_agent()
    loc_before = agent.actor.core.location.weight.detach().clone()
    metrics = _drive_glimpses(agent, 30)
    assert {"losses/critic", "losses/actor", "losses/reinforce", "losses/baseline"} <= set(metrics)
    assert all(np.isfinite(v) for v in metrics.values())
    assert not torch.equal(agent.actor.core.location.weight, loc_before)
    assert agent.last_attention["location"].shape == (2, 2)
    # The critics only read where the actor looked: their location networks never train.
    critic_loc = agent.critics[0].core.location.weight
    torch.testing.assert_close(critic_loc, agent.target_critics[0].core.location.weight)
    # Same seed, same run (glimpse noise from the agent's generator); the policy glimpses at
    # the mean location.
    twin = _glimpse_agent()
    _drive_glimpses(twin, 30)
    for p, q in zip(_params(agent), _params(twin), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    obs = np.zeros((1, 16, 16, 3), np.uint8)
    policy = agent.policy()
    with torch.no_grad():
        first = policy(torch.as_tensor(obs), agent.actor.initial_state(1))
        second = policy(torch.as_tensor(obs), agent.actor.initial_state(1))
    torch.testing.assert_close(first, second, rtol=0, atol=0)


def test_ddac_glimpse_refuses_zero_state_windows_set_by_hand() -> None:
    from kerb.agents.registry import make_config

    with pytest.raises(ValueError, match="seq_mode"):
        make_config("ddac", {"net": "glimpse", "seq_mode": "zero"})
    with pytest.raises(ValueError, match="seq_mode=stored"):
        DDACConfig(net="glimpse")
