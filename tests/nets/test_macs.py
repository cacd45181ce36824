"""Network cost: MACs counted by hand for linear, conv and recurrent layers, params, latency."""

from __future__ import annotations

import time

import pytest
import torch
from torch import nn

from kerb.nets.cnn import Conv1dEncoder, ImageCNN
from kerb.nets.macs import count_macs, count_params, latency_ms
from kerb.nets.recurrent import RecurrentCore


def test_linear_macs() -> None:
    assert count_macs(nn.Linear(10, 20), torch.randn(1, 10)) == 200
    assert count_macs(nn.Linear(10, 20), torch.randn(7, 10)) == 7 * 200


def test_conv_macs() -> None:
    # 4 output channels x 3 taps x 8 output cells.
    assert count_macs(nn.Conv1d(1, 4, 3), torch.randn(1, 1, 10)) == 96
    # Conv2d(3 -> 8, 4x4, stride 2) on 12x10: 5x4 outputs, each 3 * 16 MACs per output channel.
    conv2d = nn.Conv2d(3, 8, 4, stride=2)
    assert count_macs(conv2d, torch.randn(2, 3, 12, 10)) == 2 * 8 * (5 * 4) * (3 * 4 * 4)


def test_encoder_macs_by_hand() -> None:
    # 19 rangefinders: 16 ch x 8 cells x 5 taps, then 32 ch x 6 cells x 3 taps x 16 in.
    per_sample = 16 * 8 * 5 + 32 * 6 * 3 * 16
    assert per_sample == 9856
    assert count_macs(Conv1dEncoder(1, 19), torch.randn(2, 19)) == 2 * per_sample
    # 84x84x3: 20x20, 9x9 and 7x7 maps.
    image = 16 * 20 * 20 * (8 * 8 * 3) + 32 * 9 * 9 * (4 * 4 * 16) + 32 * 7 * 7 * (3 * 3 * 32)
    assert image == 2_343_936
    img = torch.zeros(1, 84, 84, 3, dtype=torch.uint8)
    assert count_macs(ImageCNN((84, 84, 3)), img) == image


def test_recurrent_macs_and_kwargs() -> None:
    t, b, in_dim, h = 4, 3, 5, 7
    core = RecurrentCore(in_dim, h, "lstm")
    x = torch.randn(t, b, in_dim)
    starts = torch.zeros(t, b, dtype=torch.bool)
    # Per step and row: 4 gates x hidden x (in + hidden).
    assert count_macs(core, x, core.initial_state(b), starts=starts) == t * b * 4 * h * (in_dim + h)
    gru = RecurrentCore(in_dim, h, "gru")
    assert count_macs(gru, x, gru.initial_state(b), starts) == t * b * 3 * h * (in_dim + h)


def test_count_macs_runs_without_grad() -> None:
    seen: list[bool] = []

    class Probe(nn.Linear):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            seen.append(torch.is_grad_enabled())
            return super().forward(x)

    assert count_macs(Probe(3, 2), torch.randn(1, 3)) == 6
    assert seen == [False]


def test_count_params() -> None:
    assert count_params(nn.Linear(10, 20)) == 220
    frozen = nn.Linear(10, 20)
    frozen.requires_grad_(False)
    assert count_params(nn.Sequential(frozen, nn.Linear(20, 1))) == 220 + 21
    assert count_params(nn.BatchNorm1d(4)) == 8  # weight + bias; running stats are buffers
    # LSTM cell: 4 gates x hidden x (in + hidden) weights and two bias vectors of 4 x hidden.
    assert count_params(RecurrentCore(5, 7, "lstm")) == 28 * 12 + 2 * 28


def test_latency_ms() -> None:
    calls: list[int] = []

    def slow() -> None:
        calls.append(1)
        time.sleep(0.002)

    stats = latency_ms(slow, repeats=5, warmup=2)
    assert len(calls) == 7
    assert set(stats) == {"median", "p90"}
    assert 2.0 <= stats["median"] <= stats["p90"]
    with pytest.raises(ValueError, match="repeats >= 1"):
        latency_ms(slow, repeats=0)
