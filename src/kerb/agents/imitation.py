"""Apprenticeship learning from the P-controller: behaviour cloning and DAgger's pieces.

The paper's apprenticeship scheme lets a demonstrator drive while a regression network learns
to map observations to its actions, then hands control over gradually: at each round the
demonstrator acts with probability epsilon and the network otherwise, epsilon falling from 1
to 0, and the network is refit on everything the demonstrator labelled so far. That is DAgger
(Ross et al., 2011) with a beta schedule. This module holds its building blocks as pure
functions and small classes:

* :func:`train_regression`: the regression network (an MLP with a tanh output mapped onto the
  action box), fit by MSE with a seeded train/validation split and early stopping.
* :class:`MixingSchedule`: epsilon per round, linear or exponential, ending at exactly 0.
* :func:`mixed_actions`: per sub-environment, the expert's action with probability epsilon.
* :class:`DAggerAggregate`: the growing set of (observation, expert label) pairs.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from kerb.agents.common import module_device, seeded_init
from kerb.errors import ConfigError
from kerb.nets.mlp import mlp_actor
from kerb.rng import make_generators

# --- the regression network -----------------------------------------------------------------


@dataclass(frozen=True)
class BCConfig:
    """Hyper-parameters of :func:`train_regression`."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the MLP."""
    lr: float = 1e-3
    """AdamW learning rate."""
    batch_size: int = 256
    """Minibatch size [samples]."""
    epochs: int = 200
    """Most passes over the training split."""
    val_fraction: float = 0.1
    """Share of the samples (or of the episodes, when split by episode) held out, in (0, 1)."""
    patience: int = 10
    """Stop after this many epochs without a better validation loss."""
    seed: int = 0
    """Seeds the split, the initial weights and the minibatch order."""
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay (per unit learning rate)."""
    min_delta: float = 0.0
    """A validation loss counts as better when it is below the best by more than this."""

    def __post_init__(self) -> None:
        if any(int(h) < 1 for h in self.hidden):
            raise ConfigError(f"hidden widths must be >= 1, got {self.hidden}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.patience < 1:
            raise ConfigError(f"patience must be >= 1, got {self.patience}")
        if not self.weight_decay >= 0.0:
            raise ConfigError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not self.min_delta >= 0.0:
            raise ConfigError(f"min_delta must be >= 0, got {self.min_delta}")


@dataclass
class BCHistory:
    """How a :func:`train_regression` fit went."""

    train_loss: list[float] = field(default_factory=list)
    """Mean minibatch MSE of each epoch [action units^2]."""
    val_loss: list[float] = field(default_factory=list)
    """MSE on the validation split after each epoch [action units^2]."""
    best_epoch: int = -1
    """0-based epoch whose weights the returned model holds."""
    stopped_early: bool = False
    """True when patience ran out before ``epochs``."""
    train_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """Sample indices (N_train,) of the training split."""
    val_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """Sample indices (N_val,) of the validation split."""

    @property
    def best_val_loss(self) -> float:
        return self.val_loss[self.best_epoch]

    @property
    def epochs_run(self) -> int:
        return len(self.val_loss)


def split_indices(
    num_samples: int,
    val_fraction: float,
    seed: int,
    episode_starts: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded (train, validation) sample indices, each sorted.

    Without ``episode_starts`` samples are drawn one by one: round(val_fraction N) of them
    (at least 1) are held out. With ``episode_starts`` (N,) bool, whole episodes are held out
    (round(val_fraction E), at least 1), so consecutive, nearly equal steps never straddle the
    split. Both splits are non-empty or ValueError.
    """
    rng = np.random.default_rng(int(seed))
    if episode_starts is None:
        if num_samples < 2:
            raise ValueError(f"need at least 2 samples to split, got {num_samples}")
        n_val = min(max(1, round(val_fraction * num_samples)), num_samples - 1)
        val = np.sort(rng.permutation(num_samples)[:n_val])
    else:
        starts = np.asarray(episode_starts, dtype=bool)
        if starts.shape != (num_samples,) or (num_samples and not starts[0]):
            raise ValueError(
                f"episode_starts must be (N,) = ({num_samples},) bool with a start at step 0"
            )
        episode = np.cumsum(starts) - 1
        n_ep = int(starts.sum())
        if n_ep < 2:
            raise ValueError(f"need at least 2 episodes to split by episode, got {n_ep}")
        n_val = min(max(1, round(val_fraction * n_ep)), n_ep - 1)
        held = rng.permutation(n_ep)[:n_val]
        val = np.flatnonzero(np.isin(episode, held))
    train = np.setdiff1d(np.arange(num_samples), val)
    return train.astype(np.int64), val.astype(np.int64)


def _mse(model: nn.Module, obs: torch.Tensor, target: torch.Tensor, batch: int) -> float:
    """Mean squared error over all elements, evaluated in chunks without gradients."""
    total = 0.0
    with torch.no_grad():
        for i in range(0, obs.shape[0], batch):
            diff = model(obs[i : i + batch]) - target[i : i + batch]
            total += float(diff.square().sum())
    return total / float(target.numel())


def train_regression(
    obs: np.ndarray,
    actions: np.ndarray,
    config: BCConfig,
    action_low: np.ndarray,
    action_high: np.ndarray,
    *,
    episode_starts: np.ndarray | None = None,
    device: torch.device | str = "cpu",
    init_model: nn.Module | None = None,
) -> tuple[nn.Module, BCHistory]:
    """Fit the regression network observations (N, *obs_shape) -> actions (N, A) by MSE.

    The network is :func:`kerb.nets.mlp.mlp_actor` (MLP, tanh output mapped onto
    [``action_low``, ``action_high``] (A,)), so its actions always lie in the env's box, or a
    copy of ``init_model`` (any network to that box, trained from its weights). A
    seeded split (:func:`split_indices`, by episode when ``episode_starts`` is given) holds
    out a validation set; training stops when the validation loss has not improved for
    ``patience`` epochs, and the returned model (in eval mode) holds the best epoch's weights.
    The model and the data live on ``device``; the minibatch order is drawn on the CPU, so a
    seed gives the same order on every device.
    """
    obs_a = np.asarray(obs)
    act_a = np.asarray(actions, dtype=np.float32)
    low = np.asarray(action_low, dtype=np.float32).reshape(-1)
    high = np.asarray(action_high, dtype=np.float32).reshape(-1)
    n = obs_a.shape[0] if obs_a.ndim else 0
    if obs_a.ndim < 2 or act_a.shape != (n, low.shape[0]):
        raise ValueError(
            f"need obs (N, ...) and actions (N, {low.shape[0]}), got {obs_a.shape} and "
            f"{act_a.shape}"
        )
    if not (np.all(np.isfinite(obs_a)) and np.all(np.isfinite(act_a))):
        raise ValueError("obs and actions must be finite")
    if np.any(act_a < low) or np.any(act_a > high):
        raise ValueError(f"actions must lie in the box [{low.tolist()}, {high.tolist()}]")
    train_idx, val_idx = split_indices(n, config.val_fraction, config.seed, episode_starts)
    _, gen = make_generators(config.seed)
    dev = torch.device(device)
    if init_model is None:
        with seeded_init(config.seed):
            model = mlp_actor(obs_a.shape[1:], low, high, config.hidden)
    else:
        model = copy.deepcopy(init_model)
    model.to(dev)
    obs_t = torch.as_tensor(obs_a, device=dev)
    act_t = torch.as_tensor(act_a, device=dev)
    tr, va = torch.as_tensor(train_idx, device=dev), torch.as_tensor(val_idx, device=dev)
    x_train, y_train = obs_t[tr], act_t[tr]
    x_val, y_val = obs_t[va], act_t[va]
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history = BCHistory(train_index=train_idx, val_index=val_idx)
    best_state = copy.deepcopy(model.state_dict())
    best = math.inf
    since_best = 0
    n_train = x_train.shape[0]
    for epoch in range(config.epochs):
        model.train()
        order = torch.randperm(n_train, generator=gen).to(dev)
        total = 0.0
        for i in range(0, n_train, config.batch_size):
            idx = order[i : i + config.batch_size]
            loss = (model(x_train[idx]) - y_train[idx]).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * idx.shape[0]
        model.eval()
        history.train_loss.append(total / n_train)
        val = _mse(model, x_val, y_val, max(config.batch_size, 4096))
        history.val_loss.append(val)
        if val < best - config.min_delta:
            best = val
            history.best_epoch = epoch
            best_state = copy.deepcopy(model.state_dict())
            since_best = 0
        else:
            since_best += 1
            if since_best >= config.patience:
                history.stopped_early = epoch + 1 < config.epochs
                break
    model.load_state_dict(best_state)
    model.eval()
    return model, history


def predict_actions(model: nn.Module, obs: np.ndarray) -> np.ndarray:
    """The network's actions (B, A) float32 for observations (B, *obs_shape), no gradients (the
    observations go to the model's device, the actions come back to the host)."""
    device = module_device(model)
    with torch.no_grad():
        out = model(torch.as_tensor(np.asarray(obs), device=device))
        return out.cpu().numpy().astype(np.float32)


# --- who acts: the supervision schedule -----------------------------------------------------


@dataclass(frozen=True)
class MixingSchedule:
    """Epsilon, the probability that the expert acts, per DAgger round 0..``rounds`` - 1.

    ``"linear"``: ``1 - i / (rounds - 1)``. ``"exponential"``: ``decay ** i`` with its floor
    ``decay ** (rounds - 1)`` subtracted and rescaled, ``(decay ** i - f) / (1 - f)``, so it
    starts at 1, falls by a constant ratio of the distance to the floor, and is exactly 0 at
    the last round. Rounds past the last give 0.
    """

    rounds: int
    """Number of rounds (>= 2): epsilon is 1 at round 0 and 0 at round ``rounds - 1``."""
    kind: str = "linear"
    """``"linear"`` or ``"exponential"``."""
    decay: float = 0.5
    """Per-round factor of the exponential schedule, in (0, 1)."""

    def __post_init__(self) -> None:
        if int(self.rounds) != self.rounds or self.rounds < 2:
            raise ConfigError(f"rounds must be an integer >= 2, got {self.rounds}")
        if self.kind not in ("linear", "exponential"):
            raise ConfigError(f"kind must be 'linear' or 'exponential', got {self.kind!r}")
        if not 0.0 < self.decay < 1.0:
            raise ConfigError(f"decay must be in (0, 1), got {self.decay}")

    def __call__(self, round_index: int) -> float:
        if round_index < 0:
            raise ValueError(f"round index must be >= 0, got {round_index}")
        last = self.rounds - 1
        if round_index >= last:
            return 0.0
        if self.kind == "linear":
            return 1.0 - round_index / last
        floor = self.decay**last
        return (self.decay**round_index - floor) / (1.0 - floor)

    def values(self) -> np.ndarray:
        """Epsilon of every round (rounds,)."""
        return np.array([self(i) for i in range(self.rounds)])


def mixed_actions(
    expert_actions: np.ndarray,
    model_actions: np.ndarray,
    epsilon: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """(actions (B, A), expert_used (B,) bool): each sub-environment's row is the expert's
    with probability ``epsilon``, independently, else the model's."""
    e = np.asarray(expert_actions)
    m = np.asarray(model_actions)
    if e.shape != m.shape or e.ndim != 2:
        raise ValueError(
            f"expert and model actions must both be (B, A), got {e.shape} and {m.shape}"
        )
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    used = rng.random(e.shape[0]) < epsilon
    return np.where(used[:, None], e, m), used


# --- the aggregated dataset -----------------------------------------------------------------


class DAggerAggregate:
    """Every (observation, expert label) pair seen so far, with the round it came from.

    Storage grows by doubling, so appending one vector step at a time is amortised O(B).
    """

    def __init__(
        self, obs_shape: tuple[int, ...], action_dim: int, obs_dtype: np.dtype | type = np.float32
    ) -> None:
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.action_dim = int(action_dim)
        self._obs = np.zeros((16, *self.obs_shape), dtype=obs_dtype)
        self._labels = np.zeros((16, self.action_dim), dtype=np.float32)
        self._rounds = np.zeros(16, dtype=np.int64)
        self._starts = np.zeros(16, dtype=np.bool_)
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def append(
        self,
        obs: np.ndarray,
        labels: np.ndarray,
        round_index: int = 0,
        starts: np.ndarray | None = None,
    ) -> None:
        """Add observations (B, *obs_shape) with the expert's actions (B, A) on them;
        ``starts`` (B,) bool marks observations that begin an episode (default: none)."""
        o = np.asarray(obs)
        a = np.asarray(labels, dtype=np.float32)
        b = o.shape[0] if o.ndim else -1
        if o.shape[1:] != self.obs_shape or a.shape != (b, self.action_dim):
            raise ValueError(
                f"need obs (B, {', '.join(map(str, self.obs_shape))}) and labels "
                f"(B, {self.action_dim}), got {o.shape} and {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError("expert labels must be finite")
        need = self._size + b
        if need > self._obs.shape[0]:
            cap = max(need, 2 * self._obs.shape[0])
            self._obs = _grow(self._obs, cap)
            self._labels = _grow(self._labels, cap)
            self._rounds = _grow(self._rounds, cap)
            self._starts = _grow(self._starts, cap)
        self._obs[self._size : need] = o
        self._labels[self._size : need] = a
        self._rounds[self._size : need] = int(round_index)
        self._starts[self._size : need] = False if starts is None else np.asarray(starts, bool)
        self._size = need

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (observations (N, *obs_shape), labels (N, A) float32)."""
        return self._obs[: self._size].copy(), self._labels[: self._size].copy()

    @property
    def rounds(self) -> np.ndarray:
        """The round (N,) int64 each pair was added in (a copy)."""
        return self._rounds[: self._size].copy()

    @property
    def starts(self) -> np.ndarray:
        """Which observations (N,) bool begin an episode (a copy)."""
        return self._starts[: self._size].copy()


def _grow(arr: np.ndarray, capacity: int) -> np.ndarray:
    out = np.zeros((capacity, *arr.shape[1:]), dtype=arr.dtype)
    out[: arr.shape[0]] = arr
    return out
