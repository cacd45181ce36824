"""DRQN and DARQN: Q-learning over tiled actions with a recurrent network (the paper's
partially observable driving), trained from sequence replay.

The network is ``encoder -> core -> Q head`` (:mod:`kerb.nets.compose`): ``net=lstm`` or
``gru`` is DRQN (Hausknecht and Stone 2015), ``net=soft_attention`` is DARQN's soft attention
(Sorokin et al. 2015) and ``net=glimpse`` the glimpse network of RAM (Mnih et al. 2014), whose
location network is trained with REINFORCE on the RL return.

Acting: the agent keeps one recurrent state per sub-environment; ``observe`` marks the ones
whose episode ended and ``start_episodes`` the ones just reset, and the next ``act`` starts them
from the zero state (:func:`kerb.nets.recurrent.reset_where`, the one place that resets).

Learning: windows of ``burn_in + seq_len`` steps from :class:`kerb.buffers.SequenceReplay`,
started from the zero state (``seq_mode=zero``) or from the state the actor had (``stored``,
R2D2), the first ``burn_in`` steps only warming the state up. The online and target networks
run over the window from the same initial state, resetting at every episode start inside it;
the target of step t bootstraps from Q_target(next_obs_t) read from the target network's state
after step t (the true final observation when an episode ended there, so truncation keeps its
bootstrap). Double DQN, Huber loss, target updates and epsilon-greedy are as in
:mod:`kerb.agents.dqn`.

Glimpse credit: the location l_t chosen at step t decides the glimpse of step t + 1, so
REINFORCE credits it with the window return from t + 1 (rewards inside the window, bootstrapped
with the last step's TD target) against a learnt baseline. Replayed windows glimpse where the
actor looked (its locations are part of the stored state), so ``net=glimpse`` needs
``seq_mode=stored``.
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
from kerb.agents.acting import RecurrentActing
from kerb.agents.losses import dqn_target, masked_td_loss, reinforce_loss, window_returns
from kerb.buffers.sequence import MODES, SequenceReplay
from kerb.envs.actions import ActionTiling
from kerb.nets.compose import (
    RECURRENT_NETS,
    NetSpec,
    RecurrentPolicy,
    RecurrentQNetwork,
    build_recurrent,
)
from kerb.nets.mlp import ACTIVATIONS, QHead

_TILING = ActionTiling()

ATTENTION_KEYS = ("attention", "location")
"""Per-step core outputs :attr:`DRQNAgent.last_attention` keeps for drawing: soft attention
weights (B, N) over the feature map positions, or the glimpse location (B, 2) in [-1, 1]."""


@dataclass(frozen=True)
class DRQNConfig:
    """Hyper-parameters of :class:`DRQNAgent` (``kerb train --algo drqn key=value``)."""

    seed: int = 0
    """Seed of every random draw: weights, epsilon-greedy, replay sampling, glimpse noise."""
    net: str = "lstm"
    """Recurrent composition: ``lstm``, ``gru``, ``soft_attention`` or ``glimpse``."""
    hidden: tuple[int, ...] = (128,)
    """Encoder widths (MLP layers on sensor vectors; the last is the feature width)."""
    rnn_hidden: int = 128
    """Width of the recurrent state h."""
    activation: str = "relu"
    """Hidden activation (see ``kerb.nets.ACTIVATIONS``)."""
    obs_keys: str = "auto"
    """SCR sensors of the observation vector, for attention over sensor groups (``auto``: the
    preset of the observation's size)."""
    lr: float = 1e-3
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount per env step."""
    batch_size: int = 32
    """Windows per gradient step."""
    seq_len: int = 16
    """Learning steps per window."""
    burn_in: int = 0
    """Steps before them that only warm the recurrent state up (no loss)."""
    seq_mode: str = "zero"
    """``zero``: windows start from the zero state; ``stored``: from the actor's state."""
    buffer_size: int = 200_000
    """Sequence replay capacity in transitions (over all sub-environments)."""
    learning_starts: int = 5_000
    """Env transitions collected before the first update."""
    train_every: int = 32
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
    reinforce_weight: float = 1.0
    """Weight of the glimpse location's REINFORCE loss (``net=glimpse``)."""
    glimpse_patch: int = 8
    """Side of the finest glimpse patch [px] (``net=glimpse``)."""
    glimpse_scales: int = 3
    """Patches per glimpse, each twice the side of the previous one."""
    glimpse_loc_std: float = 0.15
    """Standard deviation of the glimpse location policy (image half-widths)."""

    def __post_init__(self) -> None:
        for name in ("lr", "batch_size", "seq_len", "buffer_size", "train_every"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.gradient_steps < 1 or self.target_update_every < 1:
            raise ValueError("gradient_steps and target_update_every must be >= 1")
        if self.net not in RECURRENT_NETS:
            raise ValueError(
                f"{self.net!r} is not a recurrent net; choose one of {', '.join(RECURRENT_NETS)} "
                "(feed-forward nets train with --algo dqn)"
            )
        if self.seq_mode not in MODES:
            raise ValueError(f"seq_mode must be one of {', '.join(MODES)}, got {self.seq_mode!r}")
        if self.net == "glimpse" and self.seq_mode != "stored":
            raise ValueError(
                "net=glimpse needs seq_mode=stored: replayed windows glimpse where the actor did"
            )
        if self.burn_in < 0 or self.learning_starts < 0 or self.epsilon_decay_steps < 0:
            raise ValueError("burn_in, learning_starts and epsilon_decay_steps must be >= 0")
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
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"grad_clip must be > 0 or None, got {self.grad_clip}")
        if self.reinforce_weight < 0:
            raise ValueError(f"reinforce_weight must be >= 0, got {self.reinforce_weight}")
        self.net_spec  # noqa: B018  (validates the network fields)
        ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)  # raises on bad tiles

    @property
    def tiling(self) -> ActionTiling:
        """The action tiling the training loop wraps the env with (TiledVectorActions)."""
        return ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)

    @property
    def net_spec(self) -> NetSpec:
        return NetSpec(
            name=self.net,
            hidden=self.hidden,
            activation=self.activation,
            obs_keys=self.obs_keys,
            rnn_hidden=self.rnn_hidden,
            glimpse_patch=self.glimpse_patch,
            glimpse_scales=self.glimpse_scales,
            glimpse_loc_std=self.glimpse_loc_std,
        )


@dataclass(frozen=True)
class DARQNConfig(DRQNConfig):
    """:class:`DRQNConfig` with DARQN's soft attention as the default net."""

    net: str = "soft_attention"
    """Recurrent composition: ``soft_attention`` (DARQN soft), ``glimpse`` (hard), ``lstm``."""


class DRQNAgent:
    """Epsilon-greedy recurrent Q-learning on B sub-environments (see the module docstring)."""

    algo: ClassVar[str] = "drqn"
    discrete: ClassVar[bool] = True

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DRQNConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        self.config = cfg = config or DRQNConfig()
        if not isinstance(obs_space, gym.spaces.Box):
            raise ValueError(f"{self.algo} needs a Box observation space, got {obs_space}")
        if isinstance(action_space, gym.spaces.Discrete):
            self.num_actions = int(action_space.n)
        elif isinstance(action_space, gym.spaces.Box):
            self.num_actions = cfg.tiling.n
        else:
            raise ValueError(
                f"{self.algo} needs a Discrete (tiled) action space, got {action_space}"
            )
        self.num_envs = int(num_envs)
        self.obs_shape = tuple(obs_space.shape)
        self.rng, self.torch_rng = rng.make_generators(cfg.seed)
        with common.seeded_init(cfg.seed):
            encoder, core = build_recurrent(cfg.net_spec, self.obs_shape)
            head = QHead(core.out_dim, self.num_actions)
            self.q_net = RecurrentQNetwork(encoder, core, head)
        self.target_net = common.frozen_copy(self.q_net)
        self.glimpse = cfg.net == "glimpse"
        if self.glimpse:
            self.q_net.core.generator = self.torch_rng
            self.target_net.core.generator = self.torch_rng
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=cfg.lr, fused=True)
        self.state_size = self.q_net.state_size
        self.buffer = SequenceReplay(
            cfg.buffer_size,
            self.num_envs,
            self.obs_shape,
            obs_space.dtype,
            (),
            np.int64,
            state_size=self.state_size,
            seq_len=cfg.seq_len,
            burn_in=cfg.burn_in,
            mode=cfg.seq_mode,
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
        self.acting = RecurrentActing(self.q_net.initial_state, self.state_size, self.num_envs)
        """The recurrent state the agent acts with, one row per sub-environment."""
        self.last_attention: dict[str, np.ndarray] = {}
        """What the last ``act`` attended to (see :data:`ATTENTION_KEYS`)."""

    # --- acting ---------------------------------------------------------------------------

    @property
    def epsilon(self) -> float:
        """The current exploration probability."""
        return self.epsilon_schedule(self.env_steps)

    def start_episodes(self, starts: np.ndarray) -> None:
        """The marked sub-environments start from the zero state at the next ``act`` (a batch
        of another size gets a fresh acting state: evaluation acts on batches of one)."""
        self.acting.start_episodes(starts)

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Tile indices (B,) int64 from each sub-environment's recurrent state: greedy, or
        epsilon-greedy when ``explore`` (glimpse locations are sampled only when exploring)."""
        b = obs.shape[0]
        if self.glimpse:
            self.q_net.core.stochastic = explore
        state_in = self.acting.begin_step(b)
        with torch.no_grad():
            q, self.acting.state, info = self.q_net(
                torch.as_tensor(obs).unsqueeze(0), state_in, torch.zeros(1, b, dtype=torch.bool)
            )
        self.last_attention = {k: info[k][0].numpy() for k in ATTENTION_KEYS if k in info}
        greedy = q[0].argmax(dim=1).numpy().astype(np.int64)
        if not explore:
            return greedy
        eps = self.epsilon
        coin = self.rng.random(b) < eps
        random_tiles = self.rng.integers(0, self.num_actions, size=b)
        return np.where(coin, random_tiles, greedy).astype(np.int64, copy=False)

    def observe(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Store the B steps with the states the actor read them with; mark ended episodes."""
        stored = self.acting.state_in if self.config.seq_mode == "stored" else None
        self.buffer.add(obs, actions, rewards, next_obs, terminated, truncated, stored)
        self.acting.mark_done(terminated, truncated)
        b = len(obs)
        self.env_steps += b
        self._since_round += b
        rounds, self._since_round = divmod(self._since_round, self.config.train_every)
        if self.env_steps >= self.config.learning_starts:
            self._pending_rounds += rounds

    # --- learning -------------------------------------------------------------------------

    def loss(self, batch: dict[str, np.ndarray]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The masked TD loss of a batch of windows (plus REINFORCE for glimpses)."""
        cfg = self.config
        b = {k: torch.as_tensor(v) for k, v in batch.items()}
        obs, next_obs, starts, init = b["obs"], b["next_obs"], b["starts"], b["init_state"]
        steps, n = obs.shape[:2]
        kwargs: dict[str, torch.Tensor] = {}
        if self.glimpse:
            kwargs["locations"] = _chosen_locations(b["states"])
            self.q_net.core.stochastic = False
            self.target_net.core.stochastic = False
        q_all, _, info = self.q_net(obs, init, starts, **kwargs)
        q = q_all.gather(2, b["action"].long().unsqueeze(2)).squeeze(2)
        with torch.no_grad():
            _, _, target_info = self.target_net(obs, init, starts, **kwargs)
            flat_next = next_obs.reshape(steps * n, *next_obs.shape[2:])
            next_target = self.target_net.step_from(
                flat_next, target_info["states"].reshape(steps * n, -1)
            )
            next_online = None
            if cfg.double:
                next_online = self.q_net.step_from(
                    flat_next, info["states"].detach().reshape(steps * n, -1)
                )
            target = dqn_target(
                b["reward"].reshape(-1),
                b["terminated"].reshape(-1),
                next_target,
                cfg.gamma,
                next_online,
            ).reshape(steps, n)
        mask = b["mask"]
        loss = masked_td_loss(q, target, mask, cfg.huber)
        metrics = {
            "losses/td": loss.detach(),
            "charts/q_mean": (q.detach() * mask).sum() / mask.sum().clamp_min(1.0),
        }
        if self.glimpse and steps > 1:
            returns = window_returns(b["reward"], b["done"], target[-1], cfg.gamma)
            credit = mask[1:] * (1.0 - b["done"][:-1])
            rl, rl_metrics = reinforce_loss(
                info["log_prob"][:-1], returns[1:], info["baseline"][:-1], credit
            )
            loss = loss + cfg.reinforce_weight * rl
            metrics.update(rl_metrics)
        return loss, metrics

    def update(self) -> dict[str, float]:
        """Run the due gradient steps; mean metrics over them (empty when none ran)."""
        cfg = self.config
        steps = self._pending_rounds * cfg.gradient_steps
        self._pending_rounds = 0
        if steps == 0 or self.buffer.num_windows == 0:
            return {}
        logged: dict[str, list[torch.Tensor]] = {}
        params = list(self.q_net.parameters())
        target_params = list(self.target_net.parameters())
        for _ in range(steps):
            loss, metrics = self.loss(self.buffer.sample(cfg.batch_size))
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
        """One decision: (observations (B, ...), state (B, S)) -> (Q-values (B, n), state)."""
        if self.glimpse:
            self.q_net.core.stochastic = False
        return RecurrentPolicy(self.q_net)

    # --- state ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Networks, optimiser, counters, generators and the acting states, as flat tensors."""
        state = common.module_state(self.q_net, "q_net")
        state.update(common.module_state(self.target_net, "target_net"))
        state.update(common.optimizer_state(self.optimizer, "optimizer"))
        state["counters"] = torch.tensor(
            [self.env_steps, self.updates, self._since_round, self._pending_rounds],
            dtype=torch.int64,
        )
        state["rng"] = rng.generator_state_tensor(self.rng)
        state["torch_rng"] = self.torch_rng.get_state()
        state.update(self.acting.state_dict())
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; a missing key or a shape mismatch raises ValueError."""
        q = common.check_module_state(self.q_net, state, "q_net")
        t = common.check_module_state(self.target_net, state, "target_net")
        common.check_entry_shape(state, "counters", (4,))
        common.check_entry_shape(state, "rng", (6,))
        common.check_entry_shape(state, "torch_rng", tuple(self.torch_rng.get_state().shape))
        self.acting.check_state_dict(state)
        common.load_optimizer_state(self.optimizer, state, "optimizer")
        self.q_net.load_state_dict(q)
        self.target_net.load_state_dict(t)
        c = [int(v) for v in state["counters"]]
        self.env_steps, self.updates, self._since_round, self._pending_rounds = c
        rng.set_generator_state_tensor(self.rng, state["rng"])
        self.torch_rng.set_state(state["torch_rng"].clone())
        self.acting.load_state_dict(state)

    def buffer_state(self) -> dict[str, np.ndarray]:
        """The sequence replay as plain arrays."""
        return self.buffer.state_dict()

    def load_buffer_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`buffer_state`."""
        self.buffer.load_state_dict(state)

    def __repr__(self) -> str:
        n_params = sum(math.prod(p.shape) for p in self.q_net.parameters())
        return (
            f"{type(self).__name__}(tiles={self.num_actions}, params={n_params}, "
            f"config={self.config})"
        )


class DARQNAgent(DRQNAgent):
    """DRQN with an attention core by default (``--algo darqn``)."""

    algo: ClassVar[str] = "darqn"

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DRQNConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        super().__init__(obs_space, action_space, config or DARQNConfig(), num_envs)


def _chosen_locations(states: torch.Tensor) -> torch.Tensor:
    """The glimpse locations (T, N, 2) the actor chose at each step of a window: the location
    part of the next step's stored state (the last step, whose successor is not in the window,
    keeps the previous location)."""
    loc = states[..., -2:]
    return torch.cat([loc[1:], loc[-1:]], dim=0)
