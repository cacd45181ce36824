"""DDAC: learns a tiny steering task (DDPG and TD3 switches), stays in the action box, is
deterministic and resumes exactly; the actor and critic losses; the shared leaves of
agents.common; config overrides through the registry."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from steer1d import Steer1D, evaluate, interrupted_run, run

import kerb
from kerb import rng as kerb_rng
from kerb.agents import common
from kerb.agents.base import Agent
from kerb.agents.ddac import DDACAgent, DDACConfig
from kerb.agents.losses import actor_loss, critic_loss
from kerb.agents.registry import ALGOS, make_agent, make_config
from kerb.nets.mlp import mlp_actor
from kerb.typed_config import split_pairs

DDPG = {"twin_critics": False, "target_smoothing": False, "policy_delay": 1}


def small_config(**kw: object) -> DDACConfig:
    base = DDACConfig(
        actor_hidden=(32, 32),
        critic_hidden=(32, 32),
        batch_size=64,
        learning_starts=400,
        train_every=2,
        noise_sigma=0.3,
        noise_decay_steps=0,
        tau=0.02,
        gamma=0.9,
    )
    return replace(base, **kw)


def make(cfg: DDACConfig, num_envs: int = 8, env_seed: int = 0) -> tuple[DDACAgent, Steer1D]:
    env = Steer1D(num_envs, env_seed)
    return DDACAgent(env.single_observation_space, env.single_action_space, cfg, num_envs), env


@pytest.mark.parametrize("switches", [{}, DDPG], ids=["td3", "ddpg"])
def test_ddac_learns_the_steering_task(switches: dict) -> None:
    agent, env = make(small_config(**switches))
    zero = evaluate(lambda o: np.zeros((len(o), 1), np.float32))
    rng = np.random.default_rng(0)
    random = evaluate(lambda o: rng.uniform(-1.0, 1.0, (len(o), 1)))
    run(agent, env, 400)
    learnt = evaluate(lambda o: agent.act(o, explore=False))
    assert zero < -12 and random < -12
    assert learnt > -5.0, (learnt, zero, random)


def test_protocol_and_actions_inside_the_box() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", num_envs=4, track="training")
    cfg = DDACConfig(noise_sigma=5.0, noise="ou")
    agent = DDACAgent(venv.single_observation_space, venv.single_action_space, cfg, 4)
    assert isinstance(agent, Agent) and agent.algo == "ddac" and not agent.discrete
    obs, _ = venv.reset(seed=0)
    for explore in (True, False):
        a = agent.act(obs, explore=explore)
        assert a.shape == (4, 3) and a.dtype == np.float32
        assert np.all(a >= venv.single_action_space.low)
        assert np.all(a <= venv.single_action_space.high)
    extreme = torch.full((2, 29), 1e4)
    out = agent.policy()(extreme)
    assert torch.all(out >= torch.tensor([-1.0, 0.0, 0.0]))
    assert torch.all(out <= torch.tensor([1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="sub-environment"):
        agent.act(obs[:2], explore=True)


def test_initial_action_sets_the_untrained_output() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", num_envs=2, track="training")
    cfg = DDACConfig(initial_action=(0.0, 0.5, 0.0))
    agent = DDACAgent(venv.single_observation_space, venv.single_action_space, cfg, 2)
    obs, _ = venv.reset(seed=0)
    a = agent.act(obs, explore=False)
    np.testing.assert_allclose(a[:, 1], 0.5, atol=0.05)
    assert np.all(a[:, 2] < 0.1)
    with pytest.raises(ValueError, match="initial_action"):
        DDACAgent(
            venv.single_observation_space,
            venv.single_action_space,
            DDACConfig(initial_action=(0.0,)),
            2,
        )


def params(agent: DDACAgent) -> list[torch.Tensor]:
    mods = [agent.actor, *agent.critics, agent.target_actor, *agent.target_critics]
    return [p.detach().clone() for m in mods for p in m.parameters()]


def test_actor_warmup_holds_the_actor_while_the_critic_and_targets_learn() -> None:
    agent, env = make(small_config(learning_starts=100, actor_warmup=200))
    actor0 = [p.detach().clone() for p in agent.actor.parameters()]
    critic0 = [p.detach().clone() for p in agent.target_critics[0].parameters()]
    run(agent, env, 60)
    assert 100 < agent.updates <= 200
    for p, q in zip(agent.actor.parameters(), actor0, strict=True):
        torch.testing.assert_close(p.detach(), q, rtol=0, atol=0)
    moved = [
        not torch.equal(p, q)
        for p, q in zip(agent.target_critics[0].parameters(), critic0, strict=True)
    ]
    assert all(moved)
    run(agent, env, 40)
    assert agent.updates > 202
    assert any(not torch.equal(p, q) for p, q in zip(agent.actor.parameters(), actor0, strict=True))
    with pytest.raises(ValueError, match="actor_warmup"):
        DDACConfig(actor_warmup=-1)


@pytest.mark.parametrize("noise", ["gaussian", "ou"])
def test_same_seed_same_actions_and_updates_other_seed_differs(noise: str) -> None:
    cfg = small_config(learning_starts=100, noise=noise)
    a1, e1 = make(cfg)
    a2, e2 = make(cfg)
    a3, e3 = make(replace(cfg, seed=1))
    acts1, acts2, acts3 = run(a1, e1, 60), run(a2, e2, 60), run(a3, e3, 60)
    assert a1.updates > 0
    np.testing.assert_array_equal(np.stack(acts1), np.stack(acts2))
    for p, q in zip(params(a1), params(a2), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert not np.array_equal(np.stack(acts1), np.stack(acts3))


@pytest.mark.parametrize("switches", [{"noise": "ou"}, DDPG], ids=["td3-ou", "ddpg"])
def test_state_round_trip_continues_identically(switches: dict) -> None:
    cfg = small_config(learning_starts=100, noise_decay_steps=3000, **switches)
    straight, fresh, acts_straight, acts_split = interrupted_run(make, cfg, other_seed=42)
    np.testing.assert_array_equal(acts_straight, acts_split)
    assert fresh.updates == straight.updates > 0
    for p, q in zip(params(straight), params(fresh), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_load_state_dict_rejects_mismatches() -> None:
    agent, _ = make(small_config())
    wider, _ = make(small_config(critic_hidden=(32, 64)))
    with pytest.raises(ValueError, match=r"critic0\.head\.net\.2\.weight"):
        agent.load_state_dict(wider.state_dict())
    single, _ = make(small_config(**DDPG))
    with pytest.raises(ValueError, match="critic1"):
        agent.load_state_dict(single.state_dict())


# --- losses -----------------------------------------------------------------------------


class ToyCritic(torch.nn.Module):
    """Q(s, a) = -(a - 0.3)^2 + offset, whatever the state."""

    def __init__(self, offset: float = 0.0) -> None:
        super().__init__()
        self.offset = offset

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return -((action[:, 0] - 0.3) ** 2) + self.offset


def test_actor_gradient_moves_the_action_towards_higher_q() -> None:
    torch.manual_seed(0)
    actor = mlp_actor((2,), np.array([-1.0]), np.array([1.0]), (16,))
    obs = torch.randn(32, 2)
    opt = torch.optim.SGD(actor.parameters(), lr=0.1)
    before = actor(obs).detach()
    for _ in range(300):
        loss, metrics = actor_loss(actor, ToyCritic(), obs)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = actor(obs).detach()
    assert float((after - 0.3).abs().mean()) < 0.5 * float((before - 0.3).abs().mean())
    assert float((after - 0.3).abs().max()) < 0.05
    assert float(metrics["losses/actor"]) == pytest.approx(float(loss.detach()))


class ConstActor(torch.nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.full((obs.shape[0], 1), self.value)


class LinearCritic(torch.nn.Module):
    """Q(s, a) = w * a + b with learnable scalars (starting at the given values)."""

    def __init__(self, w: float, b: float) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(w))
        self.b = torch.nn.Parameter(torch.tensor(b))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.w * action[:, 0] + self.b


def test_critic_loss_twin_min_terminated_and_smoothing_by_hand() -> None:
    batch = {
        "obs": torch.zeros(2, 1),
        "action": torch.tensor([[0.5], [1.0]]),
        "reward": torch.tensor([1.0, 2.0]),
        "next_obs": torch.zeros(2, 1),
        "terminated": torch.tensor([0.0, 1.0]),
    }
    low, high = torch.tensor([-1.0]), torch.tensor([1.0])
    critics = [LinearCritic(1.0, 0.0), LinearCritic(2.0, 0.0)]
    targets = [ToyCritic(5.0), ToyCritic(4.0)]
    # next action 0.3: target Qs 5 and 4 -> min 4; y = [1 + 0.5 * 4, 2 (terminated)]
    loss, m = critic_loss(critics, targets, ConstActor(0.3), batch, 0.5, low, high)
    y = torch.tensor([3.0, 2.0])
    q1, q2 = torch.tensor([0.5, 1.0]), torch.tensor([1.0, 2.0])
    expected = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    assert float(loss.detach()) == pytest.approx(float(expected))
    torch.testing.assert_close(m["charts/target_mean"], y.mean())
    single, _ = critic_loss(critics[:1], targets[:1], ConstActor(0.3), batch, 0.5, low, high)
    assert float(single.detach()) == pytest.approx(
        float(((q1 - torch.tensor([3.5, 2.0])) ** 2).mean())
    )
    # smoothing noise pushes the target action 0.9 + 0.4 beyond the box: clipped to 1.0
    noise = torch.full((2, 1), 0.4)
    _, m = critic_loss(critics[:1], targets[:1], ConstActor(0.9), batch, 0.5, low, high, noise)
    y_clip = 1.0 + 0.5 * (5.0 - (1.0 - 0.3) ** 2)
    assert float(m["charts/target_mean"]) == pytest.approx((y_clip + 2.0) / 2)
    loss.backward()
    assert critics[0].w.grad is not None


# --- shared leaves ----------------------------------------------------------------------


def test_polyak_and_hard_update() -> None:
    src, dst = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = dst.weight.detach().clone()
    common.polyak_update(dst, src, 0.25)
    torch.testing.assert_close(dst.weight, 0.75 * before + 0.25 * src.weight)
    common.hard_update(dst, src)
    torch.testing.assert_close(dst.weight, src.weight)
    with pytest.raises(ValueError, match="tau"):
        common.polyak_update(dst, src, 1.5)


def test_schedules() -> None:
    lin = common.LinearSchedule(1.0, 0.1, 100)
    assert lin(0) == 1.0 and lin(50) == pytest.approx(0.55) and lin(100) == lin(10**6) == 0.1
    exp = common.ExponentialSchedule(1.0, 0.0, half_life=10)
    assert exp(0) == 1.0 and exp(10) == pytest.approx(0.5) and exp(20) == pytest.approx(0.25)


def test_ou_noise_is_correlated_and_resets_per_env() -> None:
    rng = np.random.default_rng(0)
    ou = common.OrnsteinUhlenbeckNoise(0.15, 0.2, 1.0, (3, 2), rng)
    xs = np.stack([ou.sample() for _ in range(2000)])
    corr = np.corrcoef(xs[:-1, 0, 0], xs[1:, 0, 0])[0, 1]
    assert corr > 0.7
    assert xs[:, 0, 0].std() == pytest.approx(0.2 / np.sqrt(2 * 0.15 - 0.15**2), rel=0.3)
    ou.reset(np.array([False, True, False]))
    assert np.all(ou.x[1] == 0.0) and np.all(ou.x[0] != 0.0)
    g = common.GaussianNoise(np.array([0.1, 1.0]), (5000, 2), np.random.default_rng(1))
    np.testing.assert_allclose(g.sample().std(axis=0), [0.1, 1.0], rtol=0.05)


def test_generator_states_and_nested_state_round_trip() -> None:
    rng, gen = kerb_rng.make_generators(7)
    rng.random(3)
    saved = kerb_rng.generator_state_tensor(rng)
    expected = rng.random(5)
    other = np.random.default_rng(123)
    kerb_rng.set_generator_state_tensor(other, st_load(st_save({"r": saved}))["r"])
    np.testing.assert_array_equal(other.random(5), expected)
    r2, g2 = kerb_rng.make_generators(7)
    assert torch.equal(torch.randn(4, generator=gen), torch.randn(4, generator=g2))

    nested = {
        "state": {0: {"step": torch.tensor(3.0), "m": torch.ones(2)}, 5: {}},
        "param_groups": [{"lr": 1e-3, "betas": (0.9, 0.999), "fused": None, "amsgrad": False}],
        "name": "adam",
        "count": 4,
    }
    flat = st_load(st_save(common.flatten_state(nested, "opt")))
    back = common.unflatten_state(flat, "opt")
    assert back["param_groups"] == nested["param_groups"]
    assert back["name"] == "adam" and back["count"] == 4 and back["state"][5] == {}
    assert torch.equal(back["state"][0]["m"], torch.ones(2))
    with pytest.raises(ValueError, match="other"):
        common.unflatten_state(flat, "other")


def test_optimizer_state_rejects_a_wrong_moment_shape() -> None:
    net = torch.nn.Linear(2, 1)
    opt = torch.optim.Adam(net.parameters())
    net(torch.ones(1, 2)).sum().backward()
    opt.step()
    flat = common.optimizer_state(opt, "optimizer")
    flat["optimizer/state/#0/exp_avg@tensor"] = torch.zeros(3, 3)
    with pytest.raises(ValueError, match="exp_avg"):
        common.load_optimizer_state(opt, flat, "optimizer")


# --- registry ---------------------------------------------------------------------------


def test_make_agent_with_overrides() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", num_envs=2, track="training")
    spaces = (venv.single_observation_space, venv.single_action_space)
    overrides = {"batch_size": "128", "actor_hidden": "64,64", "twin_critics": "true"}
    agent = make_agent("ddac", *spaces, 2, overrides)
    assert isinstance(agent, DDACAgent)
    assert agent.config.batch_size == 128 and agent.config.actor_hidden == (64, 64)
    assert agent.config.twin_critics is True and len(agent.critics) == 2
    cfg = make_config("ddac", {"grad_clip": "none", "tau": "1e-2", "initial_action": "0,0.5,0"})
    assert cfg.grad_clip is None and cfg.tau == 0.01 and cfg.initial_action == (0.0, 0.5, 0.0)
    assert make_config("ddac", {"grad_clip": "5"}).grad_clip == 5.0
    assert make_config("dqn", {"replay": "false", "buffer_size": "1e5"}).buffer_size == 100_000
    assert set(ALGOS) >= {"dqn", "ddac"}
    assert split_pairs(["lr=1e-3", "hidden=64,64"]) == {"lr": "1e-3", "hidden": "64,64"}


@pytest.mark.parametrize(
    ("algo", "overrides", "match"),
    [
        ("ddac", {"batch_sise": "128"}, "unknown ddac option 'batch_sise'"),
        ("ddac", {"batch_size": "lots"}, "batch_size.*integer"),
        ("ddac", {"twin_critics": "maybe"}, "twin_critics.*boolean"),
        ("ddac", {"actor_hidden": "64,x"}, "actor_hidden"),
        ("ddac", {"noise": "pink"}, "noise"),
        ("dqn", {"gamma": "1.5"}, "gamma"),
        ("sac", {}, "unknown algorithm 'sac'"),
    ],
)
def test_make_config_errors_name_the_problem(algo: str, overrides: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_config(algo, overrides)
    with pytest.raises(ValueError, match="key=value"):
        split_pairs(["lr"])
