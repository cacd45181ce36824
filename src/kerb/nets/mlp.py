"""Multi-layer perceptrons and the encoder + core + head pieces the agents compose.

A network is ``encoder -> core -> head``: the encoder turns an observation batch (B, ...) into
features (B, F) (here an MLP over the flattened sensor vector; CNN and attention encoders plug in
the same way), the core transforms features (identity for feed-forward agents), and the head
produces what the algorithm needs: Q-values over tiles (:class:`QHead`), a bounded action
(:class:`ActorHead`) or Q(s, a) (:class:`CriticHead`). Every encoder and core exposes ``out_dim``,
the width of its features, so heads can be sized from it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "leaky_relu": nn.LeakyReLU,
}
"""Activation names accepted by :func:`build_mlp` and the configs."""


def activation_module(name: str) -> nn.Module:
    """A fresh activation module from its name in :data:`ACTIVATIONS`."""
    try:
        return ACTIVATIONS[name]()
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; choose one of {', '.join(ACTIVATIONS)}"
        ) from None


def build_mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    activation: str = "relu",
    output_activation: str | None = None,
) -> nn.Sequential:
    """``Linear -> activation`` for each width in ``hidden``, then ``Linear(out_dim)`` and the
    optional ``output_activation``. ``hidden=()`` gives a single linear layer."""
    if in_dim < 1 or out_dim < 1 or any(int(h) < 1 for h in hidden):
        raise ValueError(
            f"layer widths must be positive, got in={in_dim}, hidden={tuple(hidden)}, out={out_dim}"
        )
    layers: list[nn.Module] = []
    width = int(in_dim)
    for h in hidden:
        layers += [nn.Linear(width, int(h)), activation_module(activation)]
        width = int(h)
    layers.append(nn.Linear(width, int(out_dim)))
    if output_activation is not None:
        layers.append(activation_module(output_activation))
    return nn.Sequential(*layers)


def _init_last_layer(layer: nn.Linear, scale: float) -> None:
    """Shrink the initial weights of an output layer (outputs start near zero)."""
    with torch.no_grad():
        layer.weight.mul_(scale)
        layer.bias.mul_(scale)


class MLPEncoder(nn.Module):
    """Flattens observations (B, ...) and applies an MLP whose last hidden layer is the feature
    vector (B, ``out_dim``). ``hidden=()`` passes the flattened observation through."""

    def __init__(
        self, obs_shape: Sequence[int], hidden: Sequence[int], activation: str = "relu"
    ) -> None:
        super().__init__()
        self.obs_shape = tuple(int(d) for d in obs_shape)
        in_dim = math.prod(self.obs_shape)
        if hidden:
            self.net: nn.Module = build_mlp(
                in_dim, hidden[:-1], hidden[-1], activation, output_activation=activation
            )
            self.out_dim = int(hidden[-1])
        else:
            self.net = nn.Identity()
            self.out_dim = in_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.reshape(obs.shape[0], -1).float())


class QHead(nn.Module):
    """Q-values (B, ``num_actions``) from features (B, ``in_dim``)."""

    def __init__(self, in_dim: int, num_actions: int, hidden: Sequence[int] = ()) -> None:
        super().__init__()
        self.num_actions = int(num_actions)
        self.net = build_mlp(in_dim, hidden, num_actions)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


class ActorHead(nn.Module):
    """A squashed action u in (-1, 1)^A from features; :class:`Actor` maps it to the box."""

    def __init__(
        self, in_dim: int, action_dim: int, hidden: Sequence[int] = (), init_scale: float = 0.1
    ) -> None:
        super().__init__()
        self.net = build_mlp(in_dim, hidden, action_dim)
        _init_last_layer(self.net[-1], init_scale)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(features))


class CriticHead(nn.Module):
    """Q(s, a) (B,) from state features (B, ``in_dim``) and actions (B, ``action_dim``),
    concatenated and passed through an MLP."""

    def __init__(
        self, in_dim: int, action_dim: int, hidden: Sequence[int], activation: str = "relu"
    ) -> None:
        super().__init__()
        self.net = build_mlp(in_dim + action_dim, hidden, 1, activation)

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([features, action], dim=-1)).squeeze(-1)


class QNetwork(nn.Module):
    """``encoder -> core -> QHead``: observations (B, ...) to Q-values (B, num_actions)."""

    def __init__(self, encoder: nn.Module, head: QHead, core: nn.Module | None = None) -> None:
        super().__init__()
        self.encoder = encoder
        self.core = core if core is not None else nn.Identity()
        self.head = head

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.core(self.encoder(obs)))


class Actor(nn.Module):
    """``encoder -> core -> ActorHead``, then the affine map of (-1, 1) onto the action box
    [``action_low``, ``action_high``]: observations (B, ...) to actions (B, A) inside the box."""

    def __init__(
        self,
        encoder: nn.Module,
        head: ActorHead,
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
        core: nn.Module | None = None,
    ) -> None:
        super().__init__()
        low = torch.as_tensor(np.asarray(action_low, dtype=np.float32))
        high = torch.as_tensor(np.asarray(action_high, dtype=np.float32))
        if low.shape != high.shape or low.ndim != 1 or not bool(torch.all(high > low)):
            raise ValueError(f"need 1-d action bounds with high > low, got {low} and {high}")
        self.encoder = encoder
        self.core = core if core is not None else nn.Identity()
        self.head = head
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        u = self.head(self.core(self.encoder(obs)))
        return self.action_bias + self.action_scale * u


class Critic(nn.Module):
    """``encoder -> core -> CriticHead``: Q(s, a) (B,) for observations (B, ...) and actions
    (B, A) in the env's units."""

    def __init__(self, encoder: nn.Module, head: CriticHead, core: nn.Module | None = None) -> None:
        super().__init__()
        self.encoder = encoder
        self.core = core if core is not None else nn.Identity()
        self.head = head

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.head(self.core(self.encoder(obs)), action)


def mlp_q_network(
    obs_shape: Sequence[int], num_actions: int, hidden: Sequence[int], activation: str = "relu"
) -> QNetwork:
    """The default DQN network: an MLP encoder over ``hidden`` and a linear Q head."""
    encoder = MLPEncoder(obs_shape, hidden, activation)
    return QNetwork(encoder, QHead(encoder.out_dim, num_actions))


def mlp_actor(
    obs_shape: Sequence[int],
    action_low: np.ndarray,
    action_high: np.ndarray,
    hidden: Sequence[int],
    activation: str = "relu",
) -> Actor:
    """The default DDAC actor: an MLP encoder over ``hidden`` and a linear tanh head."""
    encoder = MLPEncoder(obs_shape, hidden, activation)
    head = ActorHead(encoder.out_dim, len(action_low))
    return Actor(encoder, head, action_low, action_high)


def mlp_critic(
    obs_shape: Sequence[int], action_dim: int, hidden: Sequence[int], activation: str = "relu"
) -> Critic:
    """The default DDAC critic: observation and action concatenated at the input of an MLP
    (TD3's layout; the encoder only flattens)."""
    encoder = MLPEncoder(obs_shape, ())
    return Critic(encoder, CriticHead(encoder.out_dim, action_dim, hidden, activation))
