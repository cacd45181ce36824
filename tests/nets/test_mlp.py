"""Network pieces: build_mlp, encoder + head compositions, the actor's box mapping."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from kerb.nets.mlp import (
    Actor,
    ActorHead,
    Critic,
    CriticHead,
    MLPEncoder,
    QHead,
    QNetwork,
    build_mlp,
    mlp_actor,
    mlp_critic,
    mlp_q_network,
)


def test_build_mlp_layers() -> None:
    net = build_mlp(5, (8, 4), 2, activation="tanh", output_activation="relu")
    kinds = [type(m) for m in net]
    assert kinds == [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh, nn.Linear, nn.ReLU]
    assert net(torch.randn(3, 5)).shape == (3, 2)
    assert [type(m) for m in build_mlp(5, (), 2)] == [nn.Linear]
    with pytest.raises(ValueError, match="activation"):
        build_mlp(5, (8,), 2, activation="swishy")
    with pytest.raises(ValueError, match="positive"):
        build_mlp(5, (0,), 2)


def test_encoder_flattens_and_reports_its_width() -> None:
    enc = MLPEncoder((2, 3), (16, 8))
    assert enc.out_dim == 8 and enc(torch.randn(4, 2, 3)).shape == (4, 8)
    ident = MLPEncoder((2, 3), ())
    assert ident.out_dim == 6 and ident(torch.ones(4, 2, 3)).shape == (4, 6)
    # float64 and uint8 inputs become float32 features
    assert enc(torch.ones(1, 2, 3, dtype=torch.float64)).dtype == torch.float32


def test_q_network_composes_encoder_core_head() -> None:
    enc = MLPEncoder((29,), (32,))
    core = nn.Sequential(nn.Linear(32, 32), nn.ReLU())
    q = QNetwork(enc, QHead(32, 28), core=core)
    assert q(torch.randn(5, 29)).shape == (5, 28)
    assert mlp_q_network((29,), 28, (64, 64))(torch.randn(5, 29)).shape == (5, 28)


def test_actor_maps_onto_the_box() -> None:
    low, high = np.array([-1.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0])
    actor = mlp_actor((29,), low, high, (32, 32))
    out = actor(torch.randn(64, 29) * 1e3)
    assert out.shape == (64, 3)
    assert torch.all(out >= torch.tensor(low, dtype=torch.float32))
    assert torch.all(out <= torch.tensor(high, dtype=torch.float32))
    # small initial output layer: the untrained actor sits near the centre of the box
    centre = actor(torch.randn(64, 29)).mean(0)
    torch.testing.assert_close(centre, torch.tensor([0.0, 0.5, 0.5]), atol=0.1, rtol=0)
    # the affine map: u = +-1 reaches the bounds
    enc = MLPEncoder((1,), ())
    head = ActorHead(1, 1)
    with torch.no_grad():
        head.net[-1].weight.fill_(100.0)
        head.net[-1].bias.zero_()
    a = Actor(enc, head, [2.0], [6.0])
    torch.testing.assert_close(
        a(torch.tensor([[1.0], [-1.0], [0.0]])), torch.tensor([[6.0], [2.0], [4.0]])
    )
    with pytest.raises(ValueError, match="high > low"):
        Actor(enc, head, [1.0], [1.0])


def test_critic_concatenates_state_features_and_action() -> None:
    critic = mlp_critic((29,), 3, (32, 32))
    q = critic(torch.randn(6, 29), torch.rand(6, 3))
    assert q.shape == (6,)
    enc = MLPEncoder((29,), (16,))
    custom = Critic(enc, CriticHead(enc.out_dim, 3, (8,)))
    assert custom(torch.randn(2, 29), torch.rand(2, 3)).shape == (2,)
    q.sum().backward()
    assert all(p.grad is not None for p in critic.parameters())
