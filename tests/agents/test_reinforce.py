"""REINFORCE with a baseline: values, masking, gradient signs and a toy Gaussian policy."""

from __future__ import annotations

import pytest
import torch

from kerb.agents.losses import reinforce_loss


def test_reinforce_loss_values_and_metrics() -> None:
    log_prob = torch.tensor([[-1.0, -2.0], [-0.5, -3.0]])
    returns = torch.tensor([[1.0, 0.0], [2.0, -1.0]])
    baseline = torch.tensor([[0.5, 0.5], [1.0, 0.0]])
    loss, metrics = reinforce_loss(log_prob, returns, baseline)
    advantage = returns - baseline
    policy = -(log_prob * advantage).mean()
    regression = advantage.square().mean()
    assert loss.item() == pytest.approx((policy + regression).item())
    assert metrics["losses/reinforce"].item() == pytest.approx(policy.item())
    assert metrics["losses/baseline"].item() == pytest.approx(regression.item())
    assert metrics["charts/advantage_mean"].item() == pytest.approx(advantage.mean().item())
    assert all(m.ndim == 0 and not m.requires_grad for m in metrics.values())


def test_reinforce_loss_masks_entries() -> None:
    log_prob = torch.tensor([-1.0, -2.0, -4.0])
    returns = torch.tensor([1.0, 3.0, 100.0])
    baseline = torch.tensor([0.0, 1.0, -50.0])
    mask = torch.tensor([True, True, False])
    loss, metrics = reinforce_loss(log_prob, returns, baseline, mask)
    kept, _ = reinforce_loss(log_prob[:2], returns[:2], baseline[:2])
    assert loss.item() == pytest.approx(kept.item())
    assert metrics["charts/advantage_mean"].item() == pytest.approx(1.5)
    float_loss, _ = reinforce_loss(log_prob, returns, baseline, mask.float())
    assert float_loss.item() == pytest.approx(kept.item())
    with pytest.raises(ValueError, match="shape"):
        reinforce_loss(log_prob, returns[:2], baseline)


def test_reinforce_gradients_have_the_advantage_sign() -> None:
    log_prob = torch.zeros(4, requires_grad=True)
    returns = torch.tensor([2.0, -1.0, 0.5, 3.0], requires_grad=True)
    baseline = torch.tensor([1.0, 1.0, 1.0, 3.5], requires_grad=True)
    mask = torch.tensor([1.0, 1.0, 1.0, 0.0])
    loss, _ = reinforce_loss(log_prob, returns, baseline, mask)
    loss.backward()
    advantage = (returns - baseline).detach()
    assert torch.allclose(log_prob.grad, -advantage * mask / 3)
    assert torch.equal(torch.sign(log_prob.grad[:3]), -torch.sign(advantage[:3]))
    assert log_prob.grad[3].item() == 0.0
    assert returns.grad is None
    assert torch.allclose(baseline.grad, 2 * (baseline - returns).detach() * mask / 3)


def test_reinforce_moves_a_gaussian_policy_towards_the_best_action() -> None:
    torch.manual_seed(0)
    mean = torch.zeros((), requires_grad=True)
    value = torch.zeros((), requires_grad=True)
    optimiser = torch.optim.SGD([mean, value], lr=0.05)
    std = 0.5
    for _ in range(300):
        action = mean.detach() + std * torch.randn(64)
        log_prob = torch.distributions.Normal(mean, std).log_prob(action)
        returns = -((action - 2.0) ** 2)
        loss, _ = reinforce_loss(log_prob, returns, value.expand(64))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert mean.item() == pytest.approx(2.0, abs=0.2)
    assert value.item() == pytest.approx(-(std**2), abs=0.2)
