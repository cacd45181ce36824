"""DAgger over pixels: a CNN regression network fit to an image-to-steering map, labels kept
as uint8, warm-started refits, and unknown compositions refused."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from kerb.agents.dagger import DAggerAgent, DAggerConfig
from kerb.agents.imitation import BCConfig, train_regression
from kerb.errors import ConfigError

SIZE = 48


def stripe_images(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Images with one bright vertical stripe; the label steers towards it: its column
    mapped linearly onto [-1, 1]."""
    rng = np.random.default_rng(seed)
    cols = rng.integers(2, SIZE - 2, n)
    images = rng.integers(0, 40, (n, SIZE, SIZE, 3)).astype(np.uint8)
    for i, c in enumerate(cols):
        images[i, :, c - 1 : c + 2] = 255
    labels = ((cols - 2) / (SIZE - 5) * 2.0 - 1.0).astype(np.float32)[:, None]
    return images, labels


def pixel_agent(cfg: DAggerConfig) -> DAggerAgent:
    obs_space = gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
    act_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    return DAggerAgent(obs_space, act_space, cfg, num_envs=4)


def test_a_cnn_learns_where_the_stripe_is() -> None:
    torch.manual_seed(0)
    agent = pixel_agent(DAggerConfig(net="cnn", device="cpu"))
    images, labels = stripe_images(768, seed=1)
    fit = BCConfig(hidden=(32,), epochs=60, patience=10, lr=2e-3)
    model, history = train_regression(images, labels, fit, np.array([-1.0]), np.array([1.0]),
                                      init_model=agent.model)  # fmt: skip
    test_images, test_labels = stripe_images(128, seed=2)
    with torch.no_grad():
        pred = model(torch.as_tensor(test_images)).numpy()
    baseline = float(np.mean((test_labels - test_labels.mean()) ** 2))
    assert float(np.mean((pred - test_labels) ** 2)) < 0.1 * baseline
    # The network it started from is left as it was (the refit trains a copy).
    pairs = zip(model.parameters(), agent.model.parameters(), strict=True)
    assert not all(torch.equal(a, b) for a, b in pairs)


def test_pixel_labels_are_kept_as_uint8_and_refits_warm_start() -> None:
    cfg = DAggerConfig(net="cnn", device="cpu", rounds=2, round_steps=8, warm_start=True,
                       regression=BCConfig(hidden=(16,), epochs=1, patience=1))  # fmt: skip
    agent = pixel_agent(cfg)
    images, labels = stripe_images(4, seed=3)
    agent.bind_expert(lambda: labels)
    for _ in range(2):
        agent.act(images, explore=True)
        agent.observe(images, labels, np.zeros(4), images, np.zeros(4, bool), np.zeros(4, bool))
    assert agent.labels.as_arrays()[0].dtype == np.uint8
    assert agent._refit_start() is agent.model
    before = [p.detach().clone() for p in agent.model.parameters()]
    metrics = agent.update()
    assert metrics["charts/labels"] == 8
    pairs = zip(agent.model.parameters(), before, strict=True)
    moved = max(float((p.detach() - q).abs().max()) for p, q in pairs)
    assert 0 < moved < 0.1  # one small epoch away from the previous weights, not fresh ones
    state = agent.buffer_state()
    again = pixel_agent(cfg)
    again.load_buffer_state(state)
    assert again.labels.as_arrays()[0].dtype == np.uint8


def test_an_unknown_network_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="unknown net 'vit'"):
        DAggerConfig(net="vit")


def test_a_glimpse_student_acts_on_its_patches_alone() -> None:
    """The deployed glimpse policy (agent.policy(), as exported) reads only its patches: at
    the zero state it looks at the centre, so pixels outside the central 32 x 32 (the coarsest
    of 3 scales of 8) change nothing, and one pixel inside does."""
    agent = pixel_agent(DAggerConfig(net="glimpse", device="cpu", seed=2))
    policy = agent.policy().eval()
    images, _ = stripe_images(3, seed=4)
    state = torch.zeros(3, policy.net.core.state_size)
    with torch.no_grad():
        action, next_state = policy(torch.as_tensor(images), state)
        outside = images.copy()
        border = np.ones((SIZE, SIZE), bool)
        border[8:40, 8:40] = False
        outside[:, border] = 255 - outside[:, border]
        assert torch.equal(policy(torch.as_tensor(outside), state)[0], action)
        inside = images.copy()
        inside[:, 24, 24] = 255 - inside[:, 24, 24]
        assert not torch.equal(policy(torch.as_tensor(inside), state)[0], action)
    assert next_state.shape == state.shape
