"""Sensor fusion: the first stage of the pipeline (fusion -> CNN -> attention -> LSTM -> head).

An observation vector is split into :class:`SensorGroup` s: sensor arrays (the 19 track
rangefinders, the 36 opponent sectors, the 5 focus rays) each go through their own 1-D CNN, the
scalar sensors together through an MLP, and an optional camera image through a 2-D CNN. Every
branch ends in an embedding of width ``embed_dim``; the embeddings are concatenated and fused by
one ``Linear -> activation`` layer into the features (B, ``out_dim``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from kerb.envs.observations import ObservationSpec
from kerb.nets.cnn import Conv1dEncoder, ImageCNN, fit_conv1d_kernels
from kerb.nets.mlp import activation_module, build_mlp
from kerb.sim.scr_fields import SIZES

GROUP_KINDS: tuple[str, ...] = ("conv1d", "mlp")
"""Kinds of :class:`SensorGroup`: a 1-D CNN over an array, or an MLP over scalars."""

ARRAY_SENSORS: tuple[str, ...] = ("track", "opponents", "focus")
"""SCR sensors that :func:`sensor_groups` gives a 1-D CNN each; the others are scalars."""


@dataclass(frozen=True)
class SensorGroup:
    """Positions ``columns`` (0-based, into the observation vector) that one branch reads."""

    name: str
    columns: tuple[int, ...]
    kind: str = "mlp"

    def __post_init__(self) -> None:
        object.__setattr__(self, "columns", tuple(int(c) for c in self.columns))
        if not self.name or "." in self.name:
            raise ValueError(f"sensor group names must be non-empty without '.', got {self.name!r}")
        if self.kind not in GROUP_KINDS:
            raise ValueError(
                f"sensor group {self.name!r}: unknown kind {self.kind!r}; "
                f"choose one of {', '.join(GROUP_KINDS)}"
            )
        if not self.columns:
            raise ValueError(f"sensor group {self.name!r} has no columns")
        if len(set(self.columns)) != len(self.columns):
            raise ValueError(f"sensor group {self.name!r} repeats columns: {self.columns}")


def sensor_groups(keys: str | Sequence[str]) -> list[SensorGroup]:
    """Groups of an observation preset or key list: one ``conv1d`` group per array sensor in
    :data:`ARRAY_SENSORS`, all other sensors in one ``mlp`` group named ``state``; ordered by
    their first column ("default" gives state (10 columns), then track (columns 1..19))."""
    spec = ObservationSpec.from_keys(keys)
    groups: list[SensorGroup] = []
    scalars: list[int] = []
    start = 0
    for key in spec.keys:
        cols = tuple(range(start, start + SIZES[key]))
        if key in ARRAY_SENSORS:
            groups.append(SensorGroup(key, cols, "conv1d"))
        else:
            scalars.extend(cols)
        start += SIZES[key]
    if scalars:
        groups.append(SensorGroup("state", tuple(scalars), "mlp"))
    return sorted(groups, key=lambda g: g.columns[0])


def _check_groups(obs_size: int, groups: Sequence[SensorGroup]) -> None:
    """ValueError for columns outside the vector, groups sharing columns or names."""
    for g in groups:
        outside = [c for c in g.columns if not 0 <= c < obs_size]
        if outside:
            raise ValueError(
                f"sensor group {g.name!r} has columns {outside} outside 0..{obs_size - 1} "
                f"(obs_size {obs_size})"
            )
    for i, a in enumerate(groups):
        for b in groups[i + 1 :]:
            if a.name == b.name:
                raise ValueError(f"two sensor groups are named {a.name!r}")
            shared = sorted(set(a.columns) & set(b.columns))
            if shared:
                raise ValueError(
                    f"sensor groups {a.name!r} and {b.name!r} overlap on columns {shared}"
                )


class SensorFusion(nn.Module):
    """Sensors (B, ``obs_size``), or a dict {"image": (B, H, W, C), "sensors": (B, obs_size)}
    when ``image_shape`` is set, to fused features (B, ``out_dim``). Columns in no group are
    ignored. 1-D kernels are fitted to each array by :func:`fit_conv1d_kernels`."""

    def __init__(
        self,
        obs_size: int,
        groups: Sequence[SensorGroup],
        embed_dim: int = 64,
        out_dim: int = 128,
        image_shape: Sequence[int] | None = None,
        activation: str = "relu",
        conv_channels: Sequence[int] = (16, 32),
        conv_kernels: Sequence[int] = (5, 3),
        conv_strides: Sequence[int] = (2, 1),
    ) -> None:
        super().__init__()
        groups = list(groups)
        if obs_size < 1 or embed_dim < 1 or out_dim < 1:
            raise ValueError(
                f"obs_size, embed_dim and out_dim must be positive, got {obs_size}, "
                f"{embed_dim} and {out_dim}"
            )
        if not groups and image_shape is None:
            raise ValueError("SensorFusion needs at least one sensor group or an image_shape")
        _check_groups(int(obs_size), groups)
        self.obs_size = int(obs_size)
        self.groups: tuple[SensorGroup, ...] = tuple(groups)
        self.branches = nn.ModuleList()
        for i, g in enumerate(self.groups):
            self.register_buffer(
                f"columns_{i}", torch.tensor(g.columns, dtype=torch.long), persistent=False
            )
            self.branches.append(
                self._group_branch(
                    g, embed_dim, activation, conv_channels, conv_kernels, conv_strides
                )
            )
        self.image: nn.Module | None = None
        if image_shape is not None:
            if any(g.name == "image" for g in self.groups):
                raise ValueError("sensor group name 'image' is taken by the image branch")
            cnn = ImageCNN(image_shape, activation=activation)
            self.image = nn.Sequential(
                cnn, nn.Linear(cnn.out_dim, embed_dim), activation_module(activation)
            )
        n_branches = len(self.branches) + (self.image is not None)
        self.fuse = nn.Sequential(
            nn.Linear(n_branches * embed_dim, out_dim), activation_module(activation)
        )
        self.embed_dim = int(embed_dim)
        self.out_dim = int(out_dim)
        self.branch_names: tuple[str, ...] = tuple(g.name for g in self.groups) + (
            ("image",) if self.image is not None else ()
        )

    @staticmethod
    def _group_branch(
        group: SensorGroup,
        embed_dim: int,
        activation: str,
        channels: Sequence[int],
        kernels: Sequence[int],
        strides: Sequence[int],
    ) -> nn.Module:
        """The branch of one group: its columns (B, n) to an embedding (B, embed_dim)."""
        n = len(group.columns)
        if group.kind == "mlp":
            return build_mlp(n, (embed_dim,), embed_dim, activation, output_activation=activation)
        enc = Conv1dEncoder(
            1, n, channels, fit_conv1d_kernels(n, kernels, strides), strides, activation
        )
        return nn.Sequential(enc, nn.Linear(enc.out_dim, embed_dim), activation_module(activation))

    def _split(
        self, obs: torch.Tensor | Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(image, sensors) of an observation, with the layout checked."""
        if isinstance(obs, Mapping):
            unknown = sorted(set(obs) - {"image", "sensors"})
            if unknown:
                raise ValueError(f"SensorFusion reads keys 'image' and 'sensors', got {unknown}")
            image, sensors = obs.get("image"), obs.get("sensors")
        else:
            image, sensors = None, obs
        if self.image is not None and image is None:
            raise ValueError("SensorFusion with an image branch expects a dict with key 'image'")
        if self.image is None and image is not None:
            raise ValueError("got an 'image' but SensorFusion was built without image_shape")
        if self.groups and sensors is None:
            raise ValueError("SensorFusion with sensor groups expects key 'sensors'")
        if sensors is not None and (sensors.ndim != 2 or sensors.shape[1] != self.obs_size):
            raise ValueError(
                f"SensorFusion expects sensors (B, {self.obs_size}), got {tuple(sensors.shape)}"
            )
        if image is not None and sensors is not None and image.shape[0] != sensors.shape[0]:
            raise ValueError(
                f"image batch {image.shape[0]} differs from sensors batch {sensors.shape[0]}"
            )
        return image, sensors

    def embeddings(self, obs: torch.Tensor | Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The branch embeddings (B, N, ``embed_dim``) in the order of ``branch_names``, of
        sensors (B, obs_size) or the image + sensors dict (tokens for an attention stage)."""
        image, sensors = self._split(obs)
        out: list[torch.Tensor] = []
        if sensors is not None:
            sensors = sensors.float()
            for i, branch in enumerate(self.branches):
                out.append(branch(sensors.index_select(1, getattr(self, f"columns_{i}"))))
        if self.image is not None:
            out.append(self.image(image))
        return torch.stack(out, dim=1)

    def forward(self, obs: torch.Tensor | Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Fused features (B, ``out_dim``) of sensors (B, obs_size) or the image + sensors dict."""
        return self.fuse(self.embeddings(obs).flatten(1))
