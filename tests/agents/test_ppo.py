"""PPO: GAE, the clipped losses and the squashed log-probability by hand; learning the steering
task with each action mode; determinism, exact resume and the statistics in the state."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from steer1d import Steer1D, evaluate, interrupted_run, run

from kerb.agents.base import Agent
from kerb.agents.ppo import PPOAgent, PPOConfig, PPOTiledAgent, ppo_agent
from kerb.agents.ppo_math import (
    RunningMeanStd,
    clipped_policy_loss,
    gae,
    gaussian_log_prob,
    squashed_log_prob,
    value_loss,
)
from kerb.agents.registry import make_config
from kerb.errors import ConfigError

TILES = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])


def small_config(**kw: object) -> PPOConfig:
    base = {"hidden": (32, 32), "n_steps": 10, "minibatches": 2, "epochs": 4, "lr": 3e-3,
            "norm_reward": True}  # fmt: skip
    return PPOConfig(**{**base, **kw})


def make(cfg: PPOConfig, num_envs: int = 16, env_seed: int = 0) -> tuple[Agent, Steer1D]:
    """The agent and the task (with ``actions=tiles`` the task takes tile indices; the agent is
    built, as the training loop builds it, with the continuous box)."""
    box = Steer1D(num_envs, env_seed).single_action_space
    if cfg.actions == "tiles":
        cfg = replace(cfg, steer_tiles=tuple(TILES), pedal_tiles=(0.0,))
        env = Steer1D(num_envs, env_seed, tiles=TILES)
    else:
        env = Steer1D(num_envs, env_seed)
    return ppo_agent(env.single_observation_space, box, cfg, num_envs), env


def test_gae_by_hand_truncation_bootstrapped_termination_not() -> None:
    gamma, lam = 0.9, 0.5
    # One env, 3 steps: an episode truncated after step 0, then one that terminates at step 2.
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    terminated = torch.tensor([[False], [False], [True]])
    truncated = torch.tensor([[True], [False], [False]])
    bootstrap = torch.tensor([[4.0], [0.0], [0.0]])
    last = torch.tensor([10.0])  # after a termination: never used
    adv, ret = gae(rewards, values, terminated, truncated, bootstrap, last, gamma, lam)
    d2 = 3.0 - 1.5  # terminated: no bootstrap
    d1 = 2.0 + gamma * 1.5 - 1.0
    d0 = 1.0 + gamma * 4.0 - 0.5  # truncated: the true final state's value
    expected = [d0, d1 + gamma * lam * d2, d2]  # the recursion stops at step 0's end
    assert adv[:, 0].tolist() == pytest.approx(expected)
    assert ret[:, 0].tolist() == pytest.approx(
        [e + v for e, v in zip(expected, [0.5, 1.0, 1.5], strict=True)]
    )
    # Without an end the last step bootstraps from last_values.
    none = torch.zeros_like(terminated)
    adv, _ = gae(rewards, values, none, none, bootstrap, last, gamma, lam)
    assert adv[2, 0].item() == pytest.approx(3.0 + gamma * 10.0 - 1.5)


def test_clipped_loss_and_its_gradient() -> None:
    old = torch.zeros(4)
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    # ratios 1.5, 0.9, 0.5, 1.1 with clip 0.2
    logp = torch.log(torch.tensor([1.5, 0.9, 0.5, 1.1])).requires_grad_()
    loss, clip_frac, kl = clipped_policy_loss(logp, old, adv, 0.2)
    # min(r A, clip(r) A): 1.2 (clipped), 0.9, -0.8 (clipped at 0.8: the pessimistic -0.8 <
    # -0.5), -1.1
    assert loss.item() == pytest.approx(-(1.2 + 0.9 - 0.8 - 1.1) / 4)
    assert clip_frac.item() == pytest.approx(0.5)
    r = torch.tensor([1.5, 0.9, 0.5, 1.1])
    assert kl.item() == pytest.approx(float(((r - 1) - r.log()).mean()))
    loss.backward()
    # d/dlogp of -r A / 4 where unclipped (= -r A / 4), 0 where clipped.
    assert logp.grad.tolist() == pytest.approx([0.0, -0.9 / 4, 0.0, 1.1 / 4])


def test_value_loss_clipping() -> None:
    ret = torch.tensor([1.0])
    assert value_loss(torch.tensor([3.0]), torch.tensor([0.0]), ret, None).item() == 2.0
    # Clipped: the old value moved by at most 0.5 gives 0.5, error 0.25 < 4: the max is 4.
    assert value_loss(torch.tensor([3.0]), torch.tensor([0.0]), ret, 0.5).item() == 2.0
    # The new value 1.0 is right, but it moved 3 from -2: clipped to -1.5, error 6.25.
    clipped = value_loss(torch.tensor([1.0]), torch.tensor([-2.0]), ret, 0.5).item()
    assert clipped == pytest.approx(0.5 * 6.25)


def test_squashed_log_prob_is_the_density_of_tanh_u() -> None:
    mean, log_std = torch.tensor([0.3]), torch.tensor([math.log(0.7)])
    # Integrate the density of a = tanh(u) over a in (-1, 1) numerically: it is 1.
    a = torch.linspace(-0.999999, 0.999999, 400_001)
    u = torch.atanh(a)[:, None]
    density = squashed_log_prob(u, mean, log_std).exp()
    assert torch.trapezoid(density, a).item() == pytest.approx(1.0, abs=1e-3)
    # And at one point against the change of variables by hand.
    u0 = torch.tensor([[0.8]])
    gauss = math.exp(-0.5 * ((0.8 - 0.3) / 0.7) ** 2) / (0.7 * math.sqrt(2 * math.pi))
    by_hand = math.log(gauss / (1 - math.tanh(0.8) ** 2))
    assert squashed_log_prob(u0, mean, log_std).item() == pytest.approx(by_hand, rel=1e-5)
    assert gaussian_log_prob(u0, mean, log_std).item() == pytest.approx(math.log(gauss))


def test_running_statistics_match_numpy() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, (1000, 4))
    stats = RunningMeanStd((4,), epsilon=0.0)
    for chunk in np.array_split(data, 7):
        stats.update(torch.as_tensor(chunk))
    np.testing.assert_allclose(stats.mean.numpy(), data.mean(0), rtol=1e-10)
    np.testing.assert_allclose(stats.var.numpy(), data.var(0), rtol=1e-10)


@pytest.mark.parametrize("actions", ["gaussian", "squashed", "tiles"])
def test_ppo_learns_the_steering_task(actions: str) -> None:
    agent, env = make(small_config(actions=actions))
    tiles = TILES if actions == "tiles" else None
    zero = evaluate(lambda o: np.zeros((len(o), 1), np.float32))
    run(agent, env, 600)
    if tiles is None:
        learnt = evaluate(lambda o: agent.act(o, explore=False))
    else:
        learnt = evaluate(lambda o: agent.act(o, explore=False), tiles=tiles)
    assert zero < -12
    assert learnt > -5.0, (actions, learnt, zero)


def test_protocol_actions_in_the_box_and_tiles() -> None:
    agent, env = make(small_config())
    assert isinstance(agent, Agent) and isinstance(agent, PPOAgent) and not agent.discrete
    a = agent.act(env.obs(), explore=True)
    assert a.shape == (16, 1) and np.all(np.abs(a) <= 1.0)
    tiled, _ = make(small_config(actions="tiles"))
    assert isinstance(tiled, PPOTiledAgent) and tiled.discrete
    idx = tiled.act(env.obs(), explore=True)
    assert idx.dtype == np.int64 and set(idx.tolist()) <= set(range(len(TILES)))
    with pytest.raises(ConfigError, match="feed-forward"):
        PPOConfig(net="lstm")
    with pytest.raises(ConfigError, match="actions must be one of"):
        make_config("ppo", {"actions": "beta"})


def test_same_seed_same_run_other_seed_differs() -> None:
    cfg = small_config()
    (a1, e1), (a2, e2), (a3, e3) = make(cfg), make(cfg), make(replace(cfg, seed=1))
    acts = [np.stack(run(a, e, 45)) for a, e in ((a1, e1), (a2, e2), (a3, e3))]
    assert a1.updates > 0
    np.testing.assert_array_equal(acts[0], acts[1])
    assert not np.array_equal(acts[0], acts[2])


@pytest.mark.parametrize("actions", ["gaussian", "tiles"])
def test_resume_mid_rollout_continues_identically(actions: str) -> None:
    # The save after 200 steps falls inside a rollout of 7 (the partial rollout is saved).
    for n_steps in (7,):
        cfg = small_config(actions=actions, n_steps=n_steps)
        straight, fresh, acts_straight, acts_split = interrupted_run(make, cfg, other_seed=9)
        np.testing.assert_array_equal(acts_straight, acts_split)
        assert fresh.updates == straight.updates > 0
        s1, s2 = straight.state_dict(), fresh.state_dict()
        assert s1.keys() == s2.keys()
        for key in s1:
            torch.testing.assert_close(s1[key], s2[key], rtol=0, atol=0, msg=key)


def test_normalisation_statistics_are_in_the_state_and_the_policy() -> None:
    agent, env = make(small_config())
    run(agent, env, 30)
    state = agent.state_dict()
    mean = state["model.normalizer.stats.mean"]
    assert mean.shape == (1,) and float(state["model.normalizer.stats.count"]) > 400
    assert float(state["reward_stats.count"]) > 400
    other, _ = make(small_config(seed=5))
    other.load_state_dict(state)
    obs = torch.tensor([[0.7], [-0.3]])
    torch.testing.assert_close(other.policy()(obs), agent.policy()(obs))
    # The policy module normalises: shifting the statistics changes its output.
    with torch.no_grad():
        other.model.normalizer.stats.mean.add_(1.0)
    assert not torch.allclose(other.policy()(obs), agent.policy()(obs))
    with pytest.raises(ValueError, match="discounted"):
        bad = dict(state)
        bad["discounted"] = torch.zeros(3, dtype=torch.float64)
        other.load_state_dict(bad)


def test_pixel_rollout_is_stored_as_uint8_and_learns_the_same_as_float() -> None:
    """Image observations (no normaliser) are kept in the rollout as the env's uint8, 4x less
    memory than float32, and the update sees the same values as from a float32 copy."""
    import gymnasium as gym

    box = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    images = gym.spaces.Box(0, 255, (36, 36, 3), np.uint8)
    floats = gym.spaces.Box(0.0, 255.0, (36, 36, 3), np.float32)
    cfg = PPOConfig(net="cnn", n_steps=2, minibatches=1, epochs=1, hidden=(16,))
    raw = PPOAgent(images, box, cfg, num_envs=4)
    ref = PPOAgent(floats, box, replace(cfg, norm_obs=False), num_envs=4)
    assert raw.rollout["obs"].dtype == torch.uint8
    rng = np.random.default_rng(0)
    for _ in range(2):
        obs = rng.integers(0, 256, (4, 36, 36, 3), dtype=np.uint8)
        for agent, o in ((raw, obs), (ref, obs.astype(np.float32))):
            a = agent.act(o, explore=True)
            agent.observe(o, a, np.ones(4, np.float32), o, np.zeros(4, bool), np.zeros(4, bool))
    m_raw, m_ref = raw.update(), ref.update()
    assert m_raw and m_raw == pytest.approx(m_ref)
    for key, value in raw.model.state_dict().items():
        torch.testing.assert_close(value, ref.model.state_dict()[key])


def test_deterministic_actions_of_one_car_in_numpy_equal_torch_and_follow_new_weights() -> None:
    import kerb.agents.ppo as ppo_module

    for actions in ("gaussian", "squashed", "tiles"):
        agent, env = make(small_config(actions=actions), num_envs=16)
        run(agent, env, 80)
        obs = np.random.default_rng(2).standard_normal((3, *agent.obs_shape)).astype(np.float32)
        fast = agent.act(obs, explore=False)
        assert agent._fast is not None
        limit, ppo_module.FAST_BATCH = ppo_module.FAST_BATCH, 0
        try:
            np.testing.assert_allclose(agent.act(obs, explore=False), fast, atol=1e-5)
            run(agent, env, 40)  # more updates: the numpy copy must follow them
            slow = agent.act(obs, explore=False)
        finally:
            ppo_module.FAST_BATCH = limit
        np.testing.assert_allclose(agent.act(obs, explore=False), slow, atol=1e-5)
