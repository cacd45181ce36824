"""DRQN and DARQN: Q-learning over tiled actions with a recurrent network (the paper's
partially observable driving), trained from sequence replay: :mod:`kerb.agents.dqn` with a
recurrent ``net`` (``--algo dqn net=lstm``; ``--algo drqn`` and ``darqn`` are its aliases with
their own defaults).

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
with the last step's TD target) against a learnt baseline
(:func:`~kerb.agents.losses.glimpse_reinforce_loss`). Replayed windows glimpse where the actor
looked (its locations are part of the stored state), so ``net=glimpse`` needs (and the config
builder sets, see ``implied``) ``seq_mode=stored``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb.agents.acting import chosen_locations
from kerb.agents.dqn import DQNAgent, DQNConfig
from kerb.agents.losses import dqn_target, glimpse_reinforce_loss, masked_td_loss
from kerb.errors import ConfigError
from kerb.nets.compose import RECURRENT_NETS, RecurrentPolicy


@dataclass(frozen=True)
class DRQNConfig(DQNConfig):
    """:class:`~kerb.agents.dqn.DQNConfig` with DRQN's defaults (``kerb train --algo drqn``):
    a recurrent net, smaller batches of windows and fewer updates."""

    algo: ClassVar[str] = "drqn"

    net: str = "lstm"
    """Recurrent composition: ``lstm``, ``gru``, ``soft_attention`` or ``glimpse``."""
    hidden: tuple[int, ...] = (128,)
    """Encoder widths (MLP layers on sensor vectors; the last is the feature width)."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 32
    """Windows per gradient step."""
    buffer_size: int = 200_000
    """Sequence replay capacity in transitions (over all sub-environments)."""
    train_every: int = 32
    """Env transitions (over all sub-environments) per update round."""

    def __post_init__(self) -> None:
        if self.net not in RECURRENT_NETS:
            raise ConfigError(
                f"net={self.net!r} is not a recurrent net; --algo {self.algo} takes "
                f"{', '.join(RECURRENT_NETS)} (feed-forward nets train with --algo dqn)"
            )
        super().__post_init__()


@dataclass(frozen=True)
class DARQNConfig(DRQNConfig):
    """:class:`DRQNConfig` with DARQN's soft attention as the default net (``--algo darqn``)."""

    algo: ClassVar[str] = "darqn"

    net: str = "soft_attention"
    """Recurrent composition: ``soft_attention`` (DARQN soft), ``glimpse`` (hard), ``lstm``."""


class DRQNAgent(DQNAgent):
    """Epsilon-greedy recurrent Q-learning on B sub-environments (see the module docstring);
    the config's ``net`` is recurrent."""

    recurrent: ClassVar[bool] = True
    uses_torch_rng: ClassVar[bool] = True

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DQNConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        super().__init__(obs_space, action_space, config or DRQNConfig(), num_envs)
        if self.glimpse:
            self.q_net.core.generator = self.torch_rng
            self.target_net.core.generator = self.torch_rng

    # --- acting ---------------------------------------------------------------------------

    def _greedy(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """The greedy tiles (B,) from each sub-environment's recurrent state (glimpse locations
        are sampled only when exploring)."""
        if self.glimpse:
            self.q_net.core.stochastic = explore
        q = self._recurrent_step(self.q_net, obs)
        return q.argmax(dim=1).cpu().numpy().astype(np.int64)

    def policy(self) -> torch.nn.Module:
        """One decision: (observations (B, ...), state (B, S)) -> (Q-values (B, n), state)."""
        if self.glimpse:
            self.q_net.core.stochastic = False
        return RecurrentPolicy(self.q_net)

    # --- learning -------------------------------------------------------------------------

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The masked TD loss of a batch of windows (plus REINFORCE for glimpses)."""
        cfg = self.config
        b = {k: torch.as_tensor(v, device=self.device) for k, v in batch.items()}
        obs, next_obs, starts, init = b["obs"], b["next_obs"], b["starts"], b["init_state"]
        steps, n = obs.shape[:2]
        kwargs: dict[str, torch.Tensor] = {}
        if self.glimpse:
            kwargs["locations"] = chosen_locations(b["states"])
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
            rl, rl_metrics = glimpse_reinforce_loss(
                info["log_prob"], info["baseline"], b["reward"], b["done"], mask, target[-1],
                cfg.gamma,
            )  # fmt: skip
            loss = loss + cfg.reinforce_weight * rl
            metrics.update(rl_metrics)
        return loss, metrics


def dqn_agent(
    obs_space: gym.Space,
    action_space: gym.Space,
    config: DQNConfig | None = None,
    num_envs: int = 1,
) -> DQNAgent:
    """``--algo dqn`` (and its aliases ``drqn``, ``darqn``): :class:`~kerb.agents.dqn.DQNAgent`
    for a feed-forward ``net`` (mlp, fusion, cnn), :class:`DRQNAgent` for a recurrent one
    (lstm, gru, soft_attention, glimpse)."""
    cfg = config or DQNConfig()
    if cfg.recurrent:
        return DRQNAgent(obs_space, action_space, cfg, num_envs)
    return DQNAgent(obs_space, action_space, cfg, num_envs)
