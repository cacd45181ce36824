"""The numpy forward pass of small MLPs equals torch's, and anything else is refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from kerb.nets.mlp import MLPEncoder
from kerb.nets.numpy_mlp import numpy_forward


@pytest.mark.parametrize("activation", ["relu", "tanh", "elu"])
def test_an_mlp_encoder_in_numpy_equals_torch(activation: str) -> None:
    torch.manual_seed(0)
    enc = MLPEncoder((7,), (16, 8), activation)
    head = nn.Linear(8, 3)
    x = np.random.default_rng(1).standard_normal((5, 7)).astype(np.float32)
    fwd, fhead = numpy_forward(enc), numpy_forward(head)
    assert fwd is not None and fhead is not None
    with torch.no_grad():
        want = head(enc(torch.from_numpy(x))).numpy()
    np.testing.assert_allclose(fhead(fwd(x)), want, rtol=1e-5, atol=1e-6)


def test_a_layer_it_does_not_know_gives_none() -> None:
    assert numpy_forward(nn.Sequential(nn.Linear(3, 3), nn.LayerNorm(3))) is None
    assert numpy_forward(nn.Conv2d(3, 4, 3)) is None
