"""Pure loss functions of the value-based and actor-critic agents.

Each returns ``(loss, metrics)``: a scalar tensor to back-propagate and a dict of detached 0-d
tensors under namespaced keys (``losses/...``, ``charts/...``); the caller turns metrics into
floats once per update round. Batches are the dicts :meth:`kerb.buffers.ReplayBuffer.sample`
returns: ``obs``, ``action``, ``reward``, ``next_obs``, ``terminated`` (1.0 where the episode
terminated: no bootstrap; truncated transitions bootstrap as ordinary ones).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

Batch = Mapping[str, torch.Tensor]
Metrics = dict[str, torch.Tensor]


def td_target(
    reward: torch.Tensor, terminated: torch.Tensor, next_value: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``r + gamma * (1 - terminated) * V(s')``, all (N,)."""
    return reward + gamma * (1.0 - terminated) * next_value


def dqn_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_q_target: torch.Tensor,
    gamma: float,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """The DQN target (N,) from next-state Q-values (N, K) of the target network.

    Without ``next_q_online``: ``max_a' Q_target(s', a')`` (the paper's DQN). With it (double
    DQN): the online network picks ``a* = argmax_a' Q_online(s', a')`` and the target network
    values it, ``Q_target(s', a*)``.
    """
    if next_q_online is None:
        next_value = next_q_target.max(dim=1).values
    else:
        best = next_q_online.argmax(dim=1, keepdim=True)
        next_value = next_q_target.gather(1, best).squeeze(1)
    return td_target(reward, terminated, next_value, gamma)


def dqn_loss(
    q_net: nn.Module,
    target_net: nn.Module,
    batch: Batch,
    gamma: float,
    double: bool = True,
    huber: bool = True,
) -> tuple[torch.Tensor, Metrics]:
    """TD loss of ``Q(s, a)`` against :func:`dqn_target`; Huber (smooth L1, delta 1) or MSE.

    ``batch["action"]`` holds tile indices (N,) int64.
    """
    q_all = q_net(batch["obs"])
    q = q_all.gather(1, batch["action"].long().unsqueeze(1)).squeeze(1)
    with torch.no_grad():
        next_online = q_net(batch["next_obs"]) if double else None
        target = dqn_target(
            batch["reward"], batch["terminated"], target_net(batch["next_obs"]), gamma, next_online
        )
    loss = F.smooth_l1_loss(q, target) if huber else F.mse_loss(q, target)
    metrics = {
        "losses/td": loss.detach(),
        "charts/q_mean": q.detach().mean(),
        "charts/target_mean": target.mean(),
    }
    return loss, metrics


def critic_loss(
    critics: Sequence[nn.Module],
    target_critics: Sequence[nn.Module],
    target_actor: nn.Module,
    batch: Batch,
    gamma: float,
    action_low: torch.Tensor,
    action_high: torch.Tensor,
    smoothing_noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, Metrics]:
    """Sum over ``critics`` of the MSE between Q_i(s, a) and the shared target
    ``r + gamma (1 - terminated) min_j Q'_j(s', clip(pi'(s') + noise, low, high))``.

    One critic is DDPG/DDAC; two are TD3's clipped double Q. ``smoothing_noise`` (N, A), in
    action units and already clipped, is TD3's target policy smoothing (None: none).
    """
    if len(critics) != len(target_critics) or not critics:
        raise ValueError("need as many target critics as critics, and at least one")
    with torch.no_grad():
        next_action = target_actor(batch["next_obs"])
        if smoothing_noise is not None:
            next_action = torch.maximum(
                torch.minimum(next_action + smoothing_noise, action_high), action_low
            )
        next_q = target_critics[0](batch["next_obs"], next_action)
        for tc in target_critics[1:]:
            next_q = torch.minimum(next_q, tc(batch["next_obs"], next_action))
        target = td_target(batch["reward"], batch["terminated"], next_q, gamma)
    qs = [c(batch["obs"], batch["action"]) for c in critics]
    loss = sum((F.mse_loss(q, target) for q in qs), torch.zeros(()))
    metrics = {
        "losses/critic": loss.detach(),
        "charts/q_mean": qs[0].detach().mean(),
        "charts/target_mean": target.mean(),
    }
    return loss, metrics


def actor_loss(
    actor: nn.Module, critic: nn.Module, obs: torch.Tensor
) -> tuple[torch.Tensor, Metrics]:
    """``-mean Q(s, pi(s))``: its gradient w.r.t. the actor's weights u is the paper's
    ``dQ/da|_{a = pi(s, u)} * dpi(s, u)/du`` (autograd applies the chain rule)."""
    action = actor(obs)
    loss = -critic(obs, action).mean()
    return loss, {"losses/actor": loss.detach()}
