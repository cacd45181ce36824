"""Attention cores: DARQN's soft attention and RAM's hard glimpses, under the core contract.

Both cores follow the contract of :mod:`kerb.nets.recurrent` (time-major input (T, B, ...),
one state tensor (B, ``state_size``), episode ``starts`` (T, B) resetting the state through
:func:`~kerb.nets.recurrent.reset_where`, ``info`` of per-step tensors (T, B, ...)).

- :class:`SoftAttentionCore` (DARQN, Sorokin et al. 2015): a CNN feature map (C, N) is
  weighted by a softmax over its N positions conditioned on the previous LSTM state, and the
  context vector (C,) feeds an LSTM cell.
- :class:`GlimpseCore` (RAM, Mnih et al. 2014): a retina (:func:`glimpse`) reads a few
  multi-resolution patches of the raw image around a location; a glimpse network embeds them
  with the location, an LSTM cell integrates them, and a Gaussian location network picks the
  next location. The location is a discrete choice trained by REINFORCE
  (:func:`kerb.agents.losses.reinforce_loss`), detached from the main loss.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from kerb.nets.recurrent import reset_where


def _flatten_positions(features: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """(..., C, H, W) to (..., C, H*W); (..., C, N) unchanged (``batch_dims`` leading dims)."""
    if features.ndim == batch_dims + 3:
        return features.flatten(batch_dims + 1)
    if features.ndim != batch_dims + 2:
        raise ValueError(
            f"expected a feature map with {batch_dims} batch dim(s) then (C, N) or (C, H, W), "
            f"got shape {tuple(features.shape)}"
        )
    return features


def _module_device(module: nn.Module) -> torch.device:
    """The device of a module's first parameter."""
    return next(module.parameters()).device


class SoftAttention(nn.Module):
    """DARQN's soft attention over a feature map conditioned on a recurrent state.

    Scores ``s_n = w^T tanh(W_f f_n + W_h h)`` for the N feature vectors f_n (C,), weights
    ``a = softmax_n(s)`` and context ``z = sum_n a_n f_n``.
    """

    def __init__(self, channels: int, hidden: int, attn_dim: int = 64) -> None:
        super().__init__()
        if min(channels, hidden, attn_dim) < 1:
            raise ValueError(f"widths must be positive, got {channels}, {hidden}, {attn_dim}")
        self.channels = int(channels)
        self.hidden = int(hidden)
        self.w_f = nn.Linear(self.channels, attn_dim)
        self.w_h = nn.Linear(self.hidden, attn_dim, bias=False)
        self.w = nn.Linear(attn_dim, 1, bias=False)

    def forward(self, features: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (B, C, N) or (B, C, H, W) and state h (B, hidden) to the context z (B, C)
        and the attention weights a (B, N) (rows sum to 1; N = H*W for a 4-d map)."""
        f = _flatten_positions(features, 1)
        if f.shape[1] != self.channels:
            raise ValueError(f"expected {self.channels} channels, got {f.shape[1]}")
        f_nc = f.transpose(1, 2)
        scores = self.w(torch.tanh(self.w_f(f_nc) + self.w_h(h).unsqueeze(1))).squeeze(-1)
        weights = torch.softmax(scores, dim=1)
        context = torch.bmm(f, weights.unsqueeze(-1)).squeeze(-1)
        return context, weights


class SoftAttentionCore(nn.Module):
    """The DARQN core: per step, soft attention over the map conditioned on h_{t-1}, then an
    LSTM cell on the context. State ``[h, c]`` (B, 2*hidden); output y_t = h_t (B, hidden).

    ``info``: ``"states"`` (T, B, 2*hidden) and ``"attention"`` (T, B, N), the weights used at
    every step.
    """

    def __init__(self, channels: int, positions: int, hidden: int = 128, attn_dim: int = 64):
        super().__init__()
        if positions < 1:
            raise ValueError(f"positions must be positive, got {positions}")
        self.channels = int(channels)
        self.positions = int(positions)
        self.hidden = int(hidden)
        self.attention = SoftAttention(self.channels, self.hidden, attn_dim)
        self.cell = nn.LSTMCell(self.channels, self.hidden)

    @property
    def out_dim(self) -> int:
        """Width of the output y_t: ``hidden``."""
        return self.hidden

    @property
    def state_size(self) -> int:
        """Width of the state ``[h, c]``: ``2 * hidden``."""
        return 2 * self.hidden

    def initial_state(
        self, batch_size: int, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """The zero state (B, 2*hidden), on ``device`` (default: the parameters' device)."""
        device = _module_device(self) if device is None else device
        return torch.zeros(batch_size, self.state_size, device=device)

    def forward(
        self, x: torch.Tensor, state: torch.Tensor | None, starts: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Feature maps x (T, B, C, N) or (T, B, C, H, W), state (B, 2*hidden) (None: zero),
        starts (T, B) bool (None: no episode starts) to y (T, B, hidden), the final state and
        ``info``."""
        maps = _flatten_positions(x, 2)
        steps, batch = maps.shape[:2]
        if maps.shape[2:] != (self.channels, self.positions):
            raise ValueError(
                f"expected maps (T, B, {self.channels}, {self.positions}), got {tuple(x.shape)}"
            )
        if state is None:
            state = self.initial_state(batch, maps.device)
        outputs, states, weights = [], [], []
        for t in range(steps):
            state = reset_where(state, None if starts is None else starts[t])
            h, c = state.split(self.hidden, dim=-1)
            context, a = self.attention(maps[t], h)
            h, c = self.cell(context, (h, c))
            state = torch.cat([h, c], dim=-1)
            outputs.append(h)
            states.append(state)
            weights.append(a)
        info = {"states": torch.stack(states), "attention": torch.stack(weights)}
        return torch.stack(outputs), state, info


def retina_offsets(
    patch: int, scales: int, height: int, width: int, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, list[int]]:
    """The retina's sample points relative to the glimpse centre, in grid_sample units
    (patch, M, 2) as (x, y), and how many samples each scale reads per output cell.

    Scale 0 reads one sample per pixel, scale k > 0 one per 2 x 2 block, so ``n = 4**(k-1)``
    per output cell; the columns hold the scales one after the other, and within scale k
    output cell (i, j) is row i, columns ``j*n .. j*n + n - 1``: a (1, n) average pool of
    the sampled (patch, patch * n) block gives the cells' means."""
    size = torch.tensor([width, height], dtype=dtype, device=device)
    blocks, per_cell = [], []
    for k in range(scales):
        sub = 2 ** max(k - 1, 0)  # samples per cell along each axis
        side = patch * sub
        spacing = 1 if k == 0 else 2
        offsets = spacing * (2 * torch.arange(side, dtype=dtype, device=device) + 1 - side)
        off_y, off_x = torch.meshgrid(offsets, offsets, indexing="ij")
        points = torch.stack([off_x, off_y], dim=-1) / size  # (side, side, 2)
        # (cell row, sub row, cell col, sub col) -> rows of cells, each cell's samples adjacent
        points = points.reshape(patch, sub, patch, sub, 2).permute(0, 2, 1, 3, 4)
        blocks.append(points.reshape(patch, patch * sub * sub, 2))
        per_cell.append(sub * sub)
    return torch.cat(blocks, dim=1), per_cell


def glimpse(
    images: torch.Tensor,
    loc: torch.Tensor,
    patch: int,
    scales: int,
    offsets: tuple[torch.Tensor, list[int]] | None = None,
) -> torch.Tensor:
    """RAM's retina: ``scales`` square patches of images (B, C, H, W) centred at loc (B, 2),
    stacked along channels (B, scales*C, patch, patch), the finest first.

    ``loc`` is (x, y) in [-1, 1]: -1 the left/top edge of the image, +1 the right/bottom edge,
    (0, 0) the centre. The k-th patch has a side of ``patch * 2**k`` pixels and every output
    cell is the mean of the ``2**k x 2**k`` pixels it covers (exact when loc falls on the pixel
    grid). All scales are read by one ``F.grid_sample`` (bilinear, ``align_corners=False``,
    zeros outside the image): the finest at one sample per pixel, the coarser at one sample per
    2 x 2 block (its centre, where bilinear weights are the block's mean), averaged over the
    ``4**(k-1)`` samples of each cell: 7 patch**2 samples for 3 scales instead of 21 patch**2,
    and samples 2 pixels apart read disjoint 2 x 2 neighbourhoods that tile the patch, so a
    bright pixel is never skipped at the coarse scales. Nothing outside the patches is read.
    ``offsets``: :func:`retina_offsets` for these images, when the caller keeps them.
    """
    if images.ndim != 4 or loc.shape != (images.shape[0], 2):
        raise ValueError(
            f"expected images (B, C, H, W) and loc (B, 2), got {tuple(images.shape)} and "
            f"{tuple(loc.shape)}"
        )
    if patch < 1 or scales < 1:
        raise ValueError(f"patch and scales must be positive, got {patch} and {scales}")
    if offsets is None:
        height, width = images.shape[-2:]
        offsets = retina_offsets(patch, scales, height, width, images.dtype, images.device)
    points, per_cell = offsets
    grid = loc.to(images.dtype).reshape(-1, 1, 1, 2) + points.to(images.dtype)
    sampled = F.grid_sample(
        images, grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # (B, C, patch, M)
    parts = sampled.split([patch * n for n in per_cell], dim=-1)
    patches = [
        F.avg_pool2d(p, (1, n)) if n > 1 else p for p, n in zip(parts, per_cell, strict=True)
    ]
    return torch.cat(patches, dim=1)


class GlimpseCore(nn.Module):
    """The RAM core: glimpse network, LSTM core, Gaussian location network and baseline.

    Per step t, after the reset: the retina reads ``scales`` patches of the image x_t around
    the previous location l_{t-1} (detached; the zero state puts it at ``start``); the
    glimpse network gives ``g_t = relu(W_g conv(patches) + W_l l_{t-1})``; the LSTM cell gives
    h_t = y_t; the location network gives ``mu_t = tanh(W_mu h_t)`` and, when
    :attr:`stochastic`, samples ``l_t = clamp(mu_t + loc_std * eps, -1, 1)`` (else
    ``l_t = mu_t``); the baseline is ``b_t = W_b h_t``. The location network and baseline read
    h_t detached: only the REINFORCE loss trains them, and the main loss never reaches them.

    ``backprop_location``: the location network learns from the main loss instead, through the
    retina's bilinear sampling (as a spatial transformer does): l_{t-1} and mu_t keep their
    gradients (the sample is mu_t plus noise, reparameterised), so the loss of every later step
    reaches the location network through the patches it chose; ``log_prob`` is then that of
    the detached sample and not meant for REINFORCE.

    ``start`` (x, y) is where the first glimpse of an episode looks (the centre by default; on an
    ego view, the ego car's surroundings); the location network's bias starts there too, so an
    untrained core keeps looking there.

    ``dashboard`` > 0 reads the bottom ``dashboard`` rows of every image whole, at every step,
    besides the glimpse: their mean over rows and channels, one value per column in [0, 1],
    enters g_t through its own linear layer (``W_d``): a fixed glance at an instrument such as
    the pixel env's speed bar, which a glimpse looking up the road would otherwise lose. The
    CNN still reads only the patches, and no pixel above those rows is read outside them.

    State ``[h, c, l - start]`` (B, 2*hidden + 2), so the zero state is the episode start.
    ``info``: ``"states"`` (T, B, S), ``"location"`` l_{t-1} used for the glimpse (T, B, 2),
    ``"next_location"`` l_t (T, B, 2), ``"log_prob"`` (T, B) of the unclamped sample under
    N(mu_t, loc_std) summed over (x, y), and ``"baseline"`` b_t (T, B).
    """

    def __init__(
        self,
        image_shape: Sequence[int] = (64, 64, 3),
        patch: int = 8,
        scales: int = 3,
        glimpse_dim: int = 128,
        hidden: int = 128,
        loc_std: float = 0.15,
        conv_channels: int = 16,
        generator: torch.Generator | None = None,
        start: Sequence[float] = (0.0, 0.0),
        dashboard: int = 0,
        backprop_location: bool = False,
    ) -> None:
        super().__init__()
        if len(image_shape) != 3 or min(image_shape) < 1:
            raise ValueError(f"image_shape must be (H, W, C), got {tuple(image_shape)}")
        if loc_std <= 0:
            raise ValueError(f"loc_std must be positive, got {loc_std}")
        if len(start) != 2 or not all(-1.0 < float(v) < 1.0 for v in start):
            raise ValueError(f"start must be (x, y) inside (-1, 1), got {tuple(start)}")
        if not 0 <= int(dashboard) <= image_shape[0]:
            raise ValueError(
                f"dashboard must be 0..{image_shape[0]} rows (the image's height), got {dashboard}"
            )
        self.image_shape = tuple(int(d) for d in image_shape)
        self.patch = int(patch)
        self.scales = int(scales)
        self.hidden = int(hidden)
        self.loc_std = float(loc_std)
        self.generator = generator
        self.stochastic = True
        self.backprop_location = bool(backprop_location)
        channels = self.image_shape[2]
        height, width = self.image_shape[:2]
        points, self._retina_per_cell = retina_offsets(
            self.patch, self.scales, height, width, torch.float32, torch.device("cpu")
        )
        self.register_buffer("retina_points", points, persistent=False)
        self.conv = nn.Conv2d(self.scales * channels, conv_channels, 3, stride=1, padding=1)
        self.what = nn.Linear(conv_channels * self.patch * self.patch, glimpse_dim)
        self.where = nn.Linear(2, glimpse_dim)
        self.dashboard_rows = int(dashboard)
        self.dashboard = nn.Linear(width, glimpse_dim) if self.dashboard_rows else None
        self.cell = nn.LSTMCell(glimpse_dim, self.hidden)
        self.location = nn.Linear(self.hidden, 2)
        self.baseline = nn.Linear(self.hidden, 1)
        self.register_buffer("start", torch.tensor([float(v) for v in start]), persistent=False)
        self._offset = any(float(v) != 0.0 for v in start)
        """Whether the state's location is an offset from a start other than the centre."""
        with torch.no_grad():
            self.location.bias.copy_(torch.atanh(self.start))

    @property
    def out_dim(self) -> int:
        """Width of the output y_t: ``hidden``."""
        return self.hidden

    @property
    def state_size(self) -> int:
        """Width of the state ``[h, c, l]``: ``2 * hidden + 2``."""
        return 2 * self.hidden + 2

    def set_stochastic(self, stochastic: bool) -> GlimpseCore:
        """Sample the locations (training) or follow the mean mu_t (evaluation); returns self."""
        self.stochastic = bool(stochastic)
        return self

    def initial_state(
        self, batch_size: int, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """The zero state (B, 2*hidden + 2): h = c = 0 and the location at ``start``."""
        device = _module_device(self) if device is None else device
        return torch.zeros(batch_size, self.state_size, device=device)

    @property
    def _retina(self) -> tuple[torch.Tensor, list[int]]:
        """The retina's sample points, kept with the module (they follow it to a device)."""
        return self.retina_points, self._retina_per_cell

    def _noise(self, like: torch.Tensor) -> torch.Tensor:
        """Standard normal noise shaped like ``like``, from the generator or the global RNG."""
        if self.generator is None:
            return torch.randn_like(like)
        eps = torch.randn(
            like.shape, generator=self.generator, device=self.generator.device, dtype=like.dtype
        )
        return eps.to(like.device)

    def _images(self, x: torch.Tensor) -> tuple[torch.Tensor, float]:
        """(T, B, H, W, C) uint8 (or float already in [0, 1]) to float (T, B, C, H, W) and the
        factor that scales their glimpses to [0, 1] (1/255 for uint8: only the patches are
        scaled, not the whole image)."""
        if x.ndim != 5 or tuple(x.shape[2:]) != self.image_shape:
            raise ValueError(
                f"expected images (T, B, {', '.join(map(str, self.image_shape))}), "
                f"got {tuple(x.shape)}"
            )
        scale = 1.0 / 255.0 if x.dtype == torch.uint8 else 1.0
        images = x.permute(0, 1, 4, 2, 3)
        return (images if images.is_floating_point() else images.float()), scale

    def forward(
        self,
        x: torch.Tensor,
        state: torch.Tensor | None,
        starts: torch.Tensor | None,
        locations: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Images x (T, B, H, W, C), state (B, 2*hidden + 2) (None: zero), starts (T, B) bool
        (None: no episode starts) to y (T, B, hidden), the final state and ``info``.

        ``locations`` (T, B, 2), when given, replaces the sampled l_t by the locations an actor
        chose (replayed sequences): ``log_prob`` is then theirs under the current N(mu_t,
        loc_std), so REINFORCE credits the glimpses that earned the replayed rewards."""
        images, scale = self._images(x)
        steps, batch = images.shape[:2]
        if locations is not None and tuple(locations.shape) != (steps, batch, 2):
            raise ValueError(
                f"locations must be ({steps}, {batch}, 2), got {tuple(locations.shape)}"
            )
        if state is None:
            state = self.initial_state(batch, images.device)
        keys = ("states", "location", "next_location", "log_prob", "baseline")
        records: dict[str, list[torch.Tensor]] = {key: [] for key in keys}
        outputs = []
        for t in range(steps):
            state = reset_where(state, None if starts is None else starts[t])
            h, c, offset = state.split([self.hidden, self.hidden, 2], dim=-1)
            if not self.backprop_location:
                offset = offset.detach()
            loc = offset + self.start if self._offset else offset
            patches = glimpse(images[t], loc, self.patch, self.scales, self._retina) * scale
            what = self.what(torch.relu(self.conv(patches)).flatten(1))
            g = what + self.where(loc)
            if self.dashboard is not None:
                panel = images[t, :, :, -self.dashboard_rows :, :].mean(dim=(1, 2)) * scale
                g = g + self.dashboard(panel)
            g = torch.relu(g)
            h, c = self.cell(g, (h, c))
            mu = torch.tanh(self.location(h if self.backprop_location else h.detach()))
            mean = mu if self.backprop_location else mu.detach()
            if locations is not None:
                sample = next_loc = locations[t].detach().to(mu.dtype)
            elif self.stochastic:
                sample = mean + self.loc_std * self._noise(mu)
                next_loc = sample.clamp(-1.0, 1.0)
            else:
                sample = next_loc = mean
            log_prob = (
                torch.distributions.Normal(mu, self.loc_std).log_prob(sample.detach()).sum(-1)
            )
            stored = next_loc - self.start if self._offset else next_loc
            state = torch.cat([h, c, stored], dim=-1)
            outputs.append(h)
            for key, value in zip(
                keys,
                (state, loc, next_loc, log_prob, self.baseline(h.detach()).squeeze(-1)),
                strict=True,
            ):
                records[key].append(value)
        info = {key: torch.stack(values) for key, values in records.items()}
        return torch.stack(outputs), state, info
