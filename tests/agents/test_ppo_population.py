"""A PPO population: each member is the single learner of its seed on its block of cars;
exploit makes the best current and has the others copy it at the end of the rollout, keeping
their own generators; exact resume with a copy pending; learning the steering task; the loop
evaluates every member and keeps the best."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from steer1d import Steer1D, evaluate, run

from kerb.agents.ppo import PPOAgent, PPOConfig, ppo_agent
from kerb.agents.ppo_population import PPOPopulation, member_seed
from kerb.errors import ConfigError


def small_config(**kw: object) -> PPOConfig:
    base = {"hidden": (16, 16), "n_steps": 6, "minibatches": 2, "epochs": 2, "lr": 3e-3,
            "population": 2}  # fmt: skip
    return PPOConfig(**{**base, **kw})


def make(cfg: PPOConfig, num_envs: int = 16, env_seed: int = 0) -> tuple[PPOPopulation, Steer1D]:
    env = Steer1D(num_envs, env_seed)
    agent = ppo_agent(env.single_observation_space, env.single_action_space, cfg, num_envs)
    return agent, env


def step_both(pop: PPOPopulation, single: PPOAgent, env: Steer1D, steps: int) -> None:
    """Train the population on ``env`` and, in lockstep, a single learner on block 0's cars;
    their actions on block 0 must agree at every step."""
    obs = env.obs()
    for _ in range(steps):
        a = pop.act(obs, explore=True)
        np.testing.assert_array_equal(a[: single.num_envs], single.act(obs[:8], explore=True))
        nobs, r, te, tr, final = env.step(a)
        pop.observe(obs, a, r, final, te, tr)
        single.observe(obs[:8], a[:8], r[:8], final[:8], te[:8], tr[:8])
        pop.update()
        single.update()
        obs = nobs


def test_member_zero_is_the_single_learner_of_the_seed_on_its_block() -> None:
    cfg = small_config(seed=3)
    pop, env = make(cfg)
    assert isinstance(pop, PPOPopulation) and pop.population == 2 and pop.block == 8
    single = ppo_agent(env.single_observation_space, env.single_action_space,
                       replace(cfg, population=1), 8)  # fmt: skip
    step_both(pop, single, env, 20)
    assert single.updates > 0
    for key, value in single.state_dict().items():
        torch.testing.assert_close(pop.members[0].state_dict()[key], value, rtol=0, atol=0)
    # Member 1 is another seed's learner: other weights, other actions for the same cars.
    assert pop.members[1].config.seed == member_seed(3, 1) != 3
    obs = env.obs()
    assert not np.array_equal(pop.members[0].act(obs, explore=False),
                              pop.members[1].act(obs, explore=False))  # fmt: skip


def test_exploit_selects_the_best_and_the_loser_copies_it_after_the_rollout() -> None:
    pop, env = make(small_config())
    run(pop, env, 9)  # one update (6 steps) and 3 steps into the next rollout
    assert pop.members[0].t == 3
    obs = env.obs()
    before = pop.members[0].act(obs, explore=False)
    assert pop.exploit([[3.0, 80.0], [3.0, 85.0]]) == 1
    assert pop.current == 1 and pop.copy_from == [1, -1]
    # Mid-rollout nothing is copied yet; the population now acts as member 1.
    np.testing.assert_array_equal(pop.members[0].act(obs, explore=False), before)
    np.testing.assert_array_equal(pop.act(obs, explore=False),
                                  pop.members[1].act(obs, explore=False))  # fmt: skip
    rng0 = pop.members[0].state_dict()["torch_rng"]
    run(pop, env, 3)  # completes the rollout: both update, then member 0 copies member 1
    assert pop.copy_from == [-1, -1]
    s0, s1 = pop.members[0].state_dict(), pop.members[1].state_dict()
    for key in s1:
        if key in ("rng", "torch_rng", "discounted"):
            continue
        torch.testing.assert_close(s0[key], s1[key], rtol=0, atol=0, msg=key)
    np.testing.assert_array_equal(pop.members[0].act(obs, explore=False),
                                  pop.members[1].act(obs, explore=False))  # fmt: skip
    # Its own generators go on from where they were (the update drew minibatch orders).
    assert not torch.equal(s0["torch_rng"], s1["torch_rng"])
    assert not torch.equal(s0["torch_rng"], rng0)
    # Equal scores copy nothing; at a rollout's end the copy is immediate.
    assert pop.members[0].t == 0
    pop.exploit([[1.0], [1.0]])
    assert pop.current == 0 and pop.copy_from == [-1, -1]


def test_resume_with_a_copy_pending_continues_identically() -> None:
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    cfg = small_config(n_steps=7)
    scores = [[2.0], [3.0]]
    straight, env1 = make(cfg)
    run(straight, env1, 200)  # 200 = 28 rollouts of 7 and 4 steps
    straight.exploit(scores)
    acts_straight = np.stack(run(straight, env1, 100))
    first, env2 = make(cfg)
    run(first, env2, 200)
    first.exploit(scores)
    assert first.copy_from == [1, -1]
    state = st_load(st_save(first.state_dict()))
    buffer = {k: v.copy() for k, v in first.buffer_state().items()}
    fresh, _ = make(replace(cfg, seed=9))
    fresh.load_state_dict(state)
    fresh.load_buffer_state(buffer)
    assert fresh.copy_from == [1, -1] and fresh.current == 1
    np.testing.assert_array_equal(acts_straight, np.stack(run(fresh, env2, 100)))
    s1, s2 = straight.state_dict(), fresh.state_dict()
    assert s1.keys() == s2.keys()
    for key in s1:
        torch.testing.assert_close(s1[key], s2[key], rtol=0, atol=0, msg=key)


def test_population_learns_the_steering_task() -> None:
    pop, env = make(small_config(hidden=(32, 32), n_steps=10, epochs=4, seed=1), num_envs=32)
    run(pop, env, 400)
    for k in range(2):
        pop.select_member(k)
        assert evaluate(lambda o: pop.act(o, explore=False)) > -5.0, k
    torch.testing.assert_close(pop.policy()(torch.tensor([[0.5]])),
                               pop.members[1].policy()(torch.tensor([[0.5]])))  # fmt: skip


def test_bad_sizes_and_states_are_clear_errors() -> None:
    with pytest.raises(ConfigError, match="num_envs=15 is not a multiple of 2"):
        make(small_config(), num_envs=15)
    with pytest.raises(ConfigError, match="population must be >= 1"):
        small_config(population=0)
    env = Steer1D(4, 0)
    with pytest.raises(ConfigError, match="needs PPOPopulation"):
        PPOAgent(env.single_observation_space, env.single_action_space, small_config(), 4)
    pop, _ = make(small_config())
    with pytest.raises(ValueError, match="not a population of 2"):
        pop.load_state_dict(pop.members[0].state_dict())
    three, _ = make(small_config(population=3), num_envs=12)
    with pytest.raises(ValueError, match="population.copy_from"):
        pop.load_state_dict(three.state_dict())
    with pytest.raises(ValueError, match="need 2 scores"):
        pop.exploit([[1.0]])
