"""Whole networks by name: the Q-network, actor and critic of each composition."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kerb.errors import ConfigError
from kerb.nets.compose import (
    DASHBOARD_CHANNELS,
    NetSpec,
    RecurrentActor,
    RecurrentCritic,
    RecurrentPolicy,
    RecurrentQNetwork,
    build_actor,
    build_critic,
    build_q_network,
    build_recurrent,
)
from kerb.nets.mlp import Actor, Critic, QNetwork

LOW, HIGH = np.float32([-1.0, 0.0]), np.float32([1.0, 4.0])


@pytest.mark.parametrize("name", ["mlp", "fusion", "lstm", "soft_attention"])
def test_each_composition_builds_q_actor_and_critic_on_sensor_vectors(name: str) -> None:
    spec = NetSpec(name=name, hidden=(8,), rnn_hidden=6, obs_keys="default")
    torch.manual_seed(0)
    q, actor, critic = (
        build_q_network(spec, (29,), 5),
        build_actor(spec, (29,), LOW, HIGH),
        build_critic(spec, (29,), 2),
    )
    obs = torch.rand(3, 29) * 2 - 1
    action = torch.rand(3, 2)
    if not spec.recurrent:
        assert (type(q), type(actor), type(critic)) == (QNetwork, Actor, Critic)
        assert q(obs).shape == (3, 5) and critic(obs, action).shape == (3,)
        a = actor(obs)
    else:
        assert isinstance(q, RecurrentQNetwork) and isinstance(actor, RecurrentActor)
        assert isinstance(critic, RecurrentCritic)
        starts = torch.ones(1, 3, dtype=torch.bool)
        values, state, _ = q(obs[None], q.initial_state(3), starts)
        assert values.shape == (1, 3, 5) and state.shape == (3, q.state_size)
        qa, _, _ = critic(obs[None], action[None], critic.initial_state(3), starts)
        assert qa.shape == (1, 3)
        a, _ = RecurrentPolicy(actor)(obs, actor.initial_state(3))
    assert a.shape == (3, 2) and bool(torch.all((a >= torch.from_numpy(LOW)) & (a <= 4.0)))


def test_the_mlp_critic_keeps_td3s_layout() -> None:
    # [observation, action] into the MLP of critic widths: the encoder only flattens.
    critic = build_critic(NetSpec(name="mlp", hidden=(7, 7)), (29,), 2)
    assert not list(critic.encoder.parameters())
    assert critic.head.net[0].in_features == 31 and critic.head.net[-1].out_features == 1


def test_a_layout_is_never_guessed_from_the_vector_length() -> None:
    """29 values are the default preset's size, but a custom 29-value layout is not it: nets
    that read sensor groups need the layout given."""
    with pytest.raises(ConfigError, match="needs their layout: set obs_keys="):
        build_q_network(NetSpec(name="fusion", hidden=(8,)), (29,), 5)
    with pytest.raises(ConfigError, match=r"obs_keys='paper' give \d+ values, the env 29"):
        build_q_network(NetSpec(name="fusion", hidden=(8,), obs_keys="paper"), (29,), 5)


def test_the_image_attention_map_carries_each_positions_coordinates() -> None:
    """With ``attention_coords`` the last two channels of position (row r, column c) of the
    H' x W' map are (x, y) = (-1 + 2c / (W' - 1), -1 + 2r / (H' - 1)), so the attended context
    holds the attention-weighted mean position; without, the map is the CNN's alone."""
    torch.manual_seed(0)
    images = torch.randint(0, 256, (1, 2, 64, 64, 3), dtype=torch.uint8)
    encoder, core = build_recurrent(NetSpec(name="soft_attention", hidden=(8,)), (64, 64, 3))
    maps = encoder(images)  # (T, B, C + 2, N): a 4 x 4 map of 64 x 64 images
    assert maps.shape == (1, 2, 34, 16) and core.channels == 34
    xy = maps[0, 0, -2:].reshape(2, 4, 4)
    steps = torch.tensor([-1.0, -1.0 / 3.0, 1.0 / 3.0, 1.0])
    assert torch.allclose(xy[0], steps.expand(4, 4)) and torch.allclose(
        xy[1], steps[:, None].expand(4, 4)
    )
    context, weights = core.attention(maps[0], torch.zeros(2, core.hidden))
    assert torch.allclose(context[:, -2:], weights @ maps[0, 0, -2:].T, atol=1e-6)
    plain, _ = build_recurrent(
        NetSpec(name="soft_attention", hidden=(8,), attention_coords=False), (64, 64, 3)
    )
    assert plain(images).shape == (1, 2, 32, 16)


def test_the_attention_dashboard_reaches_the_context_exactly_whatever_the_weights() -> None:
    """With ``attention_dashboard=6`` every position of the map ends with the same 16
    channels, the embedding of the bottom 6 rows' column means: any softmax-weighted sum of
    the positions returns them unchanged, and they follow those rows, not the rest."""
    torch.manual_seed(0)
    spec = NetSpec(name="soft_attention", hidden=(8,), attention_dashboard=6)
    encoder, core = build_recurrent(spec, (64, 64, 3))
    images = torch.randint(0, 256, (1, 2, 64, 64, 3), dtype=torch.uint8)
    maps = encoder(images)
    assert maps.shape == (1, 2, 34 + DASHBOARD_CHANNELS, 16) and core.channels == 50
    panel = maps[0, :, -DASHBOARD_CHANNELS:]
    assert torch.equal(panel, panel[:, :, :1].expand_as(panel))
    rows = images[0, :, -6:].float().div(255.0).mean(dim=(1, 3))
    assert torch.allclose(panel[:, :, 0], encoder.encoder.dashboard(rows), atol=1e-6)
    weights = torch.softmax(torch.randn(2, 16), dim=1)
    mixed = torch.bmm(maps[0], weights.unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(mixed[:, -DASHBOARD_CHANNELS:], panel[:, :, 0], atol=1e-5)
    above = images.clone()
    above[:, :, :-6] = 0
    assert torch.allclose(encoder(above)[0, :, -DASHBOARD_CHANNELS:], panel, atol=1e-6)
    with pytest.raises(ConfigError, match="attention_dashboard=70 rows, but the image is 64"):
        build_recurrent(NetSpec("soft_attention", attention_dashboard=70), (64, 64, 3))
    with pytest.raises(ConfigError, match="attention_dashboard must be >= 0"):
        NetSpec("soft_attention", attention_dashboard=-1)


def test_a_glimpse_dashboard_is_built_to_the_image_width_and_checked_against_its_height() -> None:
    spec = NetSpec("glimpse", hidden=(16,), rnn_hidden=8, glimpse_patch=4, glimpse_dashboard=6)
    _, core = build_recurrent(spec, (32, 48, 3))
    assert core.dashboard.in_features == 48 and core.dashboard.out_features == 16
    _, plain = build_recurrent(NetSpec("glimpse", hidden=(16,), rnn_hidden=8), (32, 48, 3))
    assert plain.dashboard is None
    with pytest.raises(ConfigError, match="glimpse_dashboard=40 rows, but the image is 32"):
        build_recurrent(NetSpec("glimpse", hidden=(16,), glimpse_dashboard=40), (32, 48, 3))
    with pytest.raises(ConfigError, match="glimpse_dashboard must be >= 0"):
        NetSpec("glimpse", glimpse_dashboard=-1)
