"""Recurrent cores: the core contract, hidden-state resets at episode starts, SequenceEncoder."""

from __future__ import annotations

import pytest
import torch

from kerb.nets.fusion import SensorFusion, sensor_groups
from kerb.nets.mlp import MLPEncoder
from kerb.nets.recurrent import RecurrentCore, SequenceEncoder, reset_where

T, B, IN, H = 6, 3, 5, 7


def test_reset_where_zeroes_rows() -> None:
    state = torch.arange(6.0).reshape(3, 2)
    out = reset_where(state, torch.tensor([False, True, False]))
    torch.testing.assert_close(out, torch.tensor([[0.0, 1.0], [0.0, 0.0], [4.0, 5.0]]))


@pytest.mark.parametrize(("kind", "state_size"), [("lstm", 2 * H), ("gru", H)])
def test_contract_shapes(kind: str, state_size: int) -> None:
    torch.manual_seed(0)
    core = RecurrentCore(IN, H, kind)
    assert core.state_size == state_size and core.out_dim == H
    state = core.initial_state(B)
    assert state.shape == (B, state_size) and float(state.abs().sum()) == 0.0
    x = torch.randn(T, B, IN)
    y, final, info = core(x, state, torch.zeros(T, B, dtype=torch.bool))
    assert y.shape == (T, B, H) and final.shape == (B, state_size)
    assert set(info) == {"states"} and info["states"].shape == (T, B, state_size)
    torch.testing.assert_close(info["states"][-1], final, rtol=0, atol=0)
    torch.testing.assert_close(info["states"][..., :H], y, rtol=0, atol=0)  # h leads the state


@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_reset_at_a_start_equals_a_fresh_run(kind: str) -> None:
    torch.manual_seed(1)
    core = RecurrentCore(IN, H, kind)
    x = torch.randn(T, B, IN)
    state0 = torch.randn(B, core.state_size)
    starts = torch.zeros(T, B, dtype=torch.bool)
    starts[3, 1] = True
    y, _, info = core(x, state0, starts)
    # The whole batch continued from the state after step 2 with row 1 zeroed: bit for bit.
    resumed = info["states"][2].clone()
    resumed[1] = 0.0
    y_resumed, _, _ = core(x[3:], resumed, torch.zeros(T - 3, B, dtype=torch.bool))
    torch.testing.assert_close(y[3:], y_resumed, rtol=0, atol=0)
    # Row 1 alone from the zero state at t = 3.
    y_fresh, _, _ = core(x[3:, 1:2], core.initial_state(1), torch.zeros(T - 3, 1, dtype=torch.bool))
    torch.testing.assert_close(y[3:, 1:2], y_fresh, rtol=1e-6, atol=1e-6)
    # Without the start the carried state changes the outputs from t = 3 on.
    y_carry, _, _ = core(x, state0, torch.zeros(T, B, dtype=torch.bool))
    torch.testing.assert_close(y_carry[:3], y[:3], rtol=0, atol=0)
    torch.testing.assert_close(y_carry[:, [0, 2]], y[:, [0, 2]], rtol=0, atol=0)
    assert float((y_carry[3:, 1] - y[3:, 1]).detach().abs().max()) > 1e-4


def test_start_at_step_zero_ignores_the_given_state() -> None:
    torch.manual_seed(2)
    core = RecurrentCore(IN, H, "lstm")
    x = torch.randn(T, B, IN)
    starts = torch.zeros(T, B, dtype=torch.bool)
    starts[0] = True
    y_noise, _, _ = core(x, torch.randn(B, core.state_size), starts)
    y_zero, _, _ = core(x, core.initial_state(B), starts)
    torch.testing.assert_close(y_noise, y_zero, rtol=0, atol=0)


def test_reset_cuts_the_gradient_to_earlier_steps() -> None:
    torch.manual_seed(3)
    core = RecurrentCore(IN, H, "gru")
    x = torch.randn(T, B, IN, requires_grad=True)
    starts = torch.zeros(T, B, dtype=torch.bool)
    starts[3, 1] = True
    y, _, _ = core(x, core.initial_state(B), starts)
    (grad,) = torch.autograd.grad(y[3:, 1].sum(), x)
    assert float(grad[:3, 1].abs().sum()) == 0.0  # before the start
    assert float(grad[3:, 1].abs().min()) > 0.0
    assert float(grad[:, [0, 2]].abs().sum()) == 0.0  # other episodes


def test_stepping_one_at_a_time_matches_the_sequence() -> None:
    torch.manual_seed(4)
    core = RecurrentCore(IN, H, "lstm")
    x = torch.randn(T, B, IN)
    starts = torch.rand(T, B) < 0.3
    y, final, _ = core(x, core.initial_state(B), starts)
    state = core.initial_state(B)
    for t in range(T):
        y_t, state, _ = core(x[t : t + 1], state, starts[t : t + 1])
        torch.testing.assert_close(y_t[0], y[t], rtol=0, atol=0)
    torch.testing.assert_close(state, final, rtol=0, atol=0)


def test_core_errors() -> None:
    with pytest.raises(ValueError, match="unknown recurrent core 'rnn'; choose one of lstm, gru"):
        RecurrentCore(IN, H, "rnn")
    core = RecurrentCore(IN, H)
    state, starts = core.initial_state(B), torch.zeros(T, B, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"expects x \(T, B, 5\), got \(3, 5\)"):
        core(torch.randn(B, IN), state, starts)
    with pytest.raises(ValueError, match=r"expects state \(3, 14\), got \(3, 7\)"):
        core(torch.randn(T, B, IN), torch.zeros(B, H), starts)
    with pytest.raises(ValueError, match=r"expects starts \(6, 3\), got \(3,\)"):
        core(torch.randn(T, B, IN), state, torch.zeros(B, dtype=torch.bool))


def test_sequence_encoder_on_tensors() -> None:
    torch.manual_seed(5)
    enc = MLPEncoder((4,), (8,))
    seq = SequenceEncoder(enc)
    x = torch.randn(T, B, 4)
    y = seq(x)
    assert seq.out_dim == 8 and y.shape == (T, B, 8)
    for t in range(T):
        torch.testing.assert_close(y[t], enc(x[t]), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match=r"time-major tensors \(T, B, ...\)"):
        seq(torch.randn(4))


def test_sequence_encoder_on_dicts_feeds_a_core() -> None:
    torch.manual_seed(6)
    fusion = SensorFusion(
        29, sensor_groups("default"), embed_dim=8, out_dim=16, image_shape=(36, 36, 3)
    )
    seq = SequenceEncoder(fusion)
    obs = {
        "image": torch.randint(0, 256, (2, B, 36, 36, 3), dtype=torch.uint8),
        "sensors": torch.rand(2, B, 29),
    }
    feats = seq(obs)
    assert feats.shape == (2, B, 16)
    step1 = fusion({"image": obs["image"][1], "sensors": obs["sensors"][1]})
    torch.testing.assert_close(feats[1], step1, rtol=1e-6, atol=1e-6)
    core = RecurrentCore(seq.out_dim, 12)
    y, _, _ = core(feats, core.initial_state(B), torch.zeros(2, B, dtype=torch.bool))
    assert y.shape == (2, B, 12)
    with pytest.raises(ValueError, match="one \\(T, B\\) for every key"):
        seq({"image": obs["image"], "sensors": torch.rand(1, B, 29)})
