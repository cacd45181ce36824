"""DQN over tile-coded actions (the paper's discrete planning head), and its online
no-replay variant (the paper's "Q-learning without replay memory").

One update round = ``gradient_steps`` Adam steps on the TD loss of :func:`losses.dqn_loss`,
due every ``train_every`` env transitions (summed over the B sub-environments) once
``learning_starts`` transitions are collected (:class:`~kerb.agents.off_policy.OffPolicyAgent`).
With ``replay=True`` each step samples a batch from a uniform replay memory; with
``replay=False`` there is no memory: each step uses the latest ``max(train_every, B)``
consecutive transitions. Exploration is epsilon-greedy with a linear schedule over env
transitions. The target network is updated hard (a copy every ``target_update_every`` gradient
steps) or by Polyak averaging (``tau`` every ``target_update_every`` steps).

A recurrent ``net`` (``lstm``, ``gru``, ``soft_attention``, ``glimpse``) is DRQN / DARQN, the
same Q-learning from sequence replay (:mod:`kerb.agents.drqn`; :func:`kerb.agents.drqn.dqn_agent`
picks the agent of a config's net).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb.agents import common
from kerb.agents.losses import dqn_loss
from kerb.agents.off_policy import OffPolicyAgent, OffPolicyConfig
from kerb.envs.actions import ActionTiling
from kerb.errors import ConfigError
from kerb.nets.compose import RECURRENT_NETS, NetSpec, build_q_network

_TILING = ActionTiling()


@dataclass(frozen=True)
class DQNConfig(OffPolicyConfig):
    """Hyper-parameters of :class:`DQNAgent` (``kerb train --algo dqn key=value``); the shared
    fields are :class:`~kerb.agents.off_policy.OffPolicyConfig`'s."""

    algo: ClassVar[str] = "dqn"

    hidden: tuple[int, ...] = (128, 128)
    """Widths of the encoder's hidden layers (the last is the feature width)."""
    lr: float = 3e-4
    """Adam learning rate (1e-3 learnt lane keeping, then collapsed to crawling within 10 min)."""
    replay: bool = True
    """False: the paper's online Q-learning, no replay memory (feed-forward nets); each step
    uses the latest transitions instead of a batch of ``batch_size``."""
    target_update: str = "polyak"
    """``"hard"``: copy the online net; ``"polyak"``: average it in with weight ``tau``."""
    target_update_every: int = 1
    """Gradient steps between target updates."""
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

    @classmethod
    def implied(cls, values: Mapping[str, Any]) -> dict[str, tuple[Any, str]]:
        """Settings the given (merged, plain) field values force: {field: (value, reason)}."""
        out = super().implied(values)
        net = values.get("net")
        if values.get("replay") is False and net in RECURRENT_NETS:
            out["replay"] = (True, f"net={net} learns from sequence replay")
        return out

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.lr > 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if self.target_update_every < 1:
            raise ConfigError(f"target_update_every must be >= 1, got {self.target_update_every}")
        if self.target_update not in ("hard", "polyak"):
            raise ConfigError(
                f"target_update must be 'hard' or 'polyak', got {self.target_update!r}"
            )
        if not (0.0 <= self.epsilon_end <= 1.0 and 0.0 <= self.epsilon_start <= 1.0):
            raise ConfigError("epsilon_start and epsilon_end must lie in [0, 1]")
        if self.epsilon_decay_steps < 0:
            raise ConfigError(f"epsilon_decay_steps must be >= 0, got {self.epsilon_decay_steps}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"hidden needs at least one positive width, got {self.hidden}")
        try:
            ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)
        except ValueError as err:
            raise ConfigError(f"steer_tiles / pedal_tiles: {err}") from None
        self.net_spec  # noqa: B018  (validates the network fields)
        if not self.replay and self.recurrent:
            raise ConfigError(
                f"replay=false (online Q-learning) needs a feed-forward net; net={self.net} "
                "learns from sequence replay"
            )

    @property
    def net_spec(self) -> NetSpec:
        """The Q-network's composition: ``net`` over encoder widths ``hidden``."""
        return self.net_spec_of(self.hidden)

    @property
    def tiling(self) -> ActionTiling:
        """The action tiling the training loop wraps the env with (TiledVectorActions)."""
        return ActionTiling(steer=self.steer_tiles, pedal=self.pedal_tiles)


class DQNAgent(OffPolicyAgent):
    """Epsilon-greedy DQN on B sub-environments (see the module docstring).

    Args:
        obs_space: one sub-environment's observation space (Box).
        action_space: one sub-environment's action space: Discrete(n) of the tiled env, or the
            env's Box, in which case the config's tiling gives n.
        config: the hyper-parameters (a feed-forward ``net``).
        num_envs: B, the number of sub-environments acting together.
    """

    discrete: ClassVar[bool] = True
    uses_torch_rng: ClassVar[bool] = False

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DQNConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        super().__init__(obs_space, config or DQNConfig(), num_envs)
        cfg: DQNConfig = self.config
        if isinstance(action_space, gym.spaces.Discrete):
            self.num_actions = int(action_space.n)
        elif isinstance(action_space, gym.spaces.Box):
            self.num_actions = cfg.tiling.n
        else:
            raise ConfigError(
                f"{self.algo} needs a Discrete (tiled) action space, got {action_space}"
            )
        with common.seeded_init(cfg.seed):
            self.q_net = build_q_network(cfg.net_spec, self.obs_shape, self.num_actions)
        self.q_net.to(self.device)
        self.target_net = common.frozen_copy(self.q_net)
        self._params = list(self.q_net.parameters())
        self._target_params = list(self.target_net.parameters())
        self.optimizer = torch.optim.Adam(self._params, lr=cfg.lr, fused=True)
        online = None if cfg.replay else max(cfg.train_every, self.num_envs)
        self._init_replay((), np.int64, acting_net=self.q_net, capacity=online)
        self.epsilon_schedule = common.LinearSchedule(
            cfg.epsilon_start, cfg.epsilon_end, cfg.epsilon_decay_steps
        )

    # --- acting ---------------------------------------------------------------------------

    @property
    def epsilon(self) -> float:
        """The current exploration probability."""
        return self.epsilon_schedule(self.env_steps)

    def _greedy(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """The greedy tiles (B,) int64 of observations (B, ...)."""
        with torch.no_grad():
            q = self.q_net(torch.as_tensor(obs, device=self.device))
            return q.argmax(dim=1).cpu().numpy().astype(np.int64)

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        """Tile indices (B,) int64: greedy, or epsilon-greedy when ``explore``."""
        b = obs.shape[0]
        eps = self.epsilon if explore else 0.0
        if eps >= 1.0 and not self.recurrent:  # all random (a recurrent net still steps)
            greedy = np.zeros(b, dtype=np.int64)
        else:
            greedy = self._greedy(obs, explore)
        if not explore:
            return greedy
        coin = self.rng.random(b) < eps
        random_tiles = self.rng.integers(0, self.num_actions, size=b)
        return np.where(coin, random_tiles, greedy).astype(np.int64, copy=False)

    def policy(self) -> torch.nn.Module:
        """The online Q-network: observations (B, ...) float32 -> Q-values (B, n)."""
        return self.q_net

    # --- learning -------------------------------------------------------------------------

    def _sample(self) -> dict[str, torch.Tensor]:
        """A replayed batch, or without replay the latest transitions."""
        if self.config.replay:
            return super()._sample()
        return common.batch_to_device(self.buffer.recent(self.buffer.capacity), self.device)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The TD loss of a batch of transitions (:func:`losses.dqn_loss`)."""
        cfg = self.config
        return dqn_loss(self.q_net, self.target_net, batch, cfg.gamma, cfg.double, cfg.huber)

    def _gradient_step(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """An Adam step on :meth:`loss`, then the target update when one is due."""
        cfg = self.config
        loss, metrics = self.loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip is not None:
            metrics["charts/grad_norm"] = torch.nn.utils.clip_grad_norm_(
                self._params, cfg.grad_clip
            )
        self.optimizer.step()
        if self.updates % cfg.target_update_every == 0:
            if cfg.target_update == "hard":
                common.hard_update(self.target_net, self.q_net)
            else:
                common.polyak_update_tensors(self._target_params, self._params, cfg.tau)
        return metrics

    def _charts(self) -> dict[str, float]:
        return {"charts/epsilon": self.epsilon}

    # --- state ----------------------------------------------------------------------------

    def _modules(self) -> dict[str, torch.nn.Module]:
        return {"q_net": self.q_net, "target_net": self.target_net}

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"optimizer": self.optimizer}
