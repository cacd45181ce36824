"""The regression of a recurrent policy onto expert labels: DAgger's refit for ``net=lstm``,
``gru``, ``soft_attention`` and ``glimpse`` (:class:`~kerb.agents.dagger.DAggerAgent`).

The labels of B sub-environments arrive one vector step at a time, so row ``t * B + b`` is
sub-environment b at step t: each sub-environment's rows form one time series, cut into
windows of ``seq_len`` consecutive steps. A window is run from the zero state (an episode
start inside it resets the state there, as in driving); its first ``burn_in`` steps only warm the
state up and count in the loss only once an episode started inside the window (the state is
then the one the policy has when it drives). The loss is the mean squared error of the actions.

A glimpse network's location policy is not reached by that loss by default (the patches are
read at a sampled location, detached), so it learns by REINFORCE, as RAM does, with the
imitation error as its negative reward: the location chosen at step t is credited with the
discounted negative errors from step t + 1 on, against the network's learnt baseline
(:func:`~kerb.agents.losses.glimpse_reinforce_loss`). The reward is dense and needs no critic:
a glimpse that shows the road edge lowers the next steps' error at once. Training samples the
locations (``loc_std``); validation and driving follow the mean. With ``glimpse_learn=backprop``
the location keeps its gradient through the retina's bilinear sampling, and the imitation loss
trains the location network directly (no REINFORCE).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from kerb.agents.imitation import BCConfig, BCHistory, split_indices
from kerb.agents.losses import glimpse_reinforce_loss
from kerb.errors import ConfigError
from kerb.rng import make_generators


@dataclass(frozen=True)
class SequenceFit:
    """How windows are cut and the glimpse locations credited."""

    seq_len: int = 16
    """Steps per window."""
    burn_in: int = 4
    """Leading steps of a window that only warm up the state."""
    reinforce_weight: float = 1.0
    """Weight of a glimpse network's REINFORCE loss against the imitation loss."""
    reinforce_gamma: float = 0.9
    """Discount of the imitation errors credited to a glimpse location."""

    def __post_init__(self) -> None:
        if self.seq_len < 2 or not 0 <= self.burn_in < self.seq_len:
            raise ConfigError(
                f"need seq_len >= 2 and 0 <= burn_in < seq_len, got {self.seq_len}, {self.burn_in}"
            )
        if not (self.reinforce_weight >= 0 and 0 <= self.reinforce_gamma <= 1):
            raise ConfigError(
                "need reinforce_weight >= 0 and reinforce_gamma in [0, 1], got "
                f"{self.reinforce_weight}, {self.reinforce_gamma}"
            )


def sequence_windows(n_rows: int, num_envs: int, seq_len: int) -> np.ndarray:
    """Row indices (K, seq_len) of every whole window of consecutive steps of each
    sub-environment, rows time-major (row ``t * num_envs + b``), env by env."""
    if num_envs < 1 or n_rows % num_envs:
        raise ValueError(f"{n_rows} rows are not whole steps of {num_envs} sub-environments")
    steps = n_rows // num_envs
    t0 = np.arange(0, steps - seq_len + 1, seq_len)
    envs = np.arange(num_envs)
    t = t0[None, :, None] + np.arange(seq_len)[None, None, :]
    return (t * num_envs + envs[:, None, None]).reshape(-1, seq_len)


def _loss_mask(starts: torch.Tensor, burn_in: int) -> torch.Tensor:
    """(L, n) float: steps past the burn-in, or at or after an episode start in the window."""
    steps = torch.arange(starts.shape[0], device=starts.device)[:, None]
    started = torch.cummax(starts.to(torch.int8), dim=0).values.bool()
    return ((steps >= burn_in) | started).float()


def _windows_loss(
    model: nn.Module,
    obs: torch.Tensor,
    labels: torch.Tensor,
    starts: torch.Tensor,
    fit: SequenceFit,
    glimpse: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(training loss, masked imitation MSE) of windows given time-major (L, n, ...)."""
    first = torch.zeros_like(starts)
    first[0] = True
    actions, _, info = model(obs, model.initial_state(obs.shape[1]), starts | first)
    err = ((actions - labels) ** 2).mean(-1)
    mask = _loss_mask(starts, fit.burn_in)
    mse = (err * mask).sum() / mask.sum().clamp_min(1.0)
    loss = mse
    if glimpse and fit.reinforce_weight > 0:
        done = torch.zeros_like(err)
        done[:-1] = starts[1:].float()
        no_bootstrap = torch.zeros_like(err[-1])
        rl, _ = glimpse_reinforce_loss(
            info["log_prob"], info["baseline"], -err.detach(), done, mask, no_bootstrap,
            fit.reinforce_gamma,
        )  # fmt: skip
        loss = loss + fit.reinforce_weight * rl
    return loss, mse.detach()


def train_sequence_regression(
    obs: np.ndarray,
    actions: np.ndarray,
    starts: np.ndarray,
    num_envs: int,
    model: nn.Module,
    config: BCConfig,
    fit: SequenceFit,
    *,
    device: torch.device | str = "cpu",
) -> tuple[nn.Module, BCHistory]:
    """Fit a copy of the recurrent ``model`` (observations (T, B, ...) -> actions (T, B, A))
    to the labels by windows (see the module docstring); a seeded split of the windows holds
    some out, training stops after ``patience`` epochs without a better validation loss, and
    the returned model (eval mode) holds the best epoch's weights; the history's split indices
    count windows. ``config.batch_size`` counts steps: each minibatch is ``batch_size //
    seq_len`` windows (at least one)."""
    obs_a, act_a = np.asarray(obs), np.asarray(actions, dtype=np.float32)
    windows = sequence_windows(len(obs_a), num_envs, fit.seq_len)
    if len(windows) < 2:
        raise ValueError(
            f"need at least 2 windows of {fit.seq_len} steps, got {len(windows)} from "
            f"{len(obs_a)} rows of {num_envs} sub-environments"
        )
    train_idx, val_idx = split_indices(len(windows), config.val_fraction, config.seed)
    _, gen = make_generators(config.seed)
    dev = torch.device(device)
    model = copy.deepcopy(model).to(dev)
    core = getattr(model, "core", None)
    glimpse = hasattr(core, "set_stochastic")
    reinforce = glimpse and not getattr(core, "backprop_location", False)
    if glimpse:
        core.generator = torch.Generator().manual_seed(int(config.seed))
    obs_t, act_t = torch.as_tensor(obs_a, device=dev), torch.as_tensor(act_a, device=dev)
    starts_t = torch.as_tensor(np.asarray(starts, dtype=np.bool_), device=dev)
    win = torch.as_tensor(windows, device=dev)

    def batch(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cols = rows.T
        return obs_t[cols], act_t[cols], starts_t[cols]

    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history = BCHistory(train_index=train_idx, val_index=val_idx)
    best_state = copy.deepcopy(model.state_dict())
    best, since_best = math.inf, 0
    per_batch = max(1, config.batch_size // fit.seq_len)
    train_w, val_w = win[torch.as_tensor(train_idx)], win[torch.as_tensor(val_idx)]
    for epoch in range(config.epochs):
        model.train()
        if glimpse:
            core.set_stochastic(True)
        order = torch.randperm(len(train_w), generator=gen).to(dev)
        total = 0.0
        for i in range(0, len(train_w), per_batch):
            loss, mse = _windows_loss(model, *batch(train_w[order[i : i + per_batch]]), fit,
                                      reinforce)  # fmt: skip
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(mse) * len(order[i : i + per_batch])
        history.train_loss.append(total / len(train_w))
        model.eval()
        if glimpse:
            core.set_stochastic(False)
        with torch.no_grad():
            val = sum(
                float(_windows_loss(model, *batch(val_w[i : i + per_batch]), fit, False)[1])
                * len(val_w[i : i + per_batch])
                for i in range(0, len(val_w), per_batch)
            ) / len(val_w)
        history.val_loss.append(val)
        if val < best - config.min_delta:
            best, since_best = val, 0
            history.best_epoch = epoch
            best_state = copy.deepcopy(model.state_dict())
        else:
            since_best += 1
            if since_best >= config.patience:
                history.stopped_early = True
                break
    model.load_state_dict(best_state)
    model.eval()
    if glimpse:
        core.set_stochastic(False)
        core.generator = None
    return model, history
