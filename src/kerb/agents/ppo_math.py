"""The pure parts of PPO: generalised advantage estimation, the clipped losses, running
statistics and the log-probabilities of its action distributions (each tested by hand).

Shapes: ``T`` rollout steps of ``B`` sub-environments; per-step tensors are (T, B).
"""

from __future__ import annotations

import math

import torch
from torch import nn

LOG_2PI_E = math.log(2.0 * math.pi * math.e)


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    bootstrap: torch.Tensor,
    last_values: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (T, B) by GAE(``gamma``, ``lam``).

    ``values[t]`` is V(s_t); the value after step t is ``values[t + 1]`` within an episode,
    ``last_values`` after the last step, ``bootstrap[t]`` (V of the true final observation)
    where the episode was truncated at t, and 0 where it terminated. The advantage recursion
    stops at every episode end.
    """
    steps = rewards.shape[0]
    ended = terminated | truncated
    next_values = torch.empty_like(values)
    next_values[:-1] = values[1:]
    next_values[-1] = last_values
    next_values = torch.where(truncated, bootstrap, next_values)
    next_values = torch.where(terminated, torch.zeros_like(next_values), next_values)
    deltas = rewards + gamma * next_values - values
    carry = (~ended).to(values.dtype) * (gamma * lam)
    advantages = torch.empty_like(values)
    last = torch.zeros_like(last_values)
    for t in range(steps - 1, -1, -1):
        last = deltas[t] + carry[t] * last
        advantages[t] = last
    return advantages, advantages + values


def clipped_policy_loss(
    logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, clip: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PPO's clipped surrogate, to minimise: ``-mean(min(r A, clip(r, 1-c, 1+c) A))`` with
    ``r = exp(logp - old_logp)``; also the fraction of clipped ratios and the approximate KL
    ``mean((r - 1) - log r)`` (both without gradient)."""
    log_ratio = logp - old_logp
    ratio = log_ratio.exp()
    unclipped = ratio * advantages
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantages
    loss = -torch.minimum(unclipped, clipped).mean()
    with torch.no_grad():
        clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
    return loss, clip_fraction, approx_kl


def value_loss(
    values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip: float | None
) -> torch.Tensor:
    """Half the mean squared error to ``returns``; with ``clip`` the larger of the errors of
    the new values and of the old ones moved by at most ``clip`` (PPO's value clipping)."""
    error = (values - returns).pow(2)
    if clip is not None:
        moved = old_values + (values - old_values).clamp(-clip, clip)
        error = torch.maximum(error, (moved - returns).pow(2))
    return 0.5 * error.mean()


def gaussian_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(u; mean, exp(log_std)^2) summed over the last (action) dimension."""
    z = (u - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)


def squash_log_det(u: torch.Tensor) -> torch.Tensor:
    """log |d tanh(u) / du| summed over the last dimension, computed stably as
    ``2 (log 2 - u - softplus(-2u))``."""
    return (2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))).sum(-1)


def squashed_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of ``a = tanh(u)`` with u ~ N(mean, exp(log_std)^2), at the pre-squash u."""
    return gaussian_log_prob(u, mean, log_std) - squash_log_det(u)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of the diagonal Gaussian, summed over the action dimensions."""
    return (log_std + 0.5 * LOG_2PI_E).sum(-1)


class RunningMeanStd(nn.Module):
    """Running mean and variance of batches (Chan's parallel update), float64 buffers that
    live in the state dict (checkpoints, evaluation and export all see them)."""

    def __init__(self, shape: tuple[int, ...], epsilon: float = 1e-4) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(epsilon, dtype=torch.float64))

    @torch.no_grad()
    def update(self, batch: torch.Tensor) -> None:
        """Fold a batch (N, *shape) into the statistics."""
        x = batch.to(torch.float64)
        n = x.shape[0]
        if n == 0:
            return
        mean, var = x.mean(0), x.var(0, unbiased=False)
        delta = mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + var * n + delta.pow(2) * self.count * n / total
        self.mean.add_(delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)


class ObservationNormalizer(nn.Module):
    """``clip((x - mean) / sqrt(var + eps), -clip, clip)`` with the running statistics of the
    observations seen in training (float32 out)."""

    def __init__(self, shape: tuple[int, ...], clip: float, eps: float = 1e-8) -> None:
        super().__init__()
        self.stats = RunningMeanStd(shape)
        self.clip = float(clip)
        self.eps = float(eps)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        mean = self.stats.mean.to(torch.float32)
        std = torch.sqrt(self.stats.var.to(torch.float32) + self.eps)
        return ((obs.float() - mean) / std).clamp(-self.clip, self.clip)
