"""Finite MDPs on arrays, their exact solvers, and tabular Q-learning.

The paper's Section II poses driving as an MDP and names value iteration and policy iteration
as the solvers for a finite state space, and Q-learning with the temporal-difference update

    Q(s, a) <- Q(s, a) + alpha [r + gamma max_a' Q(s', a') - Q(s, a)]

as the model-free one. This module holds all three on plain arrays (numpy and numba, no
simulator, gymnasium or torch): :class:`FiniteMDP`, :func:`value_iteration`,
:func:`policy_iteration` and :func:`q_learning` with its :class:`EpsilonSchedule`.
:mod:`kerb.agents.lane_mdp` builds a lane-keeping MDP from the simulator;
:mod:`kerb.agents.tabular` is the Q-learning agent on the real vector env.

Conventions. ``P`` is (S, A, S) with ``P[s, a, s']`` the probability of moving from ``s`` to
``s'`` under ``a``; ``R`` is (S, A), the expected reward of taking ``a`` in ``s`` (collected on
the way, including the step that enters a terminal state). A terminal state ends the episode:
its value is 0 and nothing is bootstrapped from it, whatever its row of ``P`` says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol

import numpy as np
from numba import njit

PROB_ATOL = 1e-6
"""Tolerance on each row of ``P`` summing to 1."""

# --- finite MDPs ----------------------------------------------------------------------------


def _as_float_array(name: str, x: Any) -> np.ndarray:
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be an array of numbers: {err}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _sampling_cdf(p: np.ndarray) -> np.ndarray:
    """Cumulative probabilities along the last axis for inverse-CDF sampling with
    ``searchsorted(cdf, u, side="right")``, u in [0, 1): from the last outcome of positive
    probability on the entries are inf, so round-off never picks an impossible outcome."""
    cdf = np.cumsum(p, axis=-1)
    last = p.shape[-1] - 1 - np.argmax((p > 0.0)[..., ::-1], axis=-1)
    cdf[np.arange(p.shape[-1]) >= last[..., None]] = np.inf
    return cdf


@dataclass(frozen=True, eq=False)
class FiniteMDP:
    """A finite MDP on arrays, validated on construction (a bad one raises ValueError).

    The arrays are copied and made read-only. ``initial`` is the distribution episodes start
    from when transitions are sampled (:meth:`reset`); by default uniform over the
    non-terminal states.
    """

    P: np.ndarray
    """Transition probabilities (S, A, S): ``P[s, a, s']``; every row sums to 1."""
    R: np.ndarray
    """Expected reward (S, A) of taking action ``a`` in state ``s``."""
    gamma: float
    """Discount factor per decision, in [0, 1)."""
    terminal: np.ndarray | None = None
    """Boolean mask (S,) of terminal (absorbing, zero-value) states; None: no terminal state."""
    initial: np.ndarray | None = None
    """Start distribution (S,) for sampled episodes; None: uniform over non-terminal states."""

    def __post_init__(self) -> None:
        P = _as_float_array("P", self.P)
        R = _as_float_array("R", self.R)
        if P.ndim != 3 or P.shape[0] != P.shape[2]:
            raise ValueError(f"P must have shape (S, A, S), got {P.shape}")
        S, A = P.shape[0], P.shape[1]
        if S < 1 or A < 1:
            raise ValueError(f"P needs at least one state and one action, got shape {P.shape}")
        if R.shape != (S, A):
            raise ValueError(f"R must have shape (S, A) = ({S}, {A}) to match P, got {R.shape}")
        if np.any(P < 0.0):
            s, a, s2 = np.argwhere(P < 0.0)[0]
            raise ValueError(f"P has a negative probability P[{s}, {a}, {s2}] = {P[s, a, s2]}")
        sums = P.sum(axis=2)
        bad = np.abs(sums - 1.0) > PROB_ATOL
        if np.any(bad):
            s, a = np.argwhere(bad)[0]
            raise ValueError(
                f"rows of P must sum to 1: P[{s}, {a}, :] sums to {sums[s, a]:.9g} "
                f"({int(bad.sum())} bad row(s))"
            )
        gamma = float(self.gamma)
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.terminal is None:
            terminal = np.zeros(S, dtype=bool)
        else:
            terminal = np.array(self.terminal)
            if terminal.shape != (S,) or terminal.dtype != np.bool_:
                raise ValueError(
                    f"terminal must be a boolean mask of shape ({S},), "
                    f"got {terminal.dtype} {terminal.shape}"
                )
        if terminal.all():
            raise ValueError("every state is terminal: the MDP has nothing to decide")
        if self.initial is None:
            initial = (~terminal).astype(np.float64) / float((~terminal).sum())
        else:
            initial = _as_float_array("initial", self.initial)
            if initial.shape != (S,):
                raise ValueError(f"initial must have shape ({S},), got {initial.shape}")
            if np.any(initial < 0.0) or abs(initial.sum() - 1.0) > PROB_ATOL:
                raise ValueError("initial must be a probability distribution over the states")
        for name, arr in (("P", P), ("R", R), ("terminal", terminal), ("initial", initial)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "gamma", gamma)

    @property
    def num_states(self) -> int:
        return int(self.P.shape[0])

    @property
    def num_actions(self) -> int:
        return int(self.P.shape[1])

    @cached_property
    def _cdf(self) -> np.ndarray:
        return _sampling_cdf(self.P)

    @cached_property
    def _initial_cdf(self) -> np.ndarray:
        return _sampling_cdf(self.initial)

    def reset(self, rng: np.random.Generator) -> int:
        """A start state drawn from :attr:`initial`."""
        return int(np.searchsorted(self._initial_cdf, rng.random(), side="right"))

    def step(self, state: int, action: int, rng: np.random.Generator) -> tuple[float, int, bool]:
        """(reward, next state, terminated) of one sampled transition; the reward is the
        expected reward ``R[state, action]``."""
        nxt = int(np.searchsorted(self._cdf[state, action], rng.random(), side="right"))
        return float(self.R[state, action]), nxt, bool(self.terminal[nxt])


def random_mdp(
    num_states: int,
    num_actions: int,
    gamma: float = 0.9,
    *,
    branching: int = 3,
    seed: int = 0,
) -> FiniteMDP:
    """A random MDP: each (s, a) reaches ``branching`` random successors with Dirichlet
    probabilities, rewards standard normal; no terminal state."""
    if not 1 <= branching <= num_states:
        raise ValueError(f"branching must be in 1..{num_states}, got {branching}")
    rng = np.random.default_rng(seed)
    P = np.zeros((num_states, num_actions, num_states))
    for s in range(num_states):
        for a in range(num_actions):
            succ = rng.choice(num_states, size=branching, replace=False)
            P[s, a, succ] = rng.dirichlet(np.ones(branching))
    R = rng.standard_normal((num_states, num_actions))
    return FiniteMDP(P, R, gamma)


# --- exact solvers --------------------------------------------------------------------------


def q_from_v(mdp: FiniteMDP, V: np.ndarray) -> np.ndarray:
    """Action values (S, A): ``R + gamma P V`` with terminal states worth 0 (their own rows 0)."""
    V = np.asarray(V, dtype=np.float64)
    if V.shape != (mdp.num_states,):
        raise ValueError(f"V must have shape ({mdp.num_states},), got {V.shape}")
    v = np.where(mdp.terminal, 0.0, V)
    Q = mdp.R + mdp.gamma * (mdp.P @ v)
    Q[mdp.terminal] = 0.0
    return Q


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """The greedy actions (S,) int64 of a table (S, A); ties go to the lowest action index."""
    return np.argmax(np.asarray(Q), axis=1).astype(np.int64)


def optimal_action_mask(Q: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """Boolean (S, A): the actions within ``atol`` of the best in their state (the ties)."""
    q = np.asarray(Q, dtype=np.float64)
    return q >= q.max(axis=1, keepdims=True) - atol


def _check_policy(mdp: FiniteMDP, policy: np.ndarray) -> np.ndarray:
    pi = np.asarray(policy)
    if pi.shape != (mdp.num_states,) or not np.issubdtype(pi.dtype, np.integer):
        raise ValueError(f"policy must be integer actions of shape ({mdp.num_states},)")
    if np.any((pi < 0) | (pi >= mdp.num_actions)):
        raise ValueError(f"policy actions must lie in 0..{mdp.num_actions - 1}")
    return pi.astype(np.int64)


def evaluate_policy(mdp: FiniteMDP, policy: np.ndarray) -> np.ndarray:
    """Exact value (S,) of a deterministic policy: the linear solve of
    ``(I - gamma P_pi) V = R_pi`` over the non-terminal states (terminal states are 0)."""
    pi = _check_policy(mdp, policy)
    live = ~mdp.terminal
    rows = np.arange(mdp.num_states)
    P_pi = mdp.P[rows, pi][np.ix_(live, live)]
    R_pi = mdp.R[rows, pi][live]
    V = np.zeros(mdp.num_states)
    V[live] = np.linalg.solve(np.eye(int(live.sum())) - mdp.gamma * P_pi, R_pi)
    return V


def value_iteration(
    mdp: FiniteMDP, tol: float = 1e-9, max_iterations: int = 100_000
) -> tuple[np.ndarray, np.ndarray, int]:
    """(V, greedy policy, sweeps) by repeated Bellman optimality backups from V = 0.

    Stops when one sweep changes V by less than ``tol (1 - gamma) / gamma`` (sup norm), which
    bounds ``|V - V*|`` by ``tol``; raises RuntimeError if that takes over ``max_iterations``.
    """
    if not tol > 0.0:
        raise ValueError(f"tol must be > 0, got {tol}")
    gamma = mdp.gamma
    threshold = math.inf if gamma == 0.0 else tol * (1.0 - gamma) / gamma
    V = np.zeros(mdp.num_states)
    for it in range(1, max_iterations + 1):
        V_new = q_from_v(mdp, V).max(axis=1)
        delta = float(np.max(np.abs(V_new - V)))
        V = V_new
        if delta < threshold:
            return V, greedy_policy(q_from_v(mdp, V)), it
    raise RuntimeError(f"value iteration did not reach tol={tol} in {max_iterations} sweeps")


def policy_iteration(
    mdp: FiniteMDP, max_iterations: int = 10_000
) -> tuple[np.ndarray, np.ndarray, int]:
    """(V, policy, improvement steps) by exact evaluation (:func:`evaluate_policy`) and greedy
    improvement, starting from action 0 everywhere.

    An action is only replaced by one that is better by more than a round-off margin, so the
    iteration cannot cycle between tied actions; it ends when the policy is stable.
    """
    pi = np.zeros(mdp.num_states, dtype=np.int64)
    rows = np.arange(mdp.num_states)
    for it in range(1, max_iterations + 1):
        V = evaluate_policy(mdp, pi)
        Q = q_from_v(mdp, V)
        best = greedy_policy(Q)
        margin = 1e-12 * max(1.0, float(np.max(np.abs(Q))))
        improve = Q[rows, best] > Q[rows, pi] + margin
        if not improve.any():
            return V, pi, it
        pi = np.where(improve, best, pi)
    raise RuntimeError(f"policy iteration did not stabilise in {max_iterations} steps")


# --- Q-learning on a finite MDP -------------------------------------------------------------


@dataclass(frozen=True)
class EpsilonSchedule:
    """Linear decay of the exploration rate from ``start`` to ``end`` over ``duration`` units
    (episodes for :func:`q_learning`, env steps for
    :class:`kerb.agents.tabular.QLearningAgent`), then ``end``."""

    start: float = 1.0
    """Exploration rate at time 0."""
    end: float = 0.05
    """Exploration rate from ``duration`` on."""
    duration: int = 1000
    """Length of the linear decay (>= 1)."""

    def __post_init__(self) -> None:
        for name in ("start", "end"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"epsilon {name} must be in [0, 1], got {v}")
        if self.duration < 1:
            raise ValueError(f"epsilon duration must be >= 1, got {self.duration}")

    def __call__(self, t: int | np.ndarray) -> float | np.ndarray:
        frac = np.clip(np.asarray(t, dtype=np.float64) / self.duration, 0.0, 1.0)
        out = (1.0 - frac) * self.start + frac * self.end
        return float(out) if np.ndim(out) == 0 else out


class TransitionSampler(Protocol):
    """Anything Q-learning can learn from by sampling: a :class:`FiniteMDP` is one."""

    gamma: float

    @property
    def num_states(self) -> int: ...

    @property
    def num_actions(self) -> int: ...

    def reset(self, rng: np.random.Generator) -> int:
        """A start state."""
        ...

    def step(self, state: int, action: int, rng: np.random.Generator) -> tuple[float, int, bool]:
        """(reward, next state, terminated)."""
        ...


@dataclass
class QLearningResult:
    """What :func:`q_learning` learnt and how its episodes went."""

    q: np.ndarray
    """The learnt table (S, A)."""
    visits: np.ndarray
    """Updates of each (s, a) (S, A)."""
    episode_returns: np.ndarray
    """Undiscounted return of each episode."""
    episode_lengths: np.ndarray
    """Steps of each episode."""

    @property
    def policy(self) -> np.ndarray:
        """The greedy policy (S,) of :attr:`q`."""
        return greedy_policy(self.q)


def check_alpha(alpha: float, alpha_decay: float) -> None:
    """Raise ValueError unless 0 < alpha <= 1 and 0 <= alpha_decay <= 1 (TD step sizes)."""
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    if not 0.0 <= alpha_decay <= 1.0:
        raise ValueError(f"alpha_decay must be in [0, 1], got {alpha_decay}")


def _epsilon_greedy(q_row: np.ndarray, eps: float, rng: np.random.Generator) -> int:
    """A uniform random action with probability ``eps``, else a greedy one (random tie)."""
    if rng.random() < eps:
        return int(rng.integers(q_row.shape[0]))
    best = np.flatnonzero(q_row == q_row.max())
    return int(best[0] if best.shape[0] == 1 else best[rng.integers(best.shape[0])])


@njit(cache=True)
def _q_learning_kernel(
    cdf: np.ndarray,
    R: np.ndarray,
    terminal: np.ndarray,
    initial_cdf: np.ndarray,
    gamma: float,
    alpha: float,
    alpha_decay: float,
    eps: np.ndarray,
    start_u: np.ndarray,
    u: np.ndarray,
    Q: np.ndarray,
    visits: np.ndarray,
    returns: np.ndarray,
    lengths: np.ndarray,
) -> None:
    """Episodes ``e`` of Q-learning on a finite MDP, in place; the uniforms ``u[e, t]`` pick
    (explore?, which action, which successor) at step ``t``, ``start_u[e]`` the start state."""
    num_actions = Q.shape[1]
    for e in range(u.shape[0]):
        s = np.searchsorted(initial_cdf, start_u[e], side="right")
        total = 0.0
        steps = 0
        for t in range(u.shape[1]):
            if u[e, t, 0] < eps[e]:
                a = min(int(u[e, t, 1] * num_actions), num_actions - 1)
            else:
                best = Q[s].max()
                ties = 0
                for k in range(num_actions):
                    if Q[s, k] == best:
                        ties += 1
                pick = min(int(u[e, t, 1] * ties), ties - 1)
                a = 0
                for k in range(num_actions):
                    if Q[s, k] == best:
                        if pick == 0:
                            a = k
                            break
                        pick -= 1
            s2 = np.searchsorted(cdf[s, a], u[e, t, 2], side="right")
            r = R[s, a]
            visits[s, a] += 1
            step = alpha if alpha_decay == 0.0 else alpha / visits[s, a] ** alpha_decay
            target = r if terminal[s2] else r + gamma * Q[s2].max()
            Q[s, a] += step * (target - Q[s, a])
            total += r
            steps = t + 1
            s = s2
            if terminal[s2]:
                break
        returns[e] = total
        lengths[e] = steps


def q_learning(
    source: TransitionSampler,
    episodes: int,
    *,
    alpha: float = 0.1,
    alpha_decay: float = 0.0,
    epsilon: EpsilonSchedule | float | None = None,
    max_steps: int = 200,
    q_init: float = 0.0,
    seed: int = 0,
) -> QLearningResult:
    """Tabular Q-learning (Watkins) by sampling episodes from ``source``.

    Each episode starts at ``source.reset`` and runs until a terminal state or ``max_steps``
    steps (a time limit: the last step still bootstraps). Actions are epsilon-greedy (greedy
    ties broken at random); every step applies
    ``Q[s, a] += alpha_n (r + gamma max_a' Q[s', a'] - Q[s, a])`` (no bootstrap into a
    terminal ``s'``) with ``alpha_n = alpha / n(s, a) ** alpha_decay`` for the n-th update of
    (s, a): ``alpha_decay = 0`` is the paper's constant step, values in (0.5, 1] meet the
    Robbins-Monro conditions. ``epsilon`` is per episode and defaults to a decay from 1 to
    0.05 over the first half of the episodes; Q-learning is off-policy, so a constant
    exploratory epsilon still learns the greedy policy's values.

    A :class:`FiniteMDP` source runs in a compiled kernel (millions of steps per second)
    drawing its transitions from ``P``; any other :class:`TransitionSampler` runs the same
    update in Python. Same seed, same result.
    """
    if episodes < 1 or max_steps < 1:
        raise ValueError(f"episodes and max_steps must be >= 1, got {episodes}, {max_steps}")
    check_alpha(alpha, alpha_decay)
    if epsilon is None:
        epsilon = EpsilonSchedule(1.0, 0.05, max(1, episodes // 2))
    elif not isinstance(epsilon, EpsilonSchedule):
        epsilon = EpsilonSchedule(float(epsilon), float(epsilon), 1)
    eps = np.asarray(epsilon(np.arange(episodes)), dtype=np.float64).reshape(episodes)
    rng = np.random.default_rng(seed)
    S, A = source.num_states, source.num_actions
    gamma = float(source.gamma)
    Q = np.full((S, A), float(q_init))
    visits = np.zeros((S, A), dtype=np.int64)
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    if isinstance(source, FiniteMDP):
        chunk = max(1, 1_000_000 // max_steps)
        for lo in range(0, episodes, chunk):
            hi = min(episodes, lo + chunk)
            _q_learning_kernel(
                source._cdf, source.R, source.terminal, source._initial_cdf, gamma, alpha,
                alpha_decay, eps[lo:hi], rng.random(hi - lo), rng.random((hi - lo, max_steps, 3)),
                Q, visits, returns[lo:hi], lengths[lo:hi],
            )  # fmt: skip
        return QLearningResult(Q, visits, returns, lengths)
    for ep in range(episodes):
        s = source.reset(rng)
        total = 0.0
        steps = 0
        for t in range(max_steps):
            a = _epsilon_greedy(Q[s], float(eps[ep]), rng)
            r, s2, done = source.step(s, a, rng)
            visits[s, a] += 1
            step = alpha if alpha_decay == 0.0 else alpha / visits[s, a] ** alpha_decay
            target = r if done else r + gamma * Q[s2].max()
            Q[s, a] += step * (target - Q[s, a])
            total += r
            steps = t + 1
            s = s2
            if done:
                break
        returns[ep] = total
        lengths[ep] = steps
    return QLearningResult(Q, visits, returns, lengths)
