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
    loss = sum((F.mse_loss(q, target) for q in qs), torch.zeros((), device=target.device))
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


def _masked_mean(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``values`` over the entries where ``mask`` is nonzero (all when None)."""
    if mask is None:
        return values.mean()
    weights = mask.to(values.dtype)
    return (values * weights).sum() / weights.sum().clamp(min=1.0)


def reinforce_loss(
    log_prob: torch.Tensor,
    returns: torch.Tensor,
    baseline: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, Metrics]:
    """REINFORCE with a learnt baseline (RAM's location network), all tensors (T, B) or (N,).

    Policy gradient ``-mean(log_prob * (returns - baseline))`` with the advantage detached,
    plus the baseline regression ``mean((baseline - returns)^2)`` with the returns detached;
    means over the entries where ``mask`` (bool or float, same shape) is nonzero.
    """
    shapes = {tuple(t.shape) for t in (log_prob, returns, baseline)}
    if mask is not None:
        shapes.add(tuple(mask.shape))
    if len(shapes) != 1:
        raise ValueError(f"log_prob, returns, baseline and mask need one shape, got {shapes}")
    returns = returns.detach()
    advantage = (returns - baseline).detach()
    policy = -_masked_mean(log_prob * advantage, mask)
    regression = _masked_mean((baseline - returns) ** 2, mask)
    metrics = {
        "losses/reinforce": policy.detach(),
        "losses/baseline": regression.detach(),
        "charts/advantage_mean": _masked_mean(advantage, mask),
    }
    return policy + regression, metrics


def masked_td_loss(
    q: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, huber: bool = True
) -> torch.Tensor:
    """Mean over the entries where ``mask`` is 1 of the Huber (delta 1) or squared error
    between ``q`` and ``target`` (same shape; sequence losses mask out burn-in steps)."""
    if q.shape != target.shape or q.shape != mask.shape:
        raise ValueError(
            f"q, target and mask need one shape, got {tuple(q.shape)}, {tuple(target.shape)} "
            f"and {tuple(mask.shape)}"
        )
    err = F.smooth_l1_loss(q, target, reduction="none") if huber else (q - target) ** 2
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def window_returns(
    reward: torch.Tensor, done: torch.Tensor, bootstrap: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Discounted returns (T, N) inside windows of T steps: ``R_t = r_t + gamma (1 - done_t)
    R_{t+1}``, with ``R_{T-1}`` = ``bootstrap`` (N,) (the last step's TD target)."""
    steps = reward.shape[0]
    out = torch.empty_like(reward)
    out[steps - 1] = bootstrap
    for t in range(steps - 2, -1, -1):
        out[t] = reward[t] + gamma * (1.0 - done[t]) * out[t + 1]
    return out


def glimpse_reinforce_loss(
    log_prob: torch.Tensor,
    baseline: torch.Tensor,
    reward: torch.Tensor,
    done: torch.Tensor,
    mask: torch.Tensor,
    bootstrap: torch.Tensor,
    gamma: float,
) -> tuple[torch.Tensor, Metrics]:
    """:func:`reinforce_loss` for the glimpse locations chosen over windows of T > 1 steps
    (all (T, N) but ``bootstrap`` (N,)): the location l_t chosen at step t decides the glimpse
    of step t + 1, so its ``log_prob`` and ``baseline`` at t are credited with the
    :func:`window_returns` from t + 1 (``bootstrap`` values the last step); only where step
    t + 1 counts (``mask``) and belongs to the same episode (not ``done`` at t)."""
    returns = window_returns(reward, done, bootstrap, gamma)
    credit = mask[1:] * (1.0 - done[:-1])
    return reinforce_loss(log_prob[:-1], returns[1:], baseline[:-1], credit)
