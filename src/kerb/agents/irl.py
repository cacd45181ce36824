"""Apprenticeship learning via inverse reinforcement learning: Abbeel & Ng (2004), projection.

The reward is taken to be linear in features of the state, ``R(s) = w . phi(s)`` with
``||w||_2 <= 1``, so a policy's value is ``w . mu(pi)`` where ``mu(pi) = E[sum_t gamma^t
phi(s_t)]`` are its feature expectations. A policy whose ``mu`` is within ``eps`` of the
expert's does, for every such reward, within ``eps`` as well as the expert. The projection
method finds one (as a mixture of the policies it tries):

1. pick a policy pi_0, ``mu_bar_0 = mu(pi_0)``, ``w_1 = mu_E - mu_bar_0``, ``t_1 = ||w_1||``;
2. stop when ``t_i < eps``;
3. solve the RL problem for the reward ``w_i`` -> pi_i, and ``mu_i = mu(pi_i)``;
4. ``mu_bar_i`` = the point of the segment from ``mu_bar_{i-1}`` to ``mu_i`` nearest to
   ``mu_E`` (:func:`projection_step`), ``w_{i+1} = mu_E - mu_bar_i``, ``t_{i+1} = ||w_{i+1}||``;
   back to 2.

``mu_bar_i`` stays a convex combination of the mu_j, so mixing the policies with the tracked
weights (pick pi_j with probability lambda_j at the start of an episode) attains it.

This module holds the method as pure functions over arrays and callables
(:class:`ProjectionIRL`), the driving features of the paper's task
(:func:`driving_features`), and exact feature expectations on a :class:`FiniteMDP`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kerb.agents.common import check_device
from kerb.agents.mdp import FiniteMDP
from kerb.sim.scr_fields import COL, N_SENSORS

DRIVING_FEATURES: tuple[str, ...] = ("off_centre", "heading_error", "over_speed", "off_track")
"""Names of the :func:`driving_features` columns, in order."""


def feature_expectations(
    features: np.ndarray, episode_starts: np.ndarray, gamma: float
) -> np.ndarray:
    """Empirical feature expectations (k,): the mean over episodes of
    ``sum_t gamma^t phi(s_t)``, t counted from 0 at each episode's first step.

    ``features`` (T, k) are phi of each step's state; ``episode_starts`` (T,) bool marks the
    first step of each episode (step 0 must be one). An episode cut short contributes only
    the steps it has.
    """
    phi = np.asarray(features, dtype=np.float64)
    starts = np.asarray(episode_starts, dtype=bool)
    if phi.ndim != 2 or starts.shape != (phi.shape[0],):
        raise ValueError(
            f"need features (T, k) and episode_starts (T,), got {phi.shape} and {starts.shape}"
        )
    if phi.shape[0] == 0 or not starts[0]:
        raise ValueError("need at least one step, and episode_starts[0] must be True")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("features must be finite")
    first = np.flatnonzero(starts)
    episode = np.cumsum(starts) - 1
    t = np.arange(phi.shape[0]) - first[episode]
    discounted = phi * (float(gamma) ** t)[:, None]
    return discounted.sum(axis=0) / float(first.size)


def _projection(
    mu_expert: np.ndarray, mu_bar_prev: np.ndarray, mu_new: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(mu_bar, w, t, a): the projection update and its step ``a`` in [0, 1] along
    ``mu_new - mu_bar_prev``."""
    d = mu_new - mu_bar_prev
    dd = float(d @ d)
    a = 0.0 if dd == 0.0 else float(np.clip(d @ (mu_expert - mu_bar_prev) / dd, 0.0, 1.0))
    mu_bar = mu_bar_prev + a * d
    w = mu_expert - mu_bar
    return mu_bar, w, float(np.linalg.norm(w)), a


def projection_step(
    mu_expert: np.ndarray, mu_bar_prev: np.ndarray, mu_new: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """One projection update of Abbeel & Ng (2004), vectors (k,):

    ``mu_bar = mu_bar_prev + a (mu_new - mu_bar_prev)`` with
    ``a = (mu_new - mu_bar_prev) . (mu_expert - mu_bar_prev) / ||mu_new - mu_bar_prev||^2``
    (the orthogonal projection of ``mu_expert`` onto the line through both), ``w = mu_expert
    - mu_bar`` and the margin ``t = ||w||``. ``a`` is clipped to [0, 1] so that ``mu_bar``
    stays on the segment (a convex mixture; with an exact RL solver ``a`` lies there anyway)
    and ``t`` never grows; ``mu_new == mu_bar_prev`` leaves ``mu_bar`` unchanged.
    """
    e, b, m = (np.asarray(x, dtype=np.float64) for x in (mu_expert, mu_bar_prev, mu_new))
    if not (e.ndim == 1 and e.shape == b.shape == m.shape):
        raise ValueError(
            f"feature expectations must be vectors of one length, got {e.shape}, {b.shape}, "
            f"{m.shape}"
        )
    mu_bar, w, t, _ = _projection(e, b, m)
    return mu_bar, w, t


def driving_features(scr_sensors: np.ndarray, speed_limit_kmh: float) -> np.ndarray:
    """Features (T, 4) of raw SCR sensor rows (T, 79), each 0 when driving as wanted:

    ``off_centre`` = |trackPos| (0 on the lane centre, 1 at the road edge);
    ``heading_error`` = |angle| / pi (in [0, 1]);
    ``over_speed`` = max(0, speedX - limit) / limit (speedX and the limit in km/h);
    ``off_track`` = 1 when |trackPos| > 1, else 0.
    """
    rows = np.asarray(scr_sensors, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != N_SENSORS:
        raise ValueError(f"scr_sensors must have shape (T, {N_SENSORS}), got {rows.shape}")
    if not (math.isfinite(speed_limit_kmh) and speed_limit_kmh > 0):
        raise ValueError(f"speed_limit_kmh must be > 0, got {speed_limit_kmh}")
    pos = np.abs(rows[:, COL["trackPos"]])
    angle = np.abs(rows[:, COL["angle"]]) / math.pi
    over = np.maximum(rows[:, COL["speedX"]] - speed_limit_kmh, 0.0) / speed_limit_kmh
    off = (pos > 1.0).astype(np.float64)
    return np.stack([pos, angle, over, off], axis=1)


# --- the iteration ----------------------------------------------------------------------------

STALL_RTOL = 1e-9
"""A new policy that shrinks the margin by less than this fraction stops the iteration."""


@dataclass
class IRLResult:
    """What :meth:`ProjectionIRL.run` found. Policy 0 is the initial one."""

    policies: list[Any]
    """The policies, in the order they were found."""
    mus: np.ndarray
    """Their feature expectations (n, k)."""
    weights: np.ndarray
    """The unit reward weights (n - 1, k) policy i + 1 was solved for (``w_{i+1} / t_{i+1}``)."""
    margins: np.ndarray
    """``t`` (n,): ``||mu_E - mu_bar||`` after policy 0, 1, ... joined the mixture."""
    mixture: np.ndarray
    """Convex weights (n,) of the policies whose mixture has ``mu_bar``."""
    mu_bar: np.ndarray
    """Feature expectations (k,) of the mixture."""
    converged: bool
    """True when the last margin is below the tolerance."""
    iterations: int = 0
    """RL problems solved (n - 1)."""
    distances: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """``||mu_E - mu_i||`` (n,) of each single policy."""
    stalled: bool = False
    """True when the last policy neither reduced the margin nor came nearer the expert than
    every earlier policy: the next weights, and the policy nearest the expert (where a
    warm-started solver begins), would be the same, so (for a deterministic solver) every
    later RL problem would be too, and the iteration stopped."""

    @property
    def best(self) -> int:
        """Index of the single policy whose feature expectations are nearest the expert's."""
        return int(np.argmin(self.distances))


class ProjectionIRL:
    """The projection method over an RL solver and a policy evaluator.

    ``solve(w)`` returns a policy (near-)optimal for the reward ``w . phi`` (w a unit vector
    (k,)); ``evaluate(policy)`` returns its feature expectations (k,), exactly or estimated.
    """

    def __init__(
        self,
        solve: Callable[[np.ndarray], Any],
        evaluate: Callable[[Any], np.ndarray],
        mu_expert: np.ndarray,
        *,
        tolerance: float = 1e-3,
        max_iters: int = 50,
        seed: int = 0,
    ) -> None:
        mu_e = np.asarray(mu_expert, dtype=np.float64)
        if mu_e.ndim != 1 or mu_e.size < 1 or not np.all(np.isfinite(mu_e)):
            raise ValueError(f"mu_expert must be a finite vector (k,), got shape {mu_e.shape}")
        if not tolerance > 0:
            raise ValueError(f"tolerance must be > 0, got {tolerance}")
        if max_iters < 1:
            raise ValueError(f"max_iters must be >= 1, got {max_iters}")
        self.solve = solve
        self.evaluate = evaluate
        self.mu_expert = mu_e
        self.tolerance = float(tolerance)
        self.max_iters = int(max_iters)
        self.seed = int(seed)

    def _mu(self, policy: Any) -> np.ndarray:
        mu = np.asarray(self.evaluate(policy), dtype=np.float64)
        if mu.shape != self.mu_expert.shape or not np.all(np.isfinite(mu)):
            raise ValueError(
                f"evaluate returned {mu.shape} feature expectations, expected a finite "
                f"{self.mu_expert.shape}"
            )
        return mu

    def run(self, initial_policy: Any = None) -> IRLResult:
        """Alternate solving and projecting until ``t < tolerance`` or ``max_iters`` RL
        problems. Without ``initial_policy``, policy 0 is ``solve`` of a seeded random unit
        weight vector."""
        k = self.mu_expert.size
        if initial_policy is None:
            w0 = np.random.default_rng(self.seed).standard_normal(k)
            initial_policy = self.solve(w0 / np.linalg.norm(w0))
        policies = [initial_policy]
        mus = [self._mu(initial_policy)]
        mu_bar = mus[0].copy()
        mixture = np.ones(1)
        w = self.mu_expert - mu_bar
        t = float(np.linalg.norm(w))
        margins = [t]
        distances = [float(np.linalg.norm(mus[0] - self.mu_expert))]
        weights: list[np.ndarray] = []
        stalled = False
        while t >= self.tolerance and len(weights) < self.max_iters:
            unit = w / t
            policy = self.solve(unit)
            mu = self._mu(policy)
            previous = t
            mu_bar, w, t, a = _projection(self.mu_expert, mu_bar, mu)
            mixture = np.append((1.0 - a) * mixture, a)
            policies.append(policy)
            mus.append(mu)
            weights.append(unit)
            margins.append(t)
            nearest = min(distances)
            distances.append(float(np.linalg.norm(mu - self.mu_expert)))
            # No progress of the mixture, and no single policy nearer the expert either (a
            # solver that starts from the nearest policy would start where it did): stop.
            if t >= previous * (1.0 - STALL_RTOL) and distances[-1] >= nearest:
                stalled = True
                break
        mus_a = np.stack(mus)
        return IRLResult(
            policies=policies,
            mus=mus_a,
            weights=np.stack(weights) if weights else np.zeros((0, k)),
            margins=np.asarray(margins),
            mixture=mixture,
            mu_bar=mu_bar,
            converged=t < self.tolerance,
            iterations=len(weights),
            distances=np.linalg.norm(mus_a - self.mu_expert, axis=1),
            stalled=stalled,
        )


# --- finite MDPs --------------------------------------------------------------------------------


def discounted_visitation(mdp: FiniteMDP, policy: np.ndarray) -> np.ndarray:
    """Expected discounted visits (S,) ``sum_t gamma^t P(s_t = s)`` of a deterministic policy
    from ``mdp.initial``; terminal states end the episode and count no visit."""
    pi = np.asarray(policy)
    if pi.shape != (mdp.num_states,) or not np.issubdtype(pi.dtype, np.integer):
        raise ValueError(f"policy must be integer actions of shape ({mdp.num_states},)")
    if np.any((pi < 0) | (pi >= mdp.num_actions)):
        raise ValueError(f"policy actions must lie in 0..{mdp.num_actions - 1}")
    live = ~mdp.terminal
    P_pi = mdp.P[np.arange(mdp.num_states), pi][np.ix_(live, live)]
    d = np.zeros(mdp.num_states)
    n = int(live.sum())
    d[live] = np.linalg.solve(np.eye(n) - mdp.gamma * P_pi.T, mdp.initial[live])
    return d


def tabular_feature_expectations(
    mdp: FiniteMDP, policy: np.ndarray, state_features: np.ndarray
) -> np.ndarray:
    """Exact feature expectations (k,) of a deterministic policy: the discounted visitation
    (:func:`discounted_visitation`) times the state features (S, k)."""
    phi = np.asarray(state_features, dtype=np.float64)
    if phi.ndim != 2 or phi.shape[0] != mdp.num_states:
        raise ValueError(f"state_features must be (S, k) = ({mdp.num_states}, k), got {phi.shape}")
    return discounted_visitation(mdp, policy) @ phi


def linear_reward_mdp(mdp: FiniteMDP, state_features: np.ndarray, w: np.ndarray) -> FiniteMDP:
    """``mdp`` with its reward replaced by ``R(s, a) = w . phi(s)`` (state features (S, k),
    weights (k,)), the same for every action."""
    phi = np.asarray(state_features, dtype=np.float64)
    weights = np.asarray(w, dtype=np.float64)
    if phi.ndim != 2 or phi.shape[0] != mdp.num_states or weights.shape != (phi.shape[1],):
        raise ValueError(
            f"need state_features (S, k) with S = {mdp.num_states} and w (k,), got {phi.shape} "
            f"and {weights.shape}"
        )
    R = np.repeat((phi @ weights)[:, None], mdp.num_actions, axis=1)
    return FiniteMDP(mdp.P, R, mdp.gamma, terminal=mdp.terminal, initial=mdp.initial)


# --- the IRL run's options ----------------------------------------------------------------

WARM_STARTS = ("none", "nearest", "clone")


@dataclass(frozen=True)
class IRLConfig:
    """Options of ``kerb train --algo irl key=value`` (the solver is DDAC with its defaults;
    :mod:`kerb.train.irl_driver` runs it)."""

    seed: int = 0
    """Seed of the initial random weights (the DDAC runs use the run's seed)."""
    device: str = "auto"
    """The ``device`` of every DDAC run and of the DAgger clone: ``auto`` (CUDA when
    available, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``."""
    expert: str = "pcontroller"
    """The demonstrator whose feature expectations the learnt reward must reproduce."""
    iterations: int = 6
    """Most RL problems solved (after the initial one)."""
    iteration_steps: int = 200_000
    """DDAC training budget per RL problem [env steps]."""
    tolerance: float = 1.0
    """Stop when the margin ||mu_E - mu_bar|| is below this (discounted feature sums)."""
    gamma: float = 0.999
    """Discount of the feature expectations (per 20 ms step: a 20 s horizon; at 0.99 the
    first 2 s after the start, where every policy looks alike, dominate them)."""
    rollout_steps: int = 3000
    """Steps of each feature rollout (60 s; fewer if the car leaves the road)."""
    tracks: tuple[str, ...] = ("training",)
    """Tracks of the feature rollouts (from the start line)."""
    warm_start: str = "clone"
    """Where each RL problem's actor (and target actor) starts; the critics learn the new
    reward from scratch. ``none``: a fresh DDAC; a reward whose progress weight is small can
    then leave it standing still where driving pays more. ``nearest``: the policy nearest the
    demonstrator so far. ``clone``: a clone of the demonstrator (DAgger, ``clone_rounds`` x
    ``clone_round_steps`` labels, trained once into ``DIR/clone``), so that every problem
    starts from the demonstrator's value under its reward and can only be driven up from
    there, as the projection method's guarantee asks of the solver (measured: the only
    setting whose policies were worth more than the demonstrator under their rewards, and the
    smallest margins; README "Apprenticeship learning and IRL")."""
    actor_warmup: int = 10_000
    """With a warm start: DDAC critic steps before its first actor step (DDAC's
    ``actor_warmup``), so that the actor does not follow an untrained critic away from where
    it started."""
    clone_rounds: int = 8
    """DAgger rounds of the ``clone`` warm start."""
    clone_round_steps: int = 20_000
    """Env transitions per DAgger round of the ``clone`` warm start."""

    def __post_init__(self) -> None:
        check_device(self.device)
        if self.expert != "pcontroller":
            raise ValueError(f"unknown expert {self.expert!r}; choose pcontroller")
        if self.iterations < 1 or self.iteration_steps < 1 or self.rollout_steps < 1:
            raise ValueError("iterations, iteration_steps and rollout_steps must be >= 1")
        if not self.tolerance > 0 or not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"need tolerance > 0 and gamma in (0, 1], got {self.tolerance}, "
                             f"{self.gamma}")  # fmt: skip
        if not self.tracks:
            raise ValueError("tracks needs at least one track")
        # Run directories written before warm_start had choices saved it as a bool.
        legacy = {"true": "nearest", "false": "none"}.get(str(self.warm_start).lower())
        if legacy is not None:
            object.__setattr__(self, "warm_start", legacy)
        if self.warm_start not in WARM_STARTS:
            raise ValueError(
                f"warm_start must be one of {', '.join(WARM_STARTS)}, got {self.warm_start!r}"
            )
        if self.actor_warmup < 0 or self.clone_rounds < 2 or self.clone_round_steps < 1:
            raise ValueError("need actor_warmup >= 0, clone_rounds >= 2, clone_round_steps >= 1")
