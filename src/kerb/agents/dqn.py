"""DQN over tile-coded actions (the paper's discrete planning head), and its online
no-replay variant (the paper's "Q-learning without replay memory").

One update round = ``gradient_steps`` Adam steps on the TD loss of :func:`losses.dqn_loss`,
due every ``train_every`` env transitions (summed over the B sub-environments) once
``learning_starts`` transitions are collected. With ``replay=True`` each step samples a batch
from a uniform replay memory; with ``replay=False`` there is no memory: each step uses the
latest ``max(train_every, B)`` consecutive transitions. Exploration is epsilon-greedy with a
linear schedule over env transitions. The target network is updated hard (a copy every
``target_update_every`` gradient steps) or by Polyak averaging (``tau`` every
``target_update_every`` steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb import rng
from kerb.agents import common
from kerb.agents.losses import dqn_loss
from kerb.buffers.replay import ReplayBuffer
from kerb.envs.actions import ActionTiling
from kerb.nets.compose import FEEDFORWARD_NETS, NetSpec, build_encoder
from kerb.nets.mlp import ACTIVATIONS, QHead, QNetwork, mlp_q_network

_TILING = ActionTiling()


@dataclass(frozen=True)
class DQNConfig:
    """Hyper-parameters of :class:`DQNAgent` (``kerb train --algo dqn key=value``)."""

    seed: int = 0
    """Seed of every random draw: weights, epsilon-greedy, replay sampling."""
    net: str = "mlp"
    """Feed-forward network (``kerb.nets.compose``): ``mlp``, ``fusion`` (sensor groups) or
    ``cnn`` (images); recurrent nets train with ``--algo drqn``/``darqn``."""
    obs_keys: str = "auto"
    """SCR sensors of the observation vector for ``fusion`` (``auto``: the preset of its size)."""
    hidden: tuple[int, ...] = (128, 128)
    """Widths of the MLP encoder's hidden layers."""
    activation: str = "relu"
    """Hidden activation (see ``kerb.nets.ACTIVATIONS``)."""
    lr: float = 3e-4
    """Adam learning rate (1e-3 learnt lane keeping, then collapsed to crawling within 10 min)."""
    gamma: float = 0.99
    """Discount per env step (50 Hz: a horizon of about 2 s)."""
    batch_size: int = 256
    """Transitions per gradient step (replay only; online steps use the latest transitions)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions."""
    replay: bool = True
    """False: the paper's online Q-learning, no replay memory."""
    learning_starts: int = 5_000
    """Env transitions collected before the first update."""
    train_every: int = 4
    """Env transitions (over all sub-environments) per update round."""
    gradient_steps: int = 1
    """Gradient steps per update round."""
    target_update: str = "polyak"
    """``"hard"``: copy the online net; ``"polyak"``: average it in with weight ``tau``."""
    target_update_every: int = 1
    """Gradient steps between target updates."""
    tau: float = 0.005
    """Polyak weight of the online net in each target update."""
    double: bool = True
    """Double DQN: the online net picks the next action, the target net values it."""
    huber: bool = True
    """Huber (smooth L1) TD loss instead of the squared error."""
    epsilon_start: float = 1.0
    """Exploration probability at the first step."""
    epsilon_end: float = 0.05
    """Exploration probability after the decay."""
    epsilon_decay_steps: int = 100_000
    """Env transitions over which epsilon decays linearly."""
    steer_tiles: tuple[float, ...] = _TILING.steer
    """Steering values of the action tiles (-1..1, +1 full left)."""
    pedal_tiles: tuple[float, ...] = _TILING.pedal
    """Pedal values of the action tiles: p > 0 throttle p, p < 0 brake -p."""
    grad_clip: float | None = 10.0
    """Max global gradient norm (None: no clipping)."""

    def __post_init__(self) -> None:
        _check_positive(self, "lr", "batch_size", "buffer_size", "train_every", "gradient_steps")
        _check_positive(self, "target_update_every")
        if self.target_update not in ("hard", "polyak"):
            raise ValueError(
                f"target_update must be 'hard' or 'polyak', got {self.target_update!r}"
            )
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError(
                f"need gamma in [0, 1] and tau in (0, 1], got {self.gamma}, {self.tau}"
            )
        if not (0.0 <= self.epsilon_end <= 1.0 and 0.0 <= self.epsilon_start <= 1.0):
            raise ValueError("epsilon_start and epsilon_end must lie in [0, 1]")
        if self.learning_starts < 0 or self.epsilon_decay_steps < 0:
            raise ValueError("learning_starts and epsilon_decay_steps must be >= 0")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden needs at least one positive width, got {self.hidden}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"grad_clip must be > 0 or None, got {self.grad_clip}")
        ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)  # raises on bad tiles
        if self.net_spec.recurrent:
            raise ValueError(
                f"net={self.net} is recurrent: train it with --algo drqn (or darqn); dqn takes "
                f"{', '.join(FEEDFORWARD_NETS)}"
            )

    @property
    def net_spec(self) -> NetSpec:
        return NetSpec(
            name=self.net, hidden=self.hidden, activation=self.activation, obs_keys=self.obs_keys
        )

    @property
    def tiling(self) -> ActionTiling:
        """The action tiling the training loop wraps the env with (TiledVectorActions)."""
        return ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)


def _check_positive(cfg: object, *names: str) -> None:
    for name in names:
        value = getattr(cfg, name)
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value}")


class DQNAgent:
    """Epsilon-greedy DQN on B sub-environments (see the module docstring).

    Args:
        obs_space: one sub-environment's observation space (Box).
        action_space: one sub-environment's action space: Discrete(n) of the tiled env, or the
            env's Box, in which case the config's tiling gives n.
        config: the hyper-parameters.
        num_envs: B, the number of sub-environments acting together.
    """

    algo: ClassVar[str] = "dqn"
    discrete: ClassVar[bool] = True

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DQNConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        self.config = cfg = config or DQNConfig()
        if not isinstance(obs_space, gym.spaces.Box):
            raise ValueError(f"DQN needs a Box observation space, got {obs_space}")
        if isinstance(action_space, gym.spaces.Discrete):
            self.num_actions = int(action_space.n)
        elif isinstance(action_space, gym.spaces.Box):
            self.num_actions = cfg.tiling.n
        else:
            raise ValueError(f"DQN needs a Discrete (tiled) action space, got {action_space}")
        self.num_envs = int(num_envs)
        self.obs_shape = tuple(obs_space.shape)
        self.rng, _ = rng.make_generators(cfg.seed)
        with common.seeded_init(cfg.seed):
            if cfg.net == "mlp":
                self.q_net: QNetwork = mlp_q_network(
                    self.obs_shape, self.num_actions, cfg.hidden, cfg.activation
                )
            else:
                encoder = build_encoder(cfg.net_spec, self.obs_shape)
                self.q_net = QNetwork(encoder, QHead(encoder.out_dim, self.num_actions))
        self.target_net = common.frozen_copy(self.q_net)
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=cfg.lr, fused=True)
        capacity = cfg.buffer_size if cfg.replay else max(cfg.train_every, self.num_envs)
        self.buffer = ReplayBuffer(
            capacity,
            self.obs_shape,
            obs_space.dtype,
            (),
            np.int64,
            seed=rng.derive_seed(cfg.seed, 1),
        )
        self.epsilon_schedule = common.LinearSchedule(
            cfg.epsilon_start, cfg.epsilon_end, cfg.epsilon_decay_steps
        )
        self.env_steps = 0
        """Transitions observed (summed over sub-environments)."""
        self.updates = 0
        """Gradient steps taken."""
        self._since_round = 0
        self._pending_rounds = 0

    # --- acting ---------------------------------------------------------------------------

    @property
    def epsilon(self) -> float:
        """The current exploration probability."""
        return self.epsilon_schedule(self.env_steps)

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Tile indices (B,) int64: greedy, or epsilon-greedy when ``explore``."""
        b = obs.shape[0]
        eps = self.epsilon if explore else 0.0
        if eps >= 1.0:
            greedy = np.zeros(b, dtype=np.int64)
        else:
            with torch.no_grad():
                greedy = self.q_net(torch.as_tensor(obs)).argmax(dim=1).numpy()
        if not explore:
            return greedy.astype(np.int64, copy=False)
        coin = self.rng.random(b) < eps
        random_tiles = self.rng.integers(0, self.num_actions, size=b)
        return np.where(coin, random_tiles, greedy).astype(np.int64, copy=False)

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
        """Store the B transitions and count the update rounds they make due."""
        self.buffer.add_batch(obs, actions, rewards, next_obs, terminated)
        b = len(obs)
        self.env_steps += b
        self._since_round += b
        rounds, self._since_round = divmod(self._since_round, self.config.train_every)
        if self.env_steps >= self.config.learning_starts:
            self._pending_rounds += rounds

    # --- learning -------------------------------------------------------------------------

    def update(self) -> dict[str, float]:
        """Run the due gradient steps; mean metrics over them (empty when none ran)."""
        cfg = self.config
        steps = self._pending_rounds * cfg.gradient_steps
        self._pending_rounds = 0
        if steps == 0:
            return {}
        logged: dict[str, list[torch.Tensor]] = {}
        params = list(self.q_net.parameters())
        target_params = list(self.target_net.parameters())
        for _ in range(steps):
            if cfg.replay:
                batch = self.buffer.sample(cfg.batch_size)
            else:
                batch = self.buffer.recent(self.buffer.capacity)
            loss, metrics = dqn_loss(
                self.q_net, self.target_net, batch, cfg.gamma, cfg.double, cfg.huber
            )
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip is not None:
                metrics["charts/grad_norm"] = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            self.optimizer.step()
            self.updates += 1
            if self.updates % cfg.target_update_every == 0:
                if cfg.target_update == "hard":
                    common.hard_update(self.target_net, self.q_net)
                else:
                    common.polyak_update_tensors(target_params, params, cfg.tau)
            for k, v in metrics.items():
                logged.setdefault(k, []).append(v)
        out = {k: float(torch.stack(v).mean()) for k, v in logged.items()}
        out["charts/epsilon"] = self.epsilon
        out["charts/updates"] = float(self.updates)
        return out

    def policy(self) -> torch.nn.Module:
        """The online Q-network: observations (B, ...) float32 -> Q-values (B, n)."""
        return self.q_net

    # --- state ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Networks, optimiser, counters and the epsilon-greedy generator, as flat tensors."""
        state = common.module_state(self.q_net, "q_net")
        state.update(common.module_state(self.target_net, "target_net"))
        state.update(common.optimizer_state(self.optimizer, "optimizer"))
        state["counters"] = torch.tensor(
            [self.env_steps, self.updates, self._since_round, self._pending_rounds],
            dtype=torch.int64,
        )
        state["rng"] = rng.generator_state_tensor(self.rng)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError."""
        q = common.check_module_state(self.q_net, state, "q_net")
        t = common.check_module_state(self.target_net, state, "target_net")
        common.check_entry_shape(state, "counters", (4,))
        common.check_entry_shape(state, "rng", (6,))
        common.load_optimizer_state(self.optimizer, state, "optimizer")
        self.q_net.load_state_dict(q)
        self.target_net.load_state_dict(t)
        c = [int(v) for v in state["counters"]]
        self.env_steps, self.updates, self._since_round, self._pending_rounds = c
        rng.set_generator_state_tensor(self.rng, state["rng"])

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The replay memory (or the online window) as plain arrays."""
        return self.buffer.state()

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        self.buffer.load_state(state)

    def __repr__(self) -> str:
        n_params = sum(math.prod(p.shape) for p in self.q_net.parameters())
        return f"DQNAgent(tiles={self.num_actions}, params={n_params}, config={self.config})"
