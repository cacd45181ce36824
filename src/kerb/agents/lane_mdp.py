"""A finite lane-keeping MDP whose transitions are sampled from the embedded simulator.

:func:`lane_keeping_mdp` bins (trackPos, angle) into states, holds one steering command per
action for a few simulator steps, and estimates ``P`` and ``R`` from a batch of simulated cars,
so the exact solvers of :mod:`kerb.agents.mdp` can be run on it; :func:`drive_policy` drives
the solved policy on the real car to check it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from kerb.agents.mdp import FiniteMDP
from kerb.envs.rewards import TERM_INDEX, V_REF_MPS, RewardSpec
from kerb.sim import car as car_model
from kerb.sim.track import Segment, Track
from kerb.sim.world import World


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
