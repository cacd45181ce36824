"""The paper's tabular Q-learning as a learning agent on the real vector env (``qlearning``).

:class:`QLearningAgent` applies the temporal-difference update of :mod:`kerb.agents.mdp`'s
:func:`~kerb.agents.mdp.q_learning` to a binned observation of the vector env (trackPos,
angle, speedX; :class:`ObservationBins`) with tiled actions, behind the
:class:`kerb.agents.base.Agent` protocol; :class:`QLearningConfig` is its configuration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb.agents.common import check_device, resolve_device
from kerb.agents.mdp import EpsilonSchedule, check_alpha
from kerb.envs.actions import ActionTiling
from kerb.envs.observations import ObservationSpec
from kerb.sim.scr_fields import SIZES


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
    device: str = "auto"
    """Checked as every agent's is (``auto``, ``cpu``, ``cuda``, ``cuda:N``), but the table
    is a numpy array on the host whatever it says."""

    def __post_init__(self) -> None:
        check_device(self.device)
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        check_alpha(self.alpha, self.alpha_decay)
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
        resolve_device(self.config.device)  # the errors of every agent; the table stays on the host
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
