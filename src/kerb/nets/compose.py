"""Network compositions by name: ``kerb train ... net=NAME`` picks encoder + core.

Feed-forward (an encoder whose features go straight to the head):

- ``mlp``: an MLP over the flattened observation (sensor vector or image).
- ``fusion``: every sensor group (rangefinders, opponents, car state) through its own branch
  (1-D CNN for arrays, MLP for scalars), fused into one vector (:class:`SensorFusion`).
- ``cnn``: the 2-D CNN over the egocentric image (pixel envs); on a sensor vector, the same as
  ``fusion`` (its arrays go through 1-D CNNs).

Recurrent (an encoder, then a core that carries a state across steps):

- ``lstm`` / ``gru``: the ``mlp`` encoder (``cnn`` on images), then an LSTM or GRU (DRQN).
- ``soft_attention``: DARQN's soft attention over a feature map conditioned on the LSTM state:
  the CNN map of the image, or on a sensor vector the embeddings of the sensor groups.
- ``glimpse``: RAM's glimpse network on images: the CNN only sees the glimpse patches, a
  location network trained with REINFORCE picks where the next glimpse goes.

Whole networks of a composition: :func:`build_q_network` (Q-values over action tiles),
:func:`build_actor` (a bounded action) and :func:`build_critic` (Q(s, a)); for a recurrent
composition they are :class:`RecurrentQNetwork`, :class:`RecurrentActor` and
:class:`RecurrentCritic` over time-major sequences, each with its own encoder and core.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from kerb.envs.observations import PRESETS, ObservationSpec
from kerb.errors import ConfigError
from kerb.nets.attention import GlimpseCore, SoftAttentionCore
from kerb.nets.cnn import ImageCNN
from kerb.nets.fusion import SensorFusion, sensor_groups
from kerb.nets.mlp import (
    Actor,
    ActorHead,
    Critic,
    CriticHead,
    MLPEncoder,
    QHead,
    QNetwork,
    activation_module,
    mlp_actor,
    mlp_critic,
    mlp_q_network,
)
from kerb.nets.recurrent import RecurrentCore, SequenceEncoder

FEEDFORWARD_NETS = ("mlp", "fusion", "cnn")
RECURRENT_NETS = ("lstm", "gru", "soft_attention", "glimpse")
NETS = FEEDFORWARD_NETS + RECURRENT_NETS
DASHBOARD_CHANNELS = 16
"""Channels of the dashboard embedding a ``soft_attention`` map carries at every position."""


GLIMPSE_LEARNING: tuple[str, ...] = ("reinforce", "backprop")
"""How a glimpse location network can learn (``NetSpec.glimpse_learn``)."""


@dataclass(frozen=True)
class NetSpec:
    """What a composition needs besides the observation shape."""

    name: str = "mlp"
    """One of :data:`NETS`."""
    hidden: tuple[int, ...] = (128, 128)
    """Encoder widths: MLP hidden layers; the last one is the feature width of every encoder."""
    activation: str = "relu"
    """Hidden activation."""
    obs_keys: str | tuple[str, ...] = "auto"
    """The layout of a sensor-vector observation, for ``fusion`` and ``soft_attention``: a
    preset name or SCR sensor names (the env's ``obs_keys``); ``auto`` when no layout is known,
    which those nets refuse: the layout is never guessed from the vector's length."""
    rnn_hidden: int = 128
    """Width of the recurrent state h (an LSTM's state holds h and c)."""
    glimpse_patch: int = 8
    """Side of the finest glimpse patch [px]."""
    glimpse_scales: int = 3
    """Patches per glimpse, each twice the side of the previous one."""
    glimpse_loc_std: float = 0.15
    """Standard deviation of the location policy (in image half-widths)."""
    glimpse_start: tuple[float, ...] = (0.0, 0.0)
    """Where the first glimpse of an episode looks, (x, y) in (-1, 1) (0: the centre)."""
    glimpse_dashboard: int = 0
    """Bottom rows of the image a glimpse core reads whole at every step (0: none; 6: the
    speed bar of kerb/LaneKeepingPixels-v0)."""
    glimpse_learn: str = "reinforce"
    """How the glimpse location network learns: ``reinforce`` (RAM's REINFORCE, which the
    agent's loss adds) or ``backprop`` (the main loss's gradient through the retina's bilinear
    sampling, as a spatial transformer; DAgger's refit)."""
    attention_coords: bool = True
    """``soft_attention`` on images: give every feature vector of the map its (x, y) position
    in [-1, 1] as two more channels, so the attended context says where it looked (the
    weighted sum over positions otherwise keeps only what)."""
    attention_dashboard: int = 0
    """``soft_attention`` on images: bottom rows of the image read whole at every step (0:
    none; 6: the speed bar of kerb/LaneKeepingPixels-v0), their column means embedded in
    :data:`DASHBOARD_CHANNELS` channels added to every position of the map, so the attended
    context carries them exactly whatever the weights."""

    def __post_init__(self) -> None:
        if self.name not in NETS:
            raise ConfigError(f"unknown net {self.name!r}; choose one of {', '.join(NETS)}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"hidden needs at least one positive width, got {self.hidden}")
        if self.rnn_hidden < 1 or self.glimpse_patch < 1 or self.glimpse_scales < 1:
            raise ConfigError("rnn_hidden, glimpse_patch and glimpse_scales must be positive")
        if not self.glimpse_loc_std > 0:
            raise ConfigError(f"glimpse_loc_std must be > 0, got {self.glimpse_loc_std}")
        start = tuple(self.glimpse_start)
        if len(start) != 2 or not all(-1.0 < float(v) < 1.0 for v in start):
            raise ConfigError(f"glimpse_start must be [x, y] inside (-1, 1), got {list(start)}")
        if self.glimpse_dashboard < 0:
            raise ConfigError(f"glimpse_dashboard must be >= 0 rows, got {self.glimpse_dashboard}")
        if self.attention_dashboard < 0:
            raise ConfigError(
                f"attention_dashboard must be >= 0 rows, got {self.attention_dashboard}"
            )
        if self.glimpse_learn not in GLIMPSE_LEARNING:
            raise ConfigError(
                f"glimpse_learn must be one of {', '.join(GLIMPSE_LEARNING)}, "
                f"got {self.glimpse_learn!r}"
            )

    @property
    def recurrent(self) -> bool:
        return self.name in RECURRENT_NETS


def is_image(obs_shape: Sequence[int]) -> bool:
    """True for (H, W, C) image observations, False for sensor vectors."""
    return len(obs_shape) == 3


def observation_keys(spec: NetSpec, obs_size: int) -> str | tuple[str, ...]:
    """The SCR sensor keys of a sensor vector of ``obs_size`` values (``NetSpec.obs_keys``,
    checked against the size); ConfigError when the layout is not given."""
    if spec.obs_keys == "auto":
        raise ConfigError(
            f"net={spec.name} reads the observation's sensor groups, so it needs their layout: "
            "set obs_keys= to the env's (kerb train does it from the env)"
        )
    keys: str | tuple[str, ...] = spec.obs_keys
    if isinstance(keys, str) and keys not in PRESETS:
        keys = tuple(k.strip() for k in keys.split(",") if k.strip())
    size = ObservationSpec.from_keys(keys).size
    if size != obs_size:
        raise ConfigError(f"obs_keys={spec.obs_keys!r} give {size} values, the env {obs_size}")
    return keys


class _ImageFeatures(nn.Module):
    """An :class:`ImageCNN` then a linear layer to ``width`` features."""

    def __init__(self, image_shape: Sequence[int], width: int, activation: str) -> None:
        super().__init__()
        self.cnn = ImageCNN(image_shape, activation=activation)
        self.proj = nn.Sequential(nn.Linear(self.cnn.out_dim, width), activation_module(activation))
        self.out_dim = int(width)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.proj(self.cnn(obs))


class _ImageMap(nn.Module):
    """The CNN feature map (B, C', H' * W') of images (B, H, W, C); with ``coords`` every
    position also holds its (x, y) in [-1, 1] (two more channels, x the column); with
    ``dashboard`` > 0 rows, every position also holds the embedding of those bottom rows'
    column means (:data:`DASHBOARD_CHANNELS` more channels, the same at every position: a
    softmax-weighted sum over positions passes them through unchanged)."""

    def __init__(
        self,
        image_shape: Sequence[int],
        activation: str,
        coords: bool = False,
        dashboard: int = 0,
    ) -> None:
        super().__init__()
        height, width = int(image_shape[0]), int(image_shape[1])
        if not 0 <= int(dashboard) <= height:
            raise ConfigError(
                f"attention_dashboard={dashboard} rows, but the image is {height} rows high"
            )
        self.cnn = ImageCNN(image_shape, activation=activation)
        c, h, w = self.cnn.map_shape
        self.coords = bool(coords)
        self.dashboard_rows = int(dashboard)
        self.dashboard = (
            nn.Sequential(nn.Linear(width, DASHBOARD_CHANNELS), activation_module(activation))
            if self.dashboard_rows
            else None
        )
        extra = (2 if self.coords else 0) + (DASHBOARD_CHANNELS if self.dashboard_rows else 0)
        self.channels, self.positions = c + extra, h * w
        self.out_dim = self.channels * h * w
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs, ys]).reshape(1, 2, h * w), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        maps = self.cnn.feature_map(obs).flatten(2)
        parts = [maps]
        if self.coords:
            parts.append(self.grid.expand(maps.shape[0], -1, -1))
        if self.dashboard is not None:
            rows = obs[:, -self.dashboard_rows :].float()
            if obs.dtype == torch.uint8:
                rows = rows / 255.0
            panel = self.dashboard(rows.mean(dim=(1, 3)))  # (B, DASHBOARD_CHANNELS)
            parts.append(panel.unsqueeze(-1).expand(-1, -1, self.positions))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


class _GroupTokens(nn.Module):
    """The sensor-group embeddings of :class:`SensorFusion` as a map (B, embed, groups)."""

    def __init__(self, fusion: SensorFusion) -> None:
        super().__init__()
        # The attention stage replaces the fusion layer: only the branch embeddings are used.
        fusion.fuse = nn.Identity()
        self.fusion = fusion
        self.channels, self.positions = fusion.embed_dim, len(fusion.branch_names)
        self.out_dim = self.channels * self.positions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.fusion.embeddings(obs).transpose(1, 2)


def _fusion(spec: NetSpec, obs_size: int) -> SensorFusion:
    groups = sensor_groups(observation_keys(spec, obs_size))
    return SensorFusion(obs_size, groups, out_dim=spec.hidden[-1], activation=spec.activation)


def build_encoder(spec: NetSpec, obs_shape: Sequence[int]) -> nn.Module:
    """The feed-forward encoder of ``spec`` (also the per-step encoder of ``lstm``/``gru``):
    observations (B, *obs_shape) to features (B, ``out_dim``)."""
    shape = tuple(int(d) for d in obs_shape)
    name = spec.name
    if name in ("lstm", "gru"):
        name = "cnn" if is_image(shape) else "mlp"
    if name == "mlp":
        return MLPEncoder(shape, spec.hidden, spec.activation)
    if is_image(shape):
        if name == "fusion":
            raise ConfigError("net=fusion needs a sensor-vector observation; use net=cnn on images")
        return _ImageFeatures(shape, spec.hidden[-1], spec.activation)
    if len(shape) != 1:
        raise ConfigError(f"net={spec.name} needs a sensor vector or an image, got shape {shape}")
    return _fusion(spec, shape[0])


def build_recurrent(spec: NetSpec, obs_shape: Sequence[int]) -> tuple[nn.Module, nn.Module]:
    """(sequence encoder, core) of a recurrent ``spec``: the encoder maps (T, B, *obs_shape) to
    what the core reads, the core follows the contract of :mod:`kerb.nets.recurrent`."""
    shape = tuple(int(d) for d in obs_shape)
    if spec.name in ("lstm", "gru"):
        enc = build_encoder(spec, shape)
        return SequenceEncoder(enc), RecurrentCore(enc.out_dim, spec.rnn_hidden, spec.name)
    if spec.name == "soft_attention":
        if is_image(shape):
            mapper: _ImageMap | _GroupTokens = _ImageMap(
                shape, spec.activation, spec.attention_coords, spec.attention_dashboard
            )
        else:
            mapper = _GroupTokens(_fusion(spec, shape[0]))
        core = SoftAttentionCore(mapper.channels, mapper.positions, spec.rnn_hidden)
        return SequenceEncoder(mapper), core
    if spec.name == "glimpse":
        if not is_image(shape):
            raise ConfigError("net=glimpse needs an image observation (kerb/LaneKeepingPixels-v0)")
        if spec.glimpse_dashboard > shape[0]:
            raise ConfigError(
                f"glimpse_dashboard={spec.glimpse_dashboard} rows, but the image is {shape[0]} "
                "rows high"
            )
        core = GlimpseCore(
            shape,
            patch=spec.glimpse_patch,
            scales=spec.glimpse_scales,
            glimpse_dim=spec.hidden[-1],
            hidden=spec.rnn_hidden,
            loc_std=spec.glimpse_loc_std,
            start=spec.glimpse_start,
            dashboard=spec.glimpse_dashboard,
            backprop_location=spec.glimpse_learn == "backprop",
        )
        return nn.Identity(), core
    raise ValueError(f"net={spec.name} is feed-forward; use build_encoder")


class _RecurrentStack(nn.Module):
    """``encoder -> core -> head`` over time-major sequences; the state is the core's."""

    def __init__(self, encoder: nn.Module, core: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.core = core
        self.head = head

    @property
    def state_size(self) -> int:
        """Width S of the core's state (B, S)."""
        return int(self.core.state_size)

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """The zero state (B, S)."""
        return self.core.initial_state(batch_size)


class RecurrentQNetwork(_RecurrentStack):
    """``encoder -> core -> Q head`` over time-major sequences: observations (T, B, ...) to
    Q-values (T, B, num_actions), the final state and the core's per-step info."""

    def forward(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        starts: torch.Tensor | None,
        **core_kwargs: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """``core_kwargs`` go to the core (the replayed ``locations`` of a glimpse core)."""
        y, state, info = self.core(self.encoder(obs), state, starts, **core_kwargs)
        return self.head(y), state, info

    def step_from(self, obs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Q-values (N, num_actions) of single observations (N, ...) each read from its own
        state (N, state_size), with no episode start in between."""
        q, _, _ = self.forward(obs.unsqueeze(0), states, None)
        return q[0]


class RecurrentActor(_RecurrentStack):
    """``sequence encoder -> core -> ActorHead``, then the affine map of (-1, 1) onto the action
    box [``action_low``, ``action_high``]: observations (T, B, ...) to actions (T, B, A)."""

    def __init__(
        self,
        encoder: nn.Module,
        core: nn.Module,
        head: ActorHead,
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
    ) -> None:
        super().__init__(encoder, core, head)
        low = torch.as_tensor(np.asarray(action_low, dtype=np.float32))
        high = torch.as_tensor(np.asarray(action_high, dtype=np.float32))
        if low.shape != high.shape or low.ndim != 1 or not bool(torch.all(high > low)):
            raise ValueError(f"need 1-d action bounds with high > low, got {low} and {high}")
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def forward(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        starts: torch.Tensor | None,
        **core_kwargs: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Actions (T, B, A) in the box, the final state (B, S) and the core's per-step info
        (``"states"`` (T, B, S): the state after each step) of observations (T, B, ...) from
        ``state`` (B, S), resetting it where ``starts`` (T, B) bool is true; ``core_kwargs``
        go to the core (the replayed ``locations`` of a glimpse core)."""
        y, state, info = self.core(self.encoder(obs), state, starts, **core_kwargs)
        return self.action_bias + self.action_scale * self.head(y), state, info

    def step_from(self, obs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Actions (N, A) of single observations (N, ...) each read from its own state (N, S),
        with no episode start in between."""
        actions, _, _ = self.forward(obs.unsqueeze(0), states, None)
        return actions[0]


class RecurrentCritic(_RecurrentStack):
    """``sequence encoder -> core`` over observations, then a :class:`CriticHead` over the
    core's output h_t (T, B, F) and the action a_t (T, B, A): Q (T, B). The state summarises
    the observations only; the action enters at the head."""

    def features(
        self,
        obs: torch.Tensor,
        state: torch.Tensor,
        starts: torch.Tensor | None,
        **core_kwargs: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """The core's outputs h (T, B, F), final state (B, S) and info (``"states"``
        (T, B, S)) of observations (T, B, ...), resetting where ``starts`` (T, B) is true."""
        return self.core(self.encoder(obs), state, starts, **core_kwargs)

    def forward(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        state: torch.Tensor,
        starts: torch.Tensor | None,
        **core_kwargs: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Q (T, B) of observations (T, B, ...) and actions (T, B, A) in env units, the final
        state (B, S) and the core's per-step info."""
        h, state, info = self.features(obs, state, starts, **core_kwargs)
        return self.head(h, actions), state, info

    def step_from(
        self, obs: torch.Tensor, actions: torch.Tensor, states: torch.Tensor
    ) -> torch.Tensor:
        """Q (N,) of single observations (N, ...) and actions (N, A), each observation read
        from its own state (N, S) with no episode start in between."""
        q, _, _ = self.forward(obs.unsqueeze(0), actions.unsqueeze(0), states, None)
        return q[0]


def build_q_network(
    spec: NetSpec, obs_shape: Sequence[int], num_actions: int
) -> QNetwork | RecurrentQNetwork:
    """Q-values over ``num_actions`` tiles: encoder (and core) of ``spec`` and a linear Q head
    (``mlp``: :func:`~kerb.nets.mlp.mlp_q_network`)."""
    if spec.recurrent:
        encoder, core = build_recurrent(spec, obs_shape)
        return RecurrentQNetwork(encoder, core, QHead(core.out_dim, num_actions))
    if spec.name == "mlp":
        return mlp_q_network(obs_shape, num_actions, spec.hidden, spec.activation)
    encoder = build_encoder(spec, obs_shape)
    return QNetwork(encoder, QHead(encoder.out_dim, num_actions))


def build_actor(
    spec: NetSpec, obs_shape: Sequence[int], low: np.ndarray, high: np.ndarray
) -> Actor | RecurrentActor:
    """An action in the box [``low``, ``high``] (A,): encoder (and core) of ``spec`` and a tanh
    head (``mlp``: TD3's actor, :func:`~kerb.nets.mlp.mlp_actor`)."""
    if spec.recurrent:
        encoder, core = build_recurrent(spec, obs_shape)
        return RecurrentActor(encoder, core, ActorHead(core.out_dim, len(low)), low, high)
    if spec.name == "mlp":
        return mlp_actor(obs_shape, low, high, spec.hidden, spec.activation)
    encoder = build_encoder(spec, obs_shape)
    return Actor(encoder, ActorHead(encoder.out_dim, len(low)), low, high)


def build_critic(
    spec: NetSpec, obs_shape: Sequence[int], action_dim: int
) -> Critic | RecurrentCritic:
    """Q(s, a): the features of ``spec``'s encoder (and core) and the action into an MLP head
    over ``spec.hidden`` (``mlp``: TD3's layout, [observation, action] into that MLP,
    :func:`~kerb.nets.mlp.mlp_critic`)."""
    if spec.recurrent:
        encoder, core = build_recurrent(spec, obs_shape)
        return RecurrentCritic(
            encoder, core, CriticHead(core.out_dim, action_dim, spec.hidden, spec.activation)
        )
    if spec.name == "mlp":
        return mlp_critic(obs_shape, action_dim, spec.hidden, spec.activation)
    encoder = build_encoder(spec, obs_shape)
    return Critic(encoder, CriticHead(encoder.out_dim, action_dim, spec.hidden, spec.activation))


class RecurrentPolicy(nn.Module):
    """One decision of a recurrent network, for profiling and export: observations (B, ...) and
    the state (B, S) to outputs (B, ...) and the next state; the caller resets the state to zero
    at an episode start."""

    def __init__(self, net: RecurrentQNetwork | RecurrentActor) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out, state, _ = self.net(obs.unsqueeze(0), state, None)
        return out[0], state
