"""Recurrent DDAC: the deterministic actor-critic of :mod:`kerb.agents.ddac` (TD3 switches
included) with a recurrent network, for partially observed driving (``net=lstm``, ``gru``,
``soft_attention`` or ``glimpse``), trained from sequence replay.

Networks (:mod:`kerb.nets.compose`): the actor is ``sequence encoder -> core -> ActorHead ->
affine map onto the action box`` over time-major sequences
(:class:`~kerb.nets.compose.RecurrentActor`); each critic (two with ``twin_critics``) has its
own encoder and core over the observations and a :class:`~kerb.nets.mlp.CriticHead` over
(h_t, a_t) (:class:`~kerb.nets.compose.RecurrentCritic`), so its state summarises the
observations only and the action enters at the head. Targets are frozen copies.

Acting (as :mod:`kerb.agents.drqn`): one actor state per sub-environment; ``observe`` marks the
ones whose episode ended and ``start_episodes`` the ones just reset, and the next ``act`` starts
them from the zero state (:func:`kerb.nets.recurrent.reset_where`, the one place that resets).
Exploration adds Gaussian or Ornstein-Uhlenbeck noise (decaying scale, OU reset at episode ends)
and clips to the box, as in :class:`kerb.agents.ddac.DDACAgent`.

Learning: windows of ``burn_in + seq_len`` steps from :class:`kerb.buffers.SequenceReplay`.
The online and target actors start a window from the zero state (``seq_mode=zero``) or from the
state the actor had at its first step (``stored``, R2D2; only the actor's state is stored). The
critics always start a window from the zero state (their states are not stored); ``burn_in``
steps, masked out of the losses, let them (and the actor) warm up. Every step resets the states
where an episode starts inside the window. Critic target for step t:
``a'_t = clip(pi'(next_obs_t | s'_t) + smoothing noise, low, high)`` with ``s'_t`` the target
actor's state after step t, ``Q'_t = min_j Q'_j(next_obs_t, a'_t | c'_j,t)`` with ``c'_j,t``
each target critic's state after step t, and ``y_t = r_t + gamma (1 - terminated_t) Q'_t``
(``next_obs_t`` is the true final observation where an episode ended, so truncation keeps its
bootstrap); the loss is the masked MSE, summed over critics. Every ``policy_delay`` critic steps
the actor minimises ``-masked mean_t Q_1(obs_t, pi(obs_t))`` over the window (back-propagation
through time in the actor's core; the critic's weights are fixed for it), then every target is
Polyak-averaged towards its online network.

Glimpses (``net=glimpse``, RAM's glimpse network on images): the actor's core picks where the
next glimpse goes; its location network and baseline get no gradient from the losses above and
learn by REINFORCE inside the actor step, as in DRQN: the location chosen at step t is credited
with the window return from t + 1, bootstrapped with the first critic's Q of the window's last
replayed (observation, action), against the learnt baseline
(:func:`~kerb.agents.losses.glimpse_reinforce_loss`, weight ``reinforce_weight``). Replayed
windows glimpse where the actor looked: the locations are the last values of the stored actor
states, so ``net=glimpse`` needs (and the config builder sets) ``seq_mode=stored``. The critics
have glimpse cores too; they read the image where the actor looked (the replayed locations, the
window's first glimpse where the stored actor state points) and never choose.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from kerb.agents.acting import chosen_locations
from kerb.agents.ddac import DDACAgent, DDACConfig
from kerb.agents.losses import glimpse_reinforce_loss, masked_td_loss, td_target
from kerb.nets.compose import RecurrentActor, RecurrentCritic, RecurrentPolicy


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` (T, N) over the entries where ``mask`` (T, N) float is 1."""
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


class RecurrentDDACAgent(DDACAgent):
    """Recurrent deterministic actor-critic on B sub-environments (see the module docstring).

    Args:
        obs_space: one sub-environment's observation space (Box).
        action_space: one sub-environment's action space (bounded 1-d Box).
        config: the hyper-parameters; ``net`` is recurrent (``lstm``, ``gru``,
            ``soft_attention``, ``glimpse``).
        num_envs: B, the number of sub-environments acting together.
    """

    recurrent: ClassVar[bool] = True
    actor: RecurrentActor
    critics: list[RecurrentCritic]
    target_actor: RecurrentActor
    target_critics: list[RecurrentCritic]

    def __init__(
        self,
        obs_space: gym.Space,
        action_space: gym.Space,
        config: DDACConfig | None = None,
        num_envs: int = 1,
    ) -> None:
        super().__init__(obs_space, action_space, config or DDACConfig(net="lstm"), num_envs)
        if self.glimpse:
            for net in (self.actor, self.target_actor, *self.critics, *self.target_critics):
                net.core.generator = self.torch_rng
            # Only the acting actor samples locations; the others follow the replayed ones.
            for net in (self.target_actor, *self.critics, *self.target_critics):
                net.core.stochastic = False

    # --- acting ---------------------------------------------------------------------------

    def _actions(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """The actor's actions (B, A) from each sub-environment's actor state (glimpse
        locations are sampled only when exploring)."""
        if self.glimpse:
            self.actor.core.stochastic = explore
        return self._recurrent_step(self.actor, obs).cpu().numpy()

    def policy(self) -> torch.nn.Module:
        """One decision: (observations (B, ...), actor state (B, S)) -> (actions (B, A) in the
        box, next state (B, S)); the caller zeroes the state at an episode start."""
        if self.glimpse:
            self.actor.core.stochastic = False
        return RecurrentPolicy(self.actor)

    # --- learning -------------------------------------------------------------------------

    def _replayed(self, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The critics' initial state (N, S) of a batch of windows and the core arguments of
        every network over it: for glimpses the locations the actor chose (and the critics
        start looking where the stored actor state does); else zero and none."""
        n = b["obs"].shape[1]
        zero = self.critics[0].initial_state(n)
        if not self.glimpse:
            return zero, {}
        start = torch.cat([zero[:, :-2], b["init_state"][:, -2:]], dim=1)
        return start, {"locations": chosen_locations(b["states"])}

    def critic_loss(
        self, b: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Sum over critics of the masked MSE between Q_i(obs_t, a_t) (T, N) and the shared
        target y_t (see the module docstring) of a batch of windows (tensors)."""
        cfg = self.config
        obs, next_obs, starts, init = b["obs"], b["next_obs"], b["starts"], b["init_state"]
        steps, n = obs.shape[:2]
        zero, kwargs = self._replayed(b)
        flat_next = next_obs.reshape(steps * n, *next_obs.shape[2:])
        with torch.no_grad():
            _, _, actor_info = self.target_actor(obs, init, starts, **kwargs)
            next_action = self.target_actor.step_from(
                flat_next, actor_info["states"].reshape(steps * n, -1)
            )
            noise = self._smoothing_noise(steps * n)
            if noise is not None:
                next_action = torch.maximum(
                    torch.minimum(next_action + noise, self.high_t), self.low_t
                )
            next_qs = []
            for tc in self.target_critics:
                _, _, info = tc.features(obs, zero, starts, **kwargs)
                states = info["states"].reshape(steps * n, -1)
                next_qs.append(tc.step_from(flat_next, next_action, states))
            next_q = next_qs[0]
            for q_j in next_qs[1:]:
                next_q = torch.minimum(next_q, q_j)
            target = td_target(
                b["reward"].reshape(-1), b["terminated"].reshape(-1), next_q, cfg.gamma
            ).reshape(steps, n)
        mask = b["mask"]
        qs = [c(obs, b["action"], zero, starts, **kwargs)[0] for c in self.critics]
        zero_loss = torch.zeros((), device=target.device)
        loss = sum((masked_td_loss(q, target, mask, huber=False) for q in qs), zero_loss)
        metrics = {
            "losses/critic": loss.detach(),
            "charts/q_mean": _masked_mean(qs[0].detach(), mask),
            "charts/target_mean": _masked_mean(target, mask),
        }
        return loss, metrics

    def actor_loss(
        self, b: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``-masked mean_t Q_1(obs_t, pi(obs_t))`` (T, N) over a batch of windows: gradients
        reach the actor through the critic's head and back through time in the actor's core
        (plus, for glimpses, the REINFORCE loss of the locations)."""
        obs, starts, mask = b["obs"], b["starts"], b["mask"]
        critic = self.critics[0]
        zero, kwargs = self._replayed(b)
        with torch.no_grad():
            h, _, _ = critic.features(obs, zero, starts, **kwargs)
        actions, _, info = self.actor(obs, b["init_state"], starts, **kwargs)
        loss = -_masked_mean(critic.head(h, actions), mask)
        metrics = {"losses/actor": loss.detach()}
        if self.glimpse and obs.shape[0] > 1:
            with torch.no_grad():
                bootstrap = critic.head(h[-1], b["action"][-1])
            rl, rl_metrics = glimpse_reinforce_loss(
                info["log_prob"], info["baseline"], b["reward"], b["done"], mask, bootstrap,
                self.config.gamma,
            )  # fmt: skip
            loss = loss + self.config.reinforce_weight * rl
            metrics.update(rl_metrics)
        return loss, metrics


def ddac_agent(
    obs_space: gym.Space,
    action_space: gym.Space,
    config: DDACConfig | None = None,
    num_envs: int = 1,
) -> DDACAgent:
    """``--algo ddac``: :class:`~kerb.agents.ddac.DDACAgent` for a feed-forward ``net`` (mlp,
    fusion, cnn), :class:`RecurrentDDACAgent` for a recurrent one (lstm, gru,
    soft_attention, glimpse)."""
    cfg = config or DDACConfig()
    if cfg.recurrent:
        return RecurrentDDACAgent(obs_space, action_space, cfg, num_envs)
    return DDACAgent(obs_space, action_space, cfg, num_envs)
