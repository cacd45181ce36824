"""Tabular reinforcement learning: finite MDPs, their exact solvers, and Q-learning.

The paper's Section II poses driving as an MDP and names value iteration and policy iteration
as the solvers for a finite state space, and Q-learning with the temporal-difference update

    Q(s, a) <- Q(s, a) + alpha [r + gamma max_a' Q(s', a') - Q(s, a)]

as the model-free one. This file holds all three on plain arrays, a small lane-keeping MDP whose
transitions are sampled from the embedded simulator (so the solvers' policy can be checked on
the real car), and :class:`QLearningAgent`, the same TD update on a binned observation of the
real vector env, behind the :class:`kerb.agents.base.Agent` protocol.

Conventions. ``P`` is (S, A, S) with ``P[s, a, s']`` the probability of moving from ``s`` to
``s'`` under ``a``; ``R`` is (S, A), the expected reward of taking ``a`` in ``s`` (collected on
the way, including the step that enters a terminal state). A terminal state ends the episode:
its value is 0 and nothing is bootstrapped from it, whatever its row of ``P`` says.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, ClassVar, Protocol

import gymnasium as gym
import numpy as np
import torch
from numba import njit

from kerb.envs.actions import ActionTiling
from kerb.envs.observations import ObservationSpec
from kerb.envs.rewards import TERM_INDEX, V_REF_MPS, RewardSpec
from kerb.sim import car as car_model
from kerb.sim.scr_fields import SIZES
from kerb.sim.track import Segment, Track
from kerb.sim.world import World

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
    (episodes for :func:`q_learning`, env steps for :class:`QLearningAgent`), then ``end``."""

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


def _check_alpha(alpha: float, alpha_decay: float) -> None:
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
    _check_alpha(alpha, alpha_decay)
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


# --- a lane-keeping MDP sampled from the simulator -------------------------------------------


def straight_track(length_m: float = 1000.0, width_m: float = 15.0) -> Track:
    """An open straight road (one segment), for controller studies without curvature."""
    return Track("straight", [Segment("str", length=length_m)], width_m, category="straight")


def _lane_states(
    pos_edges: np.ndarray, ang_edges: np.ndarray, track_pos: np.ndarray, angle: np.ndarray
) -> np.ndarray:
    """Lane-keeping states (int64) of (trackPos, angle) pairs; |trackPos| > 1 is off-track."""
    pos = np.asarray(track_pos, dtype=np.float64)
    n_pos, n_angle = pos_edges.shape[0] - 1, ang_edges.shape[0] - 1
    i = np.clip(np.searchsorted(pos_edges, pos, side="right") - 1, 0, n_pos - 1)
    j = np.searchsorted(ang_edges[1:-1], np.asarray(angle, dtype=np.float64), side="right")
    return np.where(np.abs(pos) > 1.0, n_pos * n_angle, i * n_angle + j).astype(np.int64)


@dataclass(frozen=True, eq=False)
class LaneKeepingMDP:
    """A finite lane-keeping MDP estimated from the simulator (see :func:`lane_keeping_mdp`).

    State ``i * n_angle + j`` is trackPos bin ``i`` and angle bin ``j``; the last state,
    :attr:`off_track_state`, is the terminal one the car enters when it leaves the road.
    Action ``k`` is the steering command :attr:`steer` ``[k]`` held for one decision.
    """

    mdp: FiniteMDP
    """The estimated MDP."""
    track_pos_edges: np.ndarray
    """trackPos bin edges (n_pos + 1,), from -1 to 1."""
    angle_edges: np.ndarray
    """SCR angle bin edges [rad] (n_angle + 1,); angles beyond them fall in the end bins."""
    steer: tuple[float, ...]
    """Steering command of each action (+1 full left)."""
    speed_kmh: float
    """Speed the throttle holds [km/h]."""
    control_steps: int
    """Simulator steps per decision."""
    dt_s: float
    """Duration of one decision [s]."""
    track: Track
    """The track the transitions were sampled on."""
    samples: int
    """Simulated transitions per (state, action)."""
    build_seconds: float
    """Wall time of the sampling [s]."""
    reward: str
    """``"env"`` (the env's reward terms) or ``"centre"`` (-|trackPos| per step)."""

    @property
    def n_pos(self) -> int:
        return int(self.track_pos_edges.shape[0] - 1)

    @property
    def n_angle(self) -> int:
        return int(self.angle_edges.shape[0] - 1)

    @property
    def off_track_state(self) -> int:
        return self.n_pos * self.n_angle

    def state_of(self, track_pos: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """States (int64) of cars at ``track_pos`` and SCR ``angle`` [rad]; off-track
        (|trackPos| > 1) cars are in :attr:`off_track_state`."""
        return _lane_states(self.track_pos_edges, self.angle_edges, track_pos, angle)

    def centres(self) -> np.ndarray:
        """(trackPos, angle [rad]) at the centre of every non-terminal state, (S - 1, 2)."""
        pc = 0.5 * (self.track_pos_edges[:-1] + self.track_pos_edges[1:])
        ac = 0.5 * (self.angle_edges[:-1] + self.angle_edges[1:])
        pos, ang = np.meshgrid(pc, ac, indexing="ij")
        return np.stack([pos.ravel(), ang.ravel()], axis=1)

    def steer_of(self, policy: np.ndarray, track_pos: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """Steering commands of a policy (S,) for cars at ``track_pos`` and ``angle``."""
        return np.asarray(self.steer)[np.asarray(policy)[self.state_of(track_pos, angle)]]


def speed_holding_pedals(speed_kmh: np.ndarray, target_kmh: float) -> tuple[np.ndarray, ...]:
    """(accel, brake) of a proportional speed controller (0.1 per km/h, the expert's gain)."""
    err = 0.1 * (target_kmh - np.asarray(speed_kmh))
    return np.clip(err, 0.0, 1.0), np.clip(-err, 0.0, 1.0)


def _step_reward(
    sensors_pos: np.ndarray,
    angle: np.ndarray,
    speed_kmh: np.ndarray,
    off: np.ndarray,
    reward: str,
    weights: np.ndarray,
    off_track_penalty: float,
) -> np.ndarray:
    if reward == "centre":
        return -np.abs(sensors_pos) - off_track_penalty * off
    v = speed_kmh / 3.6
    along = v * np.cos(angle)
    return (
        weights[TERM_INDEX["speed_along"]] * along / V_REF_MPS
        - weights[TERM_INDEX["lateral_speed"]] * np.abs(v * np.sin(angle)) / V_REF_MPS
        - weights[TERM_INDEX["off_centre"]] * np.abs(v) * np.abs(sensors_pos) / V_REF_MPS
        - weights[TERM_INDEX["off_track"]] * off
        + weights[TERM_INDEX["alive"]]
    )


def lane_keeping_mdp(
    track_pos_bins: int = 9,
    angle_bins: int = 9,
    *,
    max_angle_rad: float = 0.3,
    speed_kmh: float = 60.0,
    track: str | Track = "oval",
    steer: Sequence[float] = (-0.3, -0.1, 0.0, 0.1, 0.3),
    control_steps: int = 5,
    samples: int = 64,
    gamma: float = 0.95,
    reward: str = "env",
    reward_weights: Mapping[str, float] | None = None,
    off_track_penalty: float = 100.0,
    seed: int = 0,
) -> LaneKeepingMDP:
    """Estimate a lane-keeping MDP by sampling the embedded simulator.

    Construction:

    * States: ``track_pos_bins`` equal bins of trackPos over [-1, 1] times ``angle_bins``
      equal bins of the SCR angle (track heading minus car yaw) over ``+-max_angle_rad``
      (beyond it the end bins), plus one terminal off-track state (|trackPos| > 1).
    * Actions: the ``steer`` commands, each held for ``control_steps`` simulator steps
      (0.02 s each) while a proportional throttle/brake holds ``speed_kmh``.
    * Sampling: one :class:`kerb.sim.world.World` holds a car for every (state, action,
      sample): ``samples`` cars per pair, placed (seeded) at uniform points inside the
      state's bins, at a uniform distance along the track (away from the ends of an open
      straight), moving at ``speed_kmh`` with no yaw rate or side slip. All cars are stepped
      together; the bins they end in (the off-track state as soon as one leaves) give the
      empirical ``P[s, a, :]``, and the mean of their summed per-step rewards (up to and
      including the step that leaves the road) gives ``R[s, a]``.
    * Reward: ``"env"`` is the env's weighted terms (:mod:`kerb.envs.rewards`: speed along the
      axis, lateral speed, off-centre, off-track, alive; ``reward_weights`` overrides weights
      as in the env); ``steer_change`` needs the previous action, which is not in the state,
      so a non-zero weight for it is refused. ``"centre"`` is ``-|trackPos|`` per step and
      ``-off_track_penalty`` on leaving (with only costs, the penalty must outweigh the
      discounted cost of staying near the edge, or leaving early pays).
    * What the state leaves out: the yaw rate and side slip at a decision (cars start each
      sample without them) and the track curvature (samples are spread over the whole track).

    ``track`` is a track spec for :meth:`Track.load`, ``"straight"`` (:func:`straight_track`)
    or a :class:`Track`. Same seed, same MDP.
    """
    t0 = time.perf_counter()
    if track_pos_bins < 1 or angle_bins < 1:
        raise ValueError(f"bins must be >= 1, got {track_pos_bins}, {angle_bins}")
    if not 0.0 < max_angle_rad < math.pi / 2:
        raise ValueError(f"max_angle_rad must be in (0, pi/2), got {max_angle_rad}")
    if not 0.0 < speed_kmh <= 250.0:
        raise ValueError(f"speed_kmh must be in (0, 250], got {speed_kmh}")
    steer = tuple(float(x) for x in steer)
    if not steer or any(not -1.0 <= x <= 1.0 for x in steer):
        raise ValueError(f"steer must be non-empty commands in [-1, 1], got {steer}")
    if control_steps < 1 or samples < 1:
        raise ValueError(f"control_steps and samples must be >= 1, got {control_steps}, {samples}")
    if reward not in ("env", "centre"):
        raise ValueError(f"reward must be 'env' or 'centre', got {reward!r}")
    spec = RewardSpec.from_weights(reward_weights)
    weights = spec.vector
    if reward == "env" and weights[TERM_INDEX["steer_change"]] != 0.0:
        raise ValueError("the steer_change term needs the previous action, not in this state")
    if isinstance(track, str):
        track = straight_track() if track == "straight" else Track.load(track)
    margin = 0.0 if track.closure_gap < 1.0 else min(100.0, 0.2 * track.length)

    pos_edges = np.linspace(-1.0, 1.0, track_pos_bins + 1)
    ang_edges = np.linspace(-max_angle_rad, max_angle_rad, angle_bins + 1)
    n_live = track_pos_bins * angle_bins
    n_act = len(steer)
    rng = np.random.default_rng(seed)
    # Car c simulates (state, action, sample) = unravel(c, (n_live, n_act, samples)).
    state_c, action_c, _ = np.unravel_index(
        np.arange(n_live * n_act * samples), (n_live, n_act, samples)
    )
    i_c, j_c = np.divmod(state_c, angle_bins)
    n = state_c.shape[0]
    pos0 = rng.uniform(pos_edges[i_c], pos_edges[i_c + 1])
    ang0 = rng.uniform(ang_edges[j_c], ang_edges[j_c + 1])
    s0 = rng.uniform(margin, track.length - margin, n)
    world = World(track, n, seed=int(rng.integers(2**31)))
    half = track.width_at(s0) / 2.0
    world.place(np.arange(n), s0, pos0 * half, speed_kmh / 3.6, -ang0)
    steer_c = np.asarray(steer)[action_c]
    off = np.zeros(n, dtype=bool)
    total = np.zeros(n)
    for _ in range(control_steps):
        accel, brake = speed_holding_pedals(world.sensor("speedX"), speed_kmh)
        world.actions[:, car_model.A_STEER] = steer_c
        world.actions[:, car_model.A_ACCEL] = accel
        world.actions[:, car_model.A_BRAKE] = brake
        world.step()
        pos = world.sensor("trackPos")
        left = (np.abs(pos) > 1.0) & ~off
        live = ~off
        r = _step_reward(
            pos, world.sensor("angle"), world.sensor("speedX"), left, reward, weights,
            off_track_penalty,
        )  # fmt: skip
        total[live] += r[live]
        off |= left
    nxt = _lane_states(pos_edges, ang_edges, world.sensor("trackPos"), world.sensor("angle"))
    nxt[off] = n_live
    S = n_live + 1
    counts = np.bincount((state_c * n_act + action_c) * S + nxt, minlength=n_live * n_act * S)
    P = np.zeros((S, n_act, S))
    P[:n_live] = counts.reshape(n_live, n_act, S) / samples
    P[n_live, :, n_live] = 1.0
    R = np.zeros((S, n_act))
    R[:n_live] = np.bincount(state_c * n_act + action_c, weights=total).reshape(n_live, n_act)
    R[:n_live] /= samples
    terminal = np.zeros(S, dtype=bool)
    terminal[n_live] = True
    mdp = FiniteMDP(P, R, gamma, terminal)
    return LaneKeepingMDP(
        mdp=mdp,
        track_pos_edges=pos_edges,
        angle_edges=ang_edges,
        steer=steer,
        speed_kmh=float(speed_kmh),
        control_steps=control_steps,
        dt_s=control_steps * world.config.dt_s,
        track=track,
        samples=samples,
        build_seconds=time.perf_counter() - t0,
        reward=reward,
    )


def drive_policy(
    lk: LaneKeepingMDP,
    policy: np.ndarray,
    track_pos: np.ndarray,
    angle: np.ndarray,
    decisions: int,
    *,
    seed: int = 0,
) -> np.ndarray:
    """Drive cars that start at ``track_pos`` and ``angle`` [rad] with an MDP policy (S,) in
    the real world (yaw rate and slip carried over between decisions, curvature as it comes)
    for ``decisions`` decisions; returns |trackPos| (decisions * control_steps, N) per step."""
    pos0 = np.atleast_1d(np.asarray(track_pos, dtype=np.float64))
    ang0 = np.atleast_1d(np.asarray(angle, dtype=np.float64))
    n = pos0.shape[0]
    rng = np.random.default_rng(seed)
    track = lk.track
    margin = 0.0 if track.closure_gap < 1.0 else min(100.0, 0.2 * track.length)
    world = World(track, n, seed=seed)
    s0 = rng.uniform(margin, track.length - margin, n)
    world.place(np.arange(n), s0, pos0 * track.width_at(s0) / 2.0, lk.speed_kmh / 3.6, -ang0)
    out = np.zeros((decisions * lk.control_steps, n))
    k = 0
    for _ in range(decisions):
        steer = lk.steer_of(policy, world.sensor("trackPos"), world.sensor("angle"))
        for _ in range(lk.control_steps):
            accel, brake = speed_holding_pedals(world.sensor("speedX"), lk.speed_kmh)
            world.actions[:, car_model.A_STEER] = steer
            world.actions[:, car_model.A_ACCEL] = accel
            world.actions[:, car_model.A_BRAKE] = brake
            world.step()
            out[k] = np.abs(world.sensor("trackPos"))
            k += 1
    return out


# --- Q-learning on the real vector env ------------------------------------------------------


def _increasing(name: str, edges: tuple[float, ...]) -> None:
    arr = np.asarray(edges, dtype=np.float64)
    if arr.ndim != 1 or not np.all(np.isfinite(arr)) or np.any(np.diff(arr) <= 0.0):
        raise ValueError(f"{name} must be finite, strictly increasing bin edges, got {edges}")


@dataclass(frozen=True)
class QLearningConfig:
    """Tabular Q-learning on a binned (trackPos, angle, speed) state with tiled actions."""

    gamma: float = 0.99
    """Discount factor per env step (0.02 s)."""
    alpha: float = 0.1
    """TD step size (the paper's alpha)."""
    alpha_decay: float = 0.0
    """Step size ``alpha / n(s, a) ** alpha_decay`` at the n-th update of a pair; 0: constant."""
    epsilon_start: float = 1.0
    """Exploration rate at the first step."""
    epsilon_end: float = 0.05
    """Exploration rate after the decay."""
    epsilon_decay_steps: int = 20_000
    """Env steps (summed over sub-environments) of the linear epsilon decay."""
    q_init: float = 0.0
    """Initial value of every table entry."""
    track_pos_edges: tuple[float, ...] = (-0.6, -0.3, -0.1, 0.1, 0.3, 0.6)
    """Inner bin edges of trackPos (+ left of the axis, |1| the road edge)."""
    angle_edges_rad: tuple[float, ...] = (-0.2, -0.06, -0.02, 0.02, 0.06, 0.2)
    """Inner bin edges of the SCR angle, track heading minus car yaw [rad]."""
    speed_edges_kmh: tuple[float, ...] = (15.0, 35.0, 60.0)
    """Inner bin edges of speedX [km/h]."""
    steer_tiles: tuple[float, ...] = (-0.3, -0.1, 0.0, 0.1, 0.3)
    """Steering values of the action tiles (+1 full left)."""
    pedal_tiles: tuple[float, ...] = (-0.5, 0.0, 0.5)
    """Pedal values of the action tiles (> 0 throttle, < 0 brake)."""
    obs_keys: str | tuple[str, ...] = "default"
    """Observation preset or sensor names of the env (must include angle, trackPos, speedX)."""
    seed: int = 0
    """Seed of the exploration generator (``kerb train --seed`` sets it)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        _check_alpha(self.alpha, self.alpha_decay)
        EpsilonSchedule(self.epsilon_start, self.epsilon_end, self.epsilon_decay_steps)
        for name in ("track_pos_edges", "angle_edges_rad", "speed_edges_kmh"):
            _increasing(name, getattr(self, name))
        ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)

    @property
    def tiling(self) -> ActionTiling:
        """The action tiles (steer x pedal) the agent's indices refer to."""
        return ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)

    @property
    def epsilon(self) -> EpsilonSchedule:
        """The exploration schedule over env steps."""
        return EpsilonSchedule(self.epsilon_start, self.epsilon_end, self.epsilon_decay_steps)


@dataclass(frozen=True)
class ObservationBins:
    """Where the binned features sit in an observation and their inner edges, in observation
    units (float32, as the env scales them); state = row-major index over the features."""

    columns: tuple[int, ...]
    """Observation column of each feature (trackPos, angle, speedX)."""
    edges: tuple[np.ndarray, ...]
    """Inner bin edges (float32) of each feature, scaled like the observation."""
    sizes: tuple[int, ...] = field(init=False)
    """Number of bins of each feature."""

    FEATURES: ClassVar[tuple[str, ...]] = ("trackPos", "angle", "speedX")

    def __post_init__(self) -> None:
        object.__setattr__(self, "sizes", tuple(int(e.shape[0]) + 1 for e in self.edges))

    @classmethod
    def from_config(cls, config: QLearningConfig) -> ObservationBins:
        spec = ObservationSpec.from_keys(config.obs_keys)
        offsets = np.concatenate([[0], np.cumsum([SIZES[k] for k in spec.keys])])
        raw = {
            "trackPos": config.track_pos_edges,
            "angle": config.angle_edges_rad,
            "speedX": config.speed_edges_kmh,
        }
        cols, edges = [], []
        for name in cls.FEATURES:
            if name not in spec.keys:
                raise ValueError(
                    f"tabular Q-learning bins {name!r}, which observation keys "
                    f"{spec.keys} do not include"
                )
            col = int(offsets[spec.keys.index(name)])
            cols.append(col)
            edges.append(
                (np.asarray(raw[name], dtype=np.float64) * spec.scale[col]).astype(np.float32)
            )
        return cls(tuple(cols), tuple(edges))

    @property
    def num_states(self) -> int:
        return int(np.prod(self.sizes))

    def states(self, obs: np.ndarray) -> np.ndarray:
        """States (B,) int64 of observations (B, D)."""
        x = np.asarray(obs, dtype=np.float32)
        idx = np.zeros(x.shape[0], dtype=np.int64)
        for col, e, size in zip(self.columns, self.edges, self.sizes, strict=True):
            idx = idx * size + np.searchsorted(e, x[:, col], side="right")
        return idx


class TabularQPolicy(torch.nn.Module):
    """Observations (B, D) float32 -> Q-values (B, A) by the agent's binning and table.

    Bins are counted with comparisons (``x >= edge``) and the table is gathered by index: a
    fixed graph of elementwise ops and one gather, which ``torch.export`` captures with a
    dynamic batch size (and which needs no operator ONNX lacks).
    """

    def __init__(self, q: np.ndarray, bins: ObservationBins) -> None:
        super().__init__()
        self.register_buffer("q", torch.as_tensor(q, dtype=torch.float32).clone())
        self.columns = list(bins.columns)
        self.sizes = list(bins.sizes)
        for k, e in enumerate(bins.edges):
            self.register_buffer(f"edges{k}", torch.as_tensor(e).clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.to(torch.float32)
        idx = torch.zeros(x.shape[0], dtype=torch.int64, device=x.device)
        for k, (col, size) in enumerate(zip(self.columns, self.sizes, strict=True)):
            edges = getattr(self, f"edges{k}")
            b = (x[:, col : col + 1] >= edges).sum(dim=1)
            idx = idx * size + b
        return self.q[idx]


def _rng_state_tensor(rng: np.random.Generator) -> torch.Tensor:
    st = rng.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise ValueError(f"only PCG64 generators are checkpointed, got {st['bit_generator']}")
    words = []
    for v in (st["state"]["state"], st["state"]["inc"]):
        words += [v >> 64, v & (2**64 - 1)]
    words += [st["has_uint32"], st["uinteger"]]
    return torch.from_numpy(np.array(words, dtype=np.uint64).view(np.int64))


def _rng_from_tensor(t: torch.Tensor) -> np.random.Generator:
    w = [int(x) for x in t.numpy().astype(np.int64).view(np.uint64)]
    rng = np.random.default_rng()
    rng.bit_generator.state = {
        "bit_generator": "PCG64",
        "state": {"state": (w[0] << 64) | w[1], "inc": (w[2] << 64) | w[3]},
        "has_uint32": w[4],
        "uinteger": w[5],
    }
    return rng


class QLearningAgent:
    """The paper's tabular Q-learning on the real vector env (no replay, no network).

    The observation is binned on trackPos, angle and speedX (:class:`ObservationBins`); actions
    are tile indices of :attr:`tiling` (steer x pedal), chosen epsilon-greedily (greedy ties
    broken at random). Every :meth:`observe` applies the TD update of each sub-environment's
    transition in order; :meth:`update` only reports what those updates did.
    """

    algo: ClassVar[str] = "qlearning"
    discrete: ClassVar[bool] = True

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: QLearningConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        self.config = config or QLearningConfig()
        self.num_envs = int(num_envs)
        self.tiling = self.config.tiling
        self.bins = ObservationBins.from_config(self.config)
        spec_size = ObservationSpec.from_keys(self.config.obs_keys).size
        if tuple(obs_space.shape or ()) != (spec_size,):
            raise ValueError(
                f"observation space {obs_space} does not match obs_keys "
                f"{self.config.obs_keys!r} ({spec_size} values; set obs_keys=... to the env's)"
            )
        if isinstance(action_space, gym.spaces.Discrete) and action_space.n != self.tiling.n:
            raise ValueError(
                f"the env has {action_space.n} discrete actions, the tiling {self.tiling.n}"
            )
        if isinstance(action_space, gym.spaces.Box) and action_space.shape != (3,):
            raise ValueError(
                f"tabular Q-learning tiles (steer, accel, brake); got actions {action_space}"
            )
        self.num_actions = self.tiling.n
        self.num_states = self.bins.num_states
        self.epsilon = self.config.epsilon
        self.q = np.full((self.num_states, self.num_actions), self.config.q_init)
        self.visits = np.zeros((self.num_states, self.num_actions), dtype=np.int64)
        self.steps = 0
        self.rng = np.random.default_rng(self.config.seed)
        self._td_sum = 0.0
        self._td_count = 0

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Tile indices (B,) int64: greedy on the table, epsilon-greedy when ``explore``."""
        states = self.bins.states(obs)
        q = self.q[states]
        if not explore:
            return np.argmax(q, axis=1).astype(np.int64)
        best = q == q.max(axis=1, keepdims=True)
        greedy = np.argmax(self.rng.random(q.shape) * best, axis=1)
        random = self.rng.integers(self.num_actions, size=states.shape[0])
        explore_mask = self.rng.random(states.shape[0]) < self.epsilon(self.steps)
        return np.where(explore_mask, random, greedy).astype(np.int64)

    def start_episodes(self, starts: np.ndarray) -> None:
        """Nothing to reset: the policy keeps no state between steps."""

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """The TD update of every sub-environment's transition, in order (truncation still
        bootstraps from ``next_obs``; termination does not)."""
        s = self.bins.states(obs)
        s2 = self.bins.states(next_obs)
        a = np.asarray(actions, dtype=np.int64).reshape(-1)
        r = np.asarray(rewards, dtype=np.float64).reshape(-1)
        term = np.asarray(terminated, dtype=bool).reshape(-1)
        if not (a.shape == r.shape == term.shape == s.shape):
            raise ValueError(
                f"observe needs one action, reward and flag per observation ({s.shape[0]}), "
                f"got {a.shape}, {r.shape}, {term.shape}"
            )
        if np.any((a < 0) | (a >= self.num_actions)):
            raise ValueError(f"actions must be tile indices in 0..{self.num_actions - 1}")
        cfg = self.config
        q, visits = self.q, self.visits
        for b in range(s.shape[0]):
            sb, ab = s[b], a[b]
            visits[sb, ab] += 1
            step = (
                cfg.alpha
                if cfg.alpha_decay == 0.0
                else cfg.alpha / visits[sb, ab] ** cfg.alpha_decay
            )
            target = r[b] if term[b] else r[b] + cfg.gamma * q[s2[b]].max()
            td = target - q[sb, ab]
            q[sb, ab] += step * td
            self._td_sum += abs(td)
        self._td_count += s.shape[0]
        self.steps += s.shape[0]

    def update(self) -> dict[str, float]:
        """Metrics of the TD updates since the last call (empty when there were none)."""
        if self._td_count == 0:
            return {}
        out = {
            "losses/td_abs": self._td_sum / self._td_count,
            "charts/epsilon": float(self.epsilon(self.steps)),
            "charts/states_visited": float(np.mean(self.visits.sum(axis=1) > 0)),
        }
        self._td_sum = 0.0
        self._td_count = 0
        return out

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The table, visit counts, step counter and the random generator's state."""
        return {
            "q": torch.from_numpy(self.q.copy()),
            "visits": torch.from_numpy(self.visits.copy()),
            "steps": torch.tensor(self.steps, dtype=torch.int64),
            "rng": _rng_state_tensor(self.rng),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError."""
        shapes = {
            "q": (self.num_states, self.num_actions),
            "visits": (self.num_states, self.num_actions),
            "steps": (),
            "rng": (6,),
        }
        for key, shape in shapes.items():
            if key not in state:
                raise ValueError(f"Q-learning state is missing {key!r}")
            if tuple(state[key].shape) != shape:
                raise ValueError(
                    f"Q-learning state {key!r} has shape {tuple(state[key].shape)}, "
                    f"expected {shape}"
                )
        self.q = state["q"].detach().cpu().numpy().astype(np.float64).copy()
        self.visits = state["visits"].detach().cpu().numpy().astype(np.int64).copy()
        self.steps = int(state["steps"])
        self.rng = _rng_from_tensor(state["rng"].detach().cpu())

    def buffer_state(self) -> dict[str, np.ndarray]:
        """Q-learning keeps no replay memory: always empty."""
        return {}

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Accept the empty buffer state; anything else is a ValueError."""
        if state:
            raise ValueError(f"Q-learning has no replay memory, got keys {sorted(state)}")

    def policy(self) -> torch.nn.Module:
        """A snapshot of the greedy policy: observations -> Q-values (:class:`TabularQPolicy`)."""
        return TabularQPolicy(self.q, self.bins)
