"""Finite-MDP solvers, Q-learning, the sampled lane-keeping MDP and the tabular agent."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import kerb
from kerb.agents.base import Agent
from kerb.agents.lane_mdp import LaneKeepingMDP, drive_policy, lane_keeping_mdp
from kerb.agents.mdp import (
    EpsilonSchedule,
    FiniteMDP,
    evaluate_policy,
    optimal_action_mask,
    policy_iteration,
    q_from_v,
    q_learning,
    random_mdp,
    value_iteration,
)
from kerb.agents.tabular import ObservationBins, QLearningAgent, QLearningConfig
from kerb.envs.actions import TiledVectorActions
from kerb.envs.observations import ObservationSpec

GAMMA = 0.9


def chain_mdp() -> FiniteMDP:
    """States 0, 1, 2 (terminal). Action 0 stays put (reward 0); action 1 moves right with
    probability 0.8 (else stays) and costs 1, except that reaching 2 from 1 pays 10."""
    P = np.zeros((3, 2, 3))
    P[0, 0, 0] = 1.0
    P[1, 0, 1] = 1.0
    P[0, 1] = [0.2, 0.8, 0.0]
    P[1, 1] = [0.0, 0.2, 0.8]
    P[2, :, 2] = 1.0
    R = np.array([[0.0, -1.0], [0.0, 0.8 * 10.0 + 0.2 * -1.0], [0.0, 0.0]])
    return FiniteMDP(P, R, GAMMA, np.array([False, False, True]))


def gridworld_mdp(slip: float = 0.1) -> FiniteMDP:
    """A 4 x 4 grid: goal (+1) in a corner and a pit (-1) next to it, both terminal, -0.04 per
    move; a move goes where asked with probability 1 - 2 slip, else sideways."""
    n = 4
    goal, pit = n * n - 1, n * n - 2 - n
    moves = [(-1, 0), (0, 1), (1, 0), (0, -1)]
    P = np.zeros((n * n, 4, n * n))
    R = np.zeros((n * n, 4))
    for s in range(n * n):
        r0, c0 = divmod(s, n)
        for a in range(4):
            for da, p in ((a, 1.0 - 2.0 * slip), ((a + 1) % 4, slip), ((a + 3) % 4, slip)):
                dr, dc = moves[da]
                r, c = min(max(r0 + dr, 0), n - 1), min(max(c0 + dc, 0), n - 1)
                s2 = r * n + c
                P[s, a, s2] += p
                R[s, a] += p * (-0.04 + (1.0 if s2 == goal else -1.0 if s2 == pit else 0.0))
    terminal = np.zeros(n * n, dtype=bool)
    terminal[[goal, pit]] = True
    return FiniteMDP(P, R, 0.95, terminal)


class PythonSampler:
    """A FiniteMDP seen only through the sampler protocol (runs q_learning's Python loop)."""

    def __init__(self, mdp: FiniteMDP) -> None:
        self.mdp = mdp
        self.gamma = mdp.gamma
        self.num_states = mdp.num_states
        self.num_actions = mdp.num_actions

    def reset(self, rng: np.random.Generator) -> int:
        return self.mdp.reset(rng)

    def step(self, state: int, action: int, rng: np.random.Generator) -> tuple[float, int, bool]:
        return self.mdp.step(state, action, rng)


def assert_same_policy_up_to_ties(mdp: FiniteMDP, a: np.ndarray, b: np.ndarray) -> None:
    V, _, _ = value_iteration(mdp, tol=1e-11)
    ok = optimal_action_mask(q_from_v(mdp, V), atol=1e-6)
    rows = np.arange(mdp.num_states)
    assert ok[rows, a].all() and ok[rows, b].all()


@pytest.fixture(scope="module")
def lane() -> LaneKeepingMDP:
    return lane_keeping_mdp(seed=0)


# --- exact solvers ----------------------------------------------------------------------------


def test_chain_values_by_hand() -> None:
    mdp = chain_mdp()
    # Moving right everywhere: V1 = 7.8 + 0.9 (0.2 V1); V0 = -1 + 0.9 (0.2 V0 + 0.8 V1).
    v1 = 7.8 / (1.0 - GAMMA * 0.2)
    v0 = (-1.0 + GAMMA * 0.8 * v1) / (1.0 - GAMMA * 0.2)
    expected = np.array([v0, v1, 0.0])
    V_vi, pi_vi, it_vi = value_iteration(mdp, tol=1e-10)
    V_pi, pi_pi, it_pi = policy_iteration(mdp)
    np.testing.assert_allclose(V_vi, expected, atol=1e-8)
    np.testing.assert_allclose(V_pi, expected, atol=1e-12)
    assert pi_vi[:2].tolist() == [1, 1] and pi_pi[:2].tolist() == [1, 1]
    assert it_vi > it_pi >= 1
    np.testing.assert_allclose(evaluate_policy(mdp, np.array([1, 1, 0])), expected, atol=1e-12)
    # Staying put is worse in both live states.
    Q = q_from_v(mdp, expected)
    assert np.all(Q[:2, 1] > Q[:2, 0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_value_and_policy_iteration_agree_on_random_mdps(seed: int) -> None:
    mdp = random_mdp(30, 4, gamma=0.95, seed=seed)
    V_vi, pi_vi, _ = value_iteration(mdp, tol=1e-9)
    V_pi, pi_pi, _ = policy_iteration(mdp)
    assert np.max(np.abs(V_vi - V_pi)) < 1e-6
    assert_same_policy_up_to_ties(mdp, pi_vi, pi_pi)
    # The Bellman optimality equation holds at the fixed point.
    np.testing.assert_allclose(q_from_v(mdp, V_pi).max(axis=1), V_pi, atol=1e-9)


def test_gamma_zero_is_one_sweep() -> None:
    mdp = random_mdp(5, 3, gamma=0.0, seed=3)
    V, pi, it = value_iteration(mdp)
    assert it == 1
    np.testing.assert_allclose(V, mdp.R.max(axis=1))
    np.testing.assert_array_equal(pi, mdp.R.argmax(axis=1))


# --- Q-learning -------------------------------------------------------------------------------


@pytest.mark.parametrize("compiled", [True, False])
def test_q_learning_matches_value_iteration_on_the_chain(compiled: bool) -> None:
    mdp = chain_mdp()
    source = mdp if compiled else PythonSampler(mdp)
    res = q_learning(source, 3000, alpha=1.0, alpha_decay=0.7, epsilon=0.5, max_steps=50)
    V, pi, _ = value_iteration(mdp)
    np.testing.assert_array_equal(res.policy[:2], pi[:2])
    np.testing.assert_allclose(res.q[:2].max(axis=1), V[:2], atol=0.3)
    assert res.visits.sum() == res.episode_lengths.sum()


@pytest.mark.parametrize("compiled", [True, False])
def test_q_learning_matches_value_iteration_on_a_gridworld(compiled: bool) -> None:
    mdp = gridworld_mdp()
    source = mdp if compiled else PythonSampler(mdp)
    episodes = 20_000 if compiled else 3000
    res = q_learning(source, episodes, alpha=1.0, alpha_decay=0.7, epsilon=0.5, max_steps=60)
    V, pi, _ = value_iteration(mdp)
    live = ~mdp.terminal
    Q_star = q_from_v(mdp, V)
    near = optimal_action_mask(Q_star, atol=1e-3)[np.arange(mdp.num_states), res.policy]
    assert near[live].all(), (res.policy, pi)


def test_q_learning_is_deterministic_and_its_epsilon_decays() -> None:
    mdp = random_mdp(10, 3, seed=4)
    a = q_learning(mdp, 200, seed=7)
    b = q_learning(mdp, 200, seed=7)
    c = q_learning(mdp, 200, seed=8)
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.array_equal(a.q, c.q)
    sched = EpsilonSchedule(1.0, 0.1, 10)
    assert sched(0) == 1.0 and sched(5) == pytest.approx(0.55) and sched(100) == 0.1


def test_q_learning_agrees_with_value_iteration_on_the_lane_keeping_mdp(
    lane: LaneKeepingMDP,
) -> None:
    mdp = lane.mdp
    res = q_learning(mdp, 20_000, alpha=1.0, alpha_decay=0.7, epsilon=0.5, max_steps=100)
    V, pi, _ = value_iteration(mdp)
    visited = (res.visits.sum(axis=1) >= 100) & ~mdp.terminal
    assert visited.sum() >= 0.9 * (~mdp.terminal).sum()
    agree = float(np.mean(res.policy[visited] == pi[visited]))
    assert agree >= 0.9, agree


# --- the lane-keeping MDP ---------------------------------------------------------------------


def test_lane_keeping_mdp_shape_and_solvers_agree(lane: LaneKeepingMDP) -> None:
    mdp = lane.mdp
    assert mdp.num_states == 9 * 9 + 1 and mdp.num_actions == 5
    assert mdp.terminal[lane.off_track_state] and mdp.terminal.sum() == 1
    assert lane.dt_s == pytest.approx(0.1)
    V_vi, pi_vi, _ = value_iteration(mdp, tol=1e-9)
    V_pi, pi_pi, _ = policy_iteration(mdp)
    assert np.max(np.abs(V_vi - V_pi)) < 1e-6
    assert_same_policy_up_to_ties(mdp, pi_vi, pi_pi)
    # Centred and aligned is the best place to be; the edges are worse.
    centre = int(lane.state_of(0.0, 0.0))
    assert V_pi[centre] >= 0.95 * V_pi.max()
    assert V_pi[int(lane.state_of(0.95, 0.25))] < V_pi[centre]


def test_lane_keeping_mdp_is_seeded() -> None:
    a = lane_keeping_mdp(5, 5, samples=8, seed=3)
    b = lane_keeping_mdp(5, 5, samples=8, seed=3)
    c = lane_keeping_mdp(5, 5, samples=8, seed=4)
    np.testing.assert_array_equal(a.mdp.P, b.mdp.P)
    np.testing.assert_array_equal(a.mdp.R, b.mdp.R)
    assert not np.array_equal(a.mdp.R, c.mdp.R)


@pytest.mark.parametrize("track", ["oval", "straight"])
@pytest.mark.parametrize("reward", ["env", "centre"])
def test_optimal_lane_policy_steers_back_and_stays_on_the_road(track: str, reward: str) -> None:
    lane = lane_keeping_mdp(track=track, reward=reward, seed=1)
    _, pi, _ = value_iteration(lane.mdp)
    steer = np.asarray(lane.steer)
    # Left of the axis (trackPos > 0) and aligned: steer right (negative); mirrored: left.
    for pos in (0.4, 0.6):
        assert steer[pi[int(lane.state_of(pos, 0.0))]] < 0
        assert steer[pi[int(lane.state_of(-pos, 0.0))]] > 0
    rng = np.random.default_rng(0)
    n = 32
    abs_pos = drive_policy(
        lane, pi, rng.uniform(-0.6, 0.6, n), rng.uniform(-0.1, 0.1, n), decisions=300
    )
    assert abs_pos.shape == (300 * lane.control_steps, n)
    assert abs_pos.max() < 1.0
    assert abs_pos[-250:].mean() < 0.3


# --- validation -------------------------------------------------------------------------------


def test_bad_mdps_are_named() -> None:
    good = chain_mdp()
    P, R, term = np.array(good.P), np.array(good.R), np.array(good.terminal)
    bad_rows = P.copy()
    bad_rows[1, 0, 1] = 0.7
    with pytest.raises(ValueError, match=r"sum to 1: P\[1, 0, :\]"):
        FiniteMDP(bad_rows, R, 0.9)
    with pytest.raises(ValueError, match=r"P must have shape \(S, A, S\)"):
        FiniteMDP(P[:, :, :2], R, 0.9)
    with pytest.raises(ValueError, match=r"R must have shape"):
        FiniteMDP(P, R[:, :1], 0.9)
    for gamma in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="gamma"):
            FiniteMDP(P, R, gamma)
    negative = P.copy()
    negative[0, 1] = [1.2, -0.2, 0.0]
    with pytest.raises(ValueError, match="negative probability"):
        FiniteMDP(negative, R, 0.9)
    with pytest.raises(ValueError, match="NaN"):
        FiniteMDP(P, np.full_like(R, np.nan), 0.9)
    with pytest.raises(ValueError, match="terminal"):
        FiniteMDP(P, R, 0.9, term[:2])
    with pytest.raises(ValueError, match="every state is terminal"):
        FiniteMDP(P, R, 0.9, np.ones(3, dtype=bool))
    with pytest.raises(ValueError, match="policy"):
        evaluate_policy(good, np.array([0, 5, 0]))
    with pytest.raises(ValueError, match="alpha"):
        q_learning(good, 10, alpha=0.0)
    with pytest.raises(ValueError, match="speed_kmh"):
        lane_keeping_mdp(speed_kmh=0.0)
    with pytest.raises(ValueError, match="steer_change"):
        lane_keeping_mdp(reward_weights={"steer_change": 1.0})


def test_mdp_arrays_are_read_only_copies() -> None:
    P = np.array(chain_mdp().P)
    mdp = FiniteMDP(P, np.zeros((3, 2)), 0.5)
    P[0, 0, 0] = 0.0
    assert mdp.P[0, 0, 0] == 1.0
    with pytest.raises(ValueError):
        mdp.P[0, 0, 0] = 0.5


# --- the agent on the real env ----------------------------------------------------------------


def train(agent: QLearningAgent, steps: int, num_envs: int = 8, seed: int = 0) -> dict:
    """A minimal loop: epsilon-greedy acting, true next observations, episode bookkeeping."""
    envs = TiledVectorActions(kerb.make_vec("kerb/LaneKeeping-v0", num_envs), agent.tiling)
    obs, _ = envs.reset(seed=seed)
    ret, length = np.zeros(num_envs), np.zeros(num_envs, dtype=np.int64)
    returns, lengths, metrics = [], [], {}
    for _ in range(steps // num_envs):
        actions = agent.act(obs, explore=True)
        nxt, rew, term, trunc, info = envs.step(actions)
        done = term | trunc
        real_next = nxt.copy()
        if done.any():
            real_next[done] = info["final_obs"][done]
        agent.observe(obs, actions, rew, real_next, term, trunc)
        metrics = agent.update() or metrics
        ret += rew
        length += 1
        for i in np.flatnonzero(done):
            returns.append(ret[i])
            lengths.append(length[i])
        ret[done] = 0.0
        length[done] = 0
        obs = nxt
    return {"returns": np.array(returns), "lengths": np.array(lengths), "metrics": metrics}


def make_agent(seed: int = 0, num_envs: int = 8, **overrides: object) -> QLearningAgent:
    envs = kerb.make_vec("kerb/LaneKeeping-v0", 1)
    cfg = QLearningConfig(seed=seed, **overrides)
    return QLearningAgent(envs.single_observation_space, envs.single_action_space, cfg, num_envs)


def test_observation_columns_match_the_default_spec() -> None:
    spec = ObservationSpec.from_keys("default")
    bins = ObservationBins.from_config(QLearningConfig())
    assert spec.size == 29
    assert bins.columns == (20, 0, 21)  # trackPos, angle, speedX
    assert spec.scale[0] == pytest.approx(1 / np.pi) and spec.scale[21] == pytest.approx(1 / 300)
    # An observation at trackPos 0.2, angle 0.1 rad, 50 km/h falls in the matching bins.
    obs = np.zeros((1, 29), dtype=np.float32)
    obs[0, [20, 0, 21]] = [0.2, 0.1 / np.pi, 50.0 / 300.0]
    pos_bin, ang_bin, speed_bin = np.unravel_index(bins.states(obs)[0], bins.sizes)
    assert (pos_bin, ang_bin, speed_bin) == (4, 5, 2)
    with pytest.raises(ValueError, match="angle"):
        ObservationBins.from_config(QLearningConfig(obs_keys="paper"))


def test_agent_follows_the_protocol() -> None:
    agent = make_agent()
    assert isinstance(agent, Agent)
    assert agent.algo == "qlearning" and agent.discrete
    assert agent.tiling.n == agent.num_actions == 15
    assert agent.buffer_state() == {}
    agent.load_buffer_state({})
    with pytest.raises(ValueError, match="replay"):
        agent.load_buffer_state({"obs": np.zeros(3)})
    assert agent.update() == {}


def test_agent_improves_on_the_real_env() -> None:
    agent = make_agent(epsilon_decay_steps=10_000)
    out = train(agent, 20_000)
    returns, lengths = out["returns"], out["lengths"]
    assert returns.shape[0] >= 16
    first, last = slice(0, 8), slice(-8, None)
    assert returns[last].mean() > 10.0 * max(returns[first].mean(), 0.1), returns
    assert lengths[last].mean() > 1.5 * lengths[first].mean(), lengths
    m = out["metrics"]
    assert m["charts/epsilon"] == pytest.approx(0.05)
    # Measured: 46 of the 196 states visited (0.235; 0.18-0.25 for seeds 1-3), mean |TD error|
    # 0.058 (0.039-0.049 for seeds 1-3).
    assert 0.15 < m["charts/states_visited"] < 0.35 and 0.02 < m["losses/td_abs"] < 0.15


def test_agent_is_deterministic_and_round_trips_its_state() -> None:
    a, b, c = make_agent(seed=1), make_agent(seed=1), make_agent(seed=2)
    for agent in (a, b, c):
        train(agent, 2000, num_envs=4, seed=5)
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.array_equal(a.q, c.q)
    state = a.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    d = make_agent(seed=99)
    d.load_state_dict(state)
    np.testing.assert_array_equal(d.q, a.q)
    np.testing.assert_array_equal(d.visits, a.visits)
    assert d.steps == a.steps
    obs = np.zeros((4, 29), dtype=np.float32)
    np.testing.assert_array_equal(d.act(obs, explore=True), a.act(obs, explore=True))
    train(a, 400, num_envs=4, seed=6)
    train(d, 400, num_envs=4, seed=6)
    np.testing.assert_array_equal(d.q, a.q)
    with pytest.raises(ValueError, match="missing 'rng'"):
        d.load_state_dict({k: v for k, v in state.items() if k != "rng"})
    with pytest.raises(ValueError, match="shape"):
        d.load_state_dict({**state, "q": torch.zeros(3, 3, dtype=torch.float64)})


def test_policy_module_maps_observations_to_the_table() -> None:
    agent = make_agent()
    train(agent, 2000, num_envs=4)
    rng = np.random.default_rng(0)
    obs = np.zeros((256, 29), dtype=np.float32)
    obs[:, 20] = rng.uniform(-1.2, 1.2, 256)
    obs[:, 0] = rng.uniform(-0.3, 0.3, 256) / np.pi
    obs[:, 21] = rng.uniform(0.0, 90.0, 256) / 300.0
    module = agent.policy()
    with torch.no_grad():
        q = module(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(q, agent.q[agent.bins.states(obs)], rtol=1e-6, atol=1e-6)
    greedy = agent.act(obs, explore=False)
    learnt = q.max(axis=1) > q.min(axis=1)
    assert learnt.any()
    np.testing.assert_array_equal(q.argmax(axis=1)[learnt], greedy[learnt])
    batch = torch.export.Dim("batch")
    exported = torch.export.export(
        module, (torch.from_numpy(obs[:2]),), dynamic_shapes=({0: batch},)
    )
    np.testing.assert_array_equal(exported.module()(torch.from_numpy(obs)).numpy(), q)


def test_bad_agent_configs_are_named() -> None:
    with pytest.raises(ValueError, match="gamma"):
        QLearningConfig(gamma=1.0)
    with pytest.raises(ValueError, match="track_pos_edges"):
        QLearningConfig(track_pos_edges=(0.5, 0.1))
    with pytest.raises(ValueError, match="steering tiles"):
        QLearningConfig(steer_tiles=(2.0,))
    obs_space = gym.spaces.Box(-1.0, 1.0, (29,))
    with pytest.raises(ValueError, match="discrete actions"):
        QLearningAgent(obs_space, gym.spaces.Discrete(3))
    with pytest.raises(ValueError, match="obs_keys"):
        QLearningAgent(gym.spaces.Box(0, 255, (64, 64, 3)), gym.spaces.Discrete(15))
    # The tiled env's own action space is accepted.
    assert QLearningAgent(obs_space, gym.spaces.Discrete(15)).num_actions == 15
