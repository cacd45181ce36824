"""Abbeel & Ng's projection method: its pieces by hand and the whole on a chain with a known
expert."""

import math

import numpy as np
import pytest

import kerb  # noqa: F401  (registers the env ids)
from kerb.agents.demos import record_expert
from kerb.agents.irl import (
    DRIVING_FEATURES,
    ProjectionIRL,
    discounted_visitation,
    driving_features,
    feature_expectations,
    linear_reward_mdp,
    projection_step,
    tabular_feature_expectations,
)
from kerb.agents.mdp import (
    FiniteMDP,
    evaluate_policy,
    optimal_action_mask,
    q_from_v,
    value_iteration,
)
from kerb.sim.scr_fields import COL, N_SENSORS

# --- a 21-cell road: positions x = -10..10, actions left / stay / right ------------------------

HALF = 10
X = np.arange(-HALF, HALF + 1)
PHI = np.stack([X / HALF, (X / HALF) ** 2, (np.abs(X) == HALF).astype(float)], axis=1)
"""State features (21, 3): lateral position, its square, at the edge."""
W_TRUE = np.array([0.8, -1.0, -0.5])
"""The expert's reward: peaks at x = 4 (0.8 x/10 - (x/10)^2), the edges cost extra."""


def road() -> FiniteMDP:
    """A move succeeds with probability 0.9, else the car stays; walls at the ends."""
    S = X.size
    P = np.zeros((S, 3, S))
    for s in range(S):
        for a, dx in enumerate((-1, 0, 1)):
            P[s, a, min(max(s + dx, 0), S - 1)] += 0.9
            P[s, a, s] += 0.1
    return FiniteMDP(P, np.zeros((S, 3)), gamma=0.9)


BASE = road()


def solve(w: np.ndarray) -> np.ndarray:
    return value_iteration(linear_reward_mdp(BASE, PHI, w), tol=1e-10)[1]


def evaluate(policy: np.ndarray) -> np.ndarray:
    return tabular_feature_expectations(BASE, policy, PHI)


EXPERT = solve(W_TRUE / np.linalg.norm(W_TRUE))
MU_E = evaluate(EXPERT)


def test_the_expert_drives_to_its_lane() -> None:
    target = int(np.flatnonzero(X == 4)[0])
    assert EXPERT[target] == 1  # stays at x = 4
    assert np.all(EXPERT[:target] == 2) and np.all(EXPERT[target + 1 :] == 0)


# --- the pieces ---------------------------------------------------------------------------------


def test_feature_expectations_by_hand() -> None:
    phi = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 2.0], [3.0, 0.0]])
    starts = np.array([True, False, True, False])
    # Episode 1: [1, 0] + 0.5 [1, 1] = [1.5, 0.5]; episode 2: [0, 2] + 0.5 [3, 0] = [1.5, 2].
    np.testing.assert_allclose(feature_expectations(phi, starts, 0.5), [1.5, 1.25])
    np.testing.assert_allclose(feature_expectations(phi, np.ones(4, bool), 0.5), [1.25, 0.75])
    with pytest.raises(ValueError, match="episode_starts"):
        feature_expectations(phi, np.array([False, True, False, False]), 0.5)
    with pytest.raises(ValueError, match="gamma"):
        feature_expectations(phi, starts, 1.5)


def test_projection_step_by_hand() -> None:
    # a = ((2, 2, 0) . (1, 2, 2)) / ||(2, 2, 0)||^2 = 6 / 8 = 0.75
    mu_bar, w, t = projection_step([1.0, 2.0, 2.0], [0.0, 0.0, 0.0], [2.0, 2.0, 0.0])
    np.testing.assert_allclose(mu_bar, [1.5, 1.5, 0.0])
    np.testing.assert_allclose(w, [-0.5, 0.5, 2.0])
    assert t == pytest.approx(math.sqrt(4.5))
    # From a non-zero start: d = (4, 0), a = (4 * 3) / 16 = 0.75.
    mu_bar, w, t = projection_step([4.0, 5.0], [1.0, 1.0], [5.0, 1.0])
    np.testing.assert_allclose(mu_bar, [4.0, 1.0])
    np.testing.assert_allclose(w, [0.0, 4.0])
    assert t == pytest.approx(4.0)
    # Past the new point the step is clipped to it (a = 2 -> 1); a repeat changes nothing.
    mu_bar, _, t = projection_step([1.0, 0.0], [0.0, 0.0], [0.5, 0.0])
    np.testing.assert_allclose(mu_bar, [0.5, 0.0])
    assert t == pytest.approx(0.5)
    mu_bar, _, t = projection_step([1.0, 0.0], [0.2, 0.0], [0.2, 0.0])
    np.testing.assert_allclose(mu_bar, [0.2, 0.0])
    assert t == pytest.approx(0.8)
    with pytest.raises(ValueError, match="one length"):
        projection_step([1.0, 0.0], [0.0], [0.0, 1.0])


def test_driving_features_by_hand() -> None:
    rows = np.zeros((3, N_SENSORS))
    rows[0, [COL["trackPos"], COL["angle"], COL["speedX"]]] = [0.5, -math.pi / 4, 120.0]
    rows[1, [COL["trackPos"], COL["angle"], COL["speedX"]]] = [-1.5, 0.1, 80.0]
    f = driving_features(rows, speed_limit_kmh=100.0)
    assert f.shape == (3, 4) and len(DRIVING_FEATURES) == 4
    np.testing.assert_allclose(f[0], [0.5, 0.25, 0.2, 0.0])
    np.testing.assert_allclose(f[1], [1.5, 0.1 / math.pi, 0.0, 1.0])
    np.testing.assert_allclose(f[2], [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="79"):
        driving_features(np.zeros((2, 5)), 90.0)
    with pytest.raises(ValueError, match="speed_limit_kmh"):
        driving_features(rows, 0.0)


def test_the_experts_driving_features_on_the_oval() -> None:
    demos = record_expert("kerb/LaneKeeping-v0", 2, 0, {"track": "oval"}, max_steps=150)
    mu = feature_expectations(driving_features(demos.sensors, 90.0), demos.episode_starts, 0.99)
    horizon = (1 - 0.99**150) / (1 - 0.99)  # discounted length of a 150-step episode
    assert mu[3] == 0.0  # never off the road
    assert mu[2] < 1e-3 * horizon  # not over the limit (it accelerates from a standstill)
    assert 0.0 < mu[0] < 0.3 * horizon  # near the centre on average


def test_exact_feature_expectations_match_the_value() -> None:
    """w . mu(pi) is the policy's expected value from the start distribution, also with a
    terminal state; the visitation is the discounted sum of the state distributions."""
    P = BASE.P.copy()
    terminal = np.zeros(X.size, bool)
    terminal[0] = True
    mdp = FiniteMDP(P, np.zeros((X.size, 3)), 0.9, terminal=terminal)
    policy = np.full(X.size, 0, dtype=np.int64)  # always left, into the terminal cell
    w = np.array([0.3, -0.7, 0.2])
    value = mdp.initial @ evaluate_policy(linear_reward_mdp(mdp, PHI, w), policy)
    assert w @ tabular_feature_expectations(mdp, policy, PHI) == pytest.approx(value)
    live = ~terminal
    P_pi = P[np.arange(X.size), policy] * live[None, :]
    rho, d = mdp.initial.copy(), np.zeros(X.size)
    for t in range(400):
        d += 0.9**t * rho * live
        rho = rho @ P_pi
    np.testing.assert_allclose(discounted_visitation(mdp, policy), d, atol=1e-12)
    assert discounted_visitation(mdp, policy)[0] == 0.0


# --- the method -------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 4, 5])
def test_projection_recovers_the_expert_on_the_road(seed: int) -> None:
    tol = 1e-4
    res = ProjectionIRL(solve, evaluate, MU_E, tolerance=tol, max_iters=50, seed=seed).run()
    assert res.converged and res.margins[-1] < tol
    assert res.iterations >= 5  # a real search, not a lucky first guess
    assert res.margins[0] > 1.0
    assert np.all(np.diff(res.margins) <= 1e-12)  # t never grows
    # The mixture attains mu_bar, and mu_bar is within tolerance of the expert's.
    assert res.mixture.sum() == pytest.approx(1.0) and np.all(res.mixture >= 0)
    np.testing.assert_allclose(res.mixture @ res.mus, res.mu_bar, atol=1e-9)
    assert np.linalg.norm(res.mu_bar - MU_E) < tol
    # The policy found last, and the nearest single one, is the expert's.
    np.testing.assert_array_equal(res.policies[res.best], EXPERT)
    assert res.distances[res.best] < tol
    # Under the learnt weights that produced it, the expert's actions are optimal everywhere.
    w = res.weights[res.best - 1]
    mdp = linear_reward_mdp(BASE, PHI, w)
    best = optimal_action_mask(q_from_v(mdp, value_iteration(mdp, tol=1e-10)[0]), atol=1e-6)
    assert best[np.arange(X.size), EXPERT].all()
    assert w @ MU_E >= max(w @ mu for mu in res.mus) - 1e-9
    assert res.weights.shape == (res.iterations, 3)
    np.testing.assert_allclose(np.linalg.norm(res.weights, axis=1), 1.0)


def test_a_mixed_expert_is_matched_by_the_mixture() -> None:
    """An expert that mixes two lanes is no single deterministic policy: only the mixture of
    the policies found gets near its feature expectations."""
    left = solve(np.array([-0.3, -1.0, -0.5]))  # stays at x = -2 (its reward peaks at -1.5)
    mu_mix = 0.5 * evaluate(EXPERT) + 0.5 * evaluate(left)
    tol = 0.1
    res = ProjectionIRL(solve, evaluate, mu_mix, tolerance=tol, max_iters=200, seed=0).run()
    assert res.converged
    assert np.linalg.norm(res.mixture @ res.mus - mu_mix) < tol
    assert res.distances.min() > 3 * tol
    assert np.all(np.diff(res.margins) <= 1e-12)


def test_a_solver_that_returns_no_new_behaviour_stops_the_iteration() -> None:
    """A solver stuck on one policy (as a driving agent that learns to stand still whatever
    the weights) leaves mu_bar, the weights and the margin unchanged: the iteration stops
    after that policy instead of solving the same problem until max_iters."""
    stuck = np.zeros(X.size, dtype=np.int64)
    calls: list[np.ndarray] = []

    def stuck_solver(w: np.ndarray) -> np.ndarray:
        calls.append(w)
        return stuck

    res = ProjectionIRL(stuck_solver, evaluate, MU_E, max_iters=10, seed=0).run(stuck)
    assert res.stalled and not res.converged
    assert res.iterations == 1 and len(calls) == 1
    assert res.margins[1] == pytest.approx(res.margins[0])
    res = ProjectionIRL(solve, evaluate, MU_E, tolerance=1e-4, max_iters=3, seed=0).run()
    assert not res.stalled


def test_iteration_limit_and_bad_inputs() -> None:
    res = ProjectionIRL(solve, evaluate, MU_E, tolerance=1e-4, max_iters=3, seed=0).run()
    assert not res.converged and res.iterations == 3
    assert len(res.policies) == 4 and res.margins.shape == (4,) and res.margins[-1] > 1e-4
    left = np.zeros(X.size, dtype=np.int64)
    res = ProjectionIRL(solve, evaluate, MU_E, max_iters=1).run(left)
    np.testing.assert_array_equal(res.policies[0], left)
    with pytest.raises(ValueError, match="tolerance"):
        ProjectionIRL(solve, evaluate, MU_E, tolerance=0.0)
    with pytest.raises(ValueError, match="max_iters"):
        ProjectionIRL(solve, evaluate, MU_E, max_iters=0)
    with pytest.raises(ValueError, match="evaluate returned"):
        ProjectionIRL(solve, lambda p: np.zeros(2), MU_E).run()
