"""Convolutional encoders: 1-D over sensor arrays (rangefinders, opponents), 2-D over images.

Both use unpadded convolutions, so a layer with kernel ``k`` and stride ``s`` maps a length
``L`` to ``(L - k) // s + 1``. Each exposes the shape of its last feature map (``map_shape``),
the map itself (``feature_map``) and its flattening (``forward``, width ``out_dim``), so an
attention stage can read the map and a plain pipeline the flat features.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from kerb.nets.mlp import activation_module


def conv_out_length(length: int, kernel: int, stride: int) -> int:
    """Output length of an unpadded convolution over ``length`` cells (may be < 1: too short)."""
    return (int(length) - int(kernel)) // int(stride) + 1


def fit_conv1d_kernels(
    length: int, kernels: Sequence[int], strides: Sequence[int]
) -> tuple[int, ...]:
    """Kernels for unpadded 1-D layers over ``length`` cells that read every cell: each kernel
    is clipped to the cells left, then grown by ``(L - k) % s`` so the windows end on the last
    cell (36 cells, kernels (5, 3), strides (2, 1) give (6, 3): 16 windows over cells 0..35)."""
    if len(kernels) != len(strides) or min((int(length), *kernels, *strides)) < 1:
        raise ValueError(
            f"need a positive length and one positive stride per kernel, got length={length}, "
            f"kernels={tuple(kernels)}, strides={tuple(strides)}"
        )
    fitted: list[int] = []
    cells = int(length)
    for k, s in zip(kernels, strides, strict=True):
        k = min(int(k), cells)
        k += (cells - k) % int(s)
        fitted.append(k)
        cells = conv_out_length(cells, k, s)
    return tuple(fitted)


def _check_layers(
    channels: Sequence[int], kernels: Sequence[int], strides: Sequence[int]
) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
    """The layer widths, kernels and strides as int tuples of one common, non-zero length."""
    channels, kernels, strides = (tuple(int(v) for v in s) for s in (channels, kernels, strides))
    if not (len(channels) == len(kernels) == len(strides)) or not channels:
        raise ValueError(
            "channels, kernels and strides need one entry per layer, got "
            f"channels={channels}, kernels={kernels}, strides={strides}"
        )
    if min(channels + kernels + strides) < 1:
        raise ValueError(
            f"channels, kernels and strides must be positive, got channels={channels}, "
            f"kernels={kernels}, strides={strides}"
        )
    return channels, kernels, strides


class Conv1dEncoder(nn.Module):
    """``Conv1d -> activation`` per layer over a sensor array of ``length`` cells: input (B, L)
    (one channel) or (B, C, L), feature map (B, C', L'), flat features (B, ``out_dim``)."""

    def __init__(
        self,
        in_channels: int,
        length: int,
        channels: Sequence[int] = (16, 32),
        kernels: Sequence[int] = (5, 3),
        strides: Sequence[int] = (2, 1),
        activation: str = "relu",
    ) -> None:
        super().__init__()
        channels, kernels, strides = _check_layers(channels, kernels, strides)
        if in_channels < 1 or length < 1:
            raise ValueError(
                f"in_channels and length must be positive, got {in_channels} and {length}"
            )
        self.in_channels = int(in_channels)
        self.length = int(length)
        layers: list[nn.Module] = []
        width, cells = self.in_channels, self.length
        for i, (c, k, s) in enumerate(zip(channels, kernels, strides, strict=True)):
            out = conv_out_length(cells, k, s)
            if out < 1:
                raise ValueError(
                    f"conv layer {i} (kernel {k}, stride {s}) needs at least {k} cells, "
                    f"got {cells} (input length {self.length}, kernels {kernels}, "
                    f"strides {strides})"
                )
            layers += [nn.Conv1d(width, c, k, stride=s), activation_module(activation)]
            width, cells = c, out
        self.net = nn.Sequential(*layers)
        self.map_shape: tuple[int, int] = (width, cells)
        self.out_dim = width * cells

    def _as_ncl(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L) or (B, C, L) as float (B, C, L), with the shape checked."""
        got = tuple(x.shape)
        if x.ndim == 2 and self.in_channels == 1:
            x = x.unsqueeze(1)
        expected = (self.in_channels, self.length)
        if x.ndim != 3 or tuple(x.shape[1:]) != expected:
            single = f"(B, {self.length}) or " if self.in_channels == 1 else ""
            raise ValueError(
                f"Conv1dEncoder expects {single}(B, {expected[0]}, {expected[1]}), got {got}"
            )
        return x.float()

    def feature_map(self, x: torch.Tensor) -> torch.Tensor:
        """The last activation map (B, C', L') of ``x`` (B, L) or (B, C, L)."""
        return self.net(self._as_ncl(x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Flat features (B, ``out_dim``) of ``x`` (B, L) or (B, C, L)."""
        return self.feature_map(x).flatten(1)


class ImageCNN(nn.Module):
    """``Conv2d -> activation`` per layer over images (B, H, W, C), channels last as gymnasium
    stores them: uint8 pixels are scaled by 1/255, float pixels are taken as already in [0, 1].
    Feature map (B, C', H', W'), flat features (B, ``out_dim``)."""

    def __init__(
        self,
        image_shape: Sequence[int],
        channels: Sequence[int] = (16, 32, 32),
        kernels: Sequence[int] = (8, 4, 3),
        strides: Sequence[int] = (4, 2, 1),
        activation: str = "relu",
    ) -> None:
        super().__init__()
        channels, kernels, strides = _check_layers(channels, kernels, strides)
        shape = tuple(int(d) for d in image_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"image_shape must be a positive (H, W, C), got {tuple(image_shape)}")
        self.image_shape: tuple[int, int, int] = (shape[0], shape[1], shape[2])
        h, w, width = self.image_shape
        layers: list[nn.Module] = []
        for i, (c, k, s) in enumerate(zip(channels, kernels, strides, strict=True)):
            oh, ow = conv_out_length(h, k, s), conv_out_length(w, k, s)
            if oh < 1 or ow < 1:
                raise ValueError(
                    f"image {shape[0]}x{shape[1]} too small: conv layer {i} (kernel {k}, "
                    f"stride {s}) needs at least {k}x{k} pixels, got {h}x{w} "
                    f"(kernels {kernels}, strides {strides})"
                )
            layers += [nn.Conv2d(width, c, k, stride=s), activation_module(activation)]
            width, h, w = c, oh, ow
        self.net = nn.Sequential(*layers)
        self.map_shape: tuple[int, int, int] = (width, h, w)
        self.out_dim = math.prod(self.map_shape)

    def _as_nchw(self, obs: torch.Tensor) -> torch.Tensor:
        """Images (B, H, W, C) as float NCHW in [0, 1], with the shape checked."""
        if obs.ndim != 4 or tuple(obs.shape[1:]) != self.image_shape:
            raise ValueError(
                f"ImageCNN expects images (B, {', '.join(map(str, self.image_shape))}) "
                f"(B, H, W, C), got {tuple(obs.shape)}"
            )
        x = obs.float() / 255.0 if obs.dtype == torch.uint8 else obs.float()
        return x.permute(0, 3, 1, 2)

    def feature_map(self, obs: torch.Tensor) -> torch.Tensor:
        """The last activation map (B, C', H', W') of images (B, H, W, C)."""
        return self.net(self._as_nchw(obs))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Flat features (B, ``out_dim``) of images (B, H, W, C)."""
        return self.feature_map(obs).flatten(1)
