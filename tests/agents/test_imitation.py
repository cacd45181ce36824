"""Behaviour cloning's regression network, the supervision schedule, mixing and aggregation."""

import numpy as np
import pytest
import torch

import kerb
from kerb.agents.demos import expert_to_env_actions
from kerb.agents.experts import PController
from kerb.agents.imitation import (
    BCConfig,
    DAggerAggregate,
    MixingSchedule,
    mixed_actions,
    predict_actions,
    split_indices,
    train_regression,
)

LOW = np.array([-1.0, 0.0])
HIGH = np.array([1.0, 1.0])
A = np.array([[0.5, -0.3, 0.2, 0.1], [0.2, 0.4, -0.3, 0.1]])
B = np.array([0.0, 0.5])


def linear_expert(obs: np.ndarray) -> np.ndarray:
    """A known expert: actions = clip(A obs + b) inside the box [-1, 1] x [0, 1]."""
    return np.clip(obs @ A.T + B, LOW, HIGH).astype(np.float32)


def test_regression_fits_a_linear_expert() -> None:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (1200, 4)).astype(np.float32)
    cfg = BCConfig(hidden=(64, 64), lr=3e-3, batch_size=64, epochs=150, patience=20)
    model, hist = train_regression(obs, linear_expert(obs), cfg, LOW, HIGH)
    assert hist.best_val_loss < 1e-3
    assert hist.val_loss[0] > 10 * hist.best_val_loss  # it learnt, from a poor start
    assert len(hist.train_index) == 1080 and len(hist.val_index) == 120
    fresh = rng.uniform(-1, 1, (500, 4)).astype(np.float32)
    pred = predict_actions(model, fresh)
    assert pred.shape == (500, 2) and pred.dtype == np.float32
    assert np.all(pred >= LOW) and np.all(pred <= HIGH)
    assert float(np.mean((pred - linear_expert(fresh)) ** 2)) < 2e-3
    assert not model.training


def test_early_stopping_restores_the_best_epoch() -> None:
    rng = np.random.default_rng(1)
    obs = rng.uniform(-1, 1, (200, 4)).astype(np.float32)
    noise = rng.uniform(-1, 1, (200, 2)).astype(np.float32)  # nothing to learn: val stalls
    cfg = BCConfig(hidden=(128, 128), lr=3e-3, batch_size=32, epochs=500, patience=5)
    model, hist = train_regression(obs, noise, cfg, -np.ones(2), np.ones(2))
    assert hist.stopped_early
    assert hist.epochs_run < 500
    assert hist.epochs_run == hist.best_epoch + cfg.patience + 1
    assert hist.best_val_loss == min(hist.val_loss)
    val = torch.as_tensor(obs[hist.val_index])
    with torch.no_grad():
        again = float(((model(val) - torch.as_tensor(noise[hist.val_index])) ** 2).mean())
    assert again == pytest.approx(hist.best_val_loss, rel=1e-5)


def test_training_is_seeded() -> None:
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (300, 4)).astype(np.float32)
    cfg = BCConfig(hidden=(16,), epochs=5, batch_size=50, seed=3)
    m1, h1 = train_regression(obs, linear_expert(obs), cfg, LOW, HIGH)
    m2, h2 = train_regression(obs, linear_expert(obs), cfg, LOW, HIGH)
    assert h1.val_loss == h2.val_loss
    for p, q in zip(m1.parameters(), m2.parameters(), strict=True):
        assert torch.equal(p, q)
    _, h3 = train_regression(
        obs, linear_expert(obs), BCConfig(**{**vars(cfg), "seed": 4}), LOW, HIGH
    )
    assert h3.val_loss != h1.val_loss


def test_split_by_sample_and_by_episode() -> None:
    train, val = split_indices(100, 0.25, seed=0)
    assert len(train) == 75 and len(val) == 25
    assert np.array_equal(np.sort(np.concatenate([train, val])), np.arange(100))
    starts = np.zeros(100, bool)
    starts[::10] = True  # 10 episodes of 10 steps
    train, val = split_indices(100, 0.2, seed=0, episode_starts=starts)
    assert len(val) == 20 and len(train) == 80
    held = np.unique(val // 10)
    assert len(held) == 2 and np.array_equal(
        val, np.concatenate([np.arange(e * 10, e * 10 + 10) for e in held])
    )
    with pytest.raises(ValueError, match="2 episodes"):
        split_indices(10, 0.2, 0, episode_starts=np.eye(1, 10, dtype=bool)[0])


def test_bad_inputs_and_configs_are_named() -> None:
    obs = np.zeros((10, 4), np.float32)
    with pytest.raises(ValueError, match="box"):
        train_regression(obs, np.full((10, 2), 2.0), BCConfig(), LOW, HIGH)
    with pytest.raises(ValueError, match=r"actions \(N, 2\)"):
        train_regression(obs, np.zeros((9, 2)), BCConfig(), LOW, HIGH)
    with pytest.raises(ValueError, match="finite"):
        train_regression(np.full((10, 4), np.nan), np.zeros((10, 2)), BCConfig(), LOW, HIGH)
    for bad in ({"val_fraction": 0.0}, {"patience": 0}, {"lr": -1.0}, {"hidden": (0,)}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            BCConfig(**bad)


# --- schedule and mixing ----------------------------------------------------------------------


def test_linear_schedule_by_hand() -> None:
    sched = MixingSchedule(rounds=5, kind="linear")
    np.testing.assert_allclose(sched.values(), [1.0, 0.75, 0.5, 0.25, 0.0])
    assert sched(7) == 0.0


def test_exponential_schedule_reaches_zero() -> None:
    sched = MixingSchedule(rounds=5, kind="exponential", decay=0.5)
    # (0.5^i - 1/16) / (15/16)
    np.testing.assert_allclose(sched.values(), [1.0, 7 / 15, 3 / 15, 1 / 15, 0.0])
    long = MixingSchedule(rounds=20, kind="exponential", decay=0.8).values()
    assert long[0] == 1.0 and long[-1] == 0.0
    assert np.all(np.diff(long) < 0)


def test_bad_schedules_are_named() -> None:
    with pytest.raises(ValueError, match="rounds"):
        MixingSchedule(rounds=1)
    with pytest.raises(ValueError, match="kind"):
        MixingSchedule(rounds=3, kind="cosine")
    with pytest.raises(ValueError, match="decay"):
        MixingSchedule(rounds=3, kind="exponential", decay=1.0)
    with pytest.raises(ValueError, match="round index"):
        MixingSchedule(rounds=3)(-1)


def test_mixing_uses_the_expert_with_probability_epsilon() -> None:
    n = 20_000
    expert = np.tile([[1.0, 1.0]], (n, 1))
    model = np.tile([[-1.0, 0.0]], (n, 1))
    actions, used = mixed_actions(expert, model, 0.3, np.random.default_rng(0))
    se = np.sqrt(0.3 * 0.7 / n)
    assert abs(used.mean() - 0.3) < 4 * se
    np.testing.assert_array_equal(actions[used], expert[used])
    np.testing.assert_array_equal(actions[~used], model[~used])
    rng = np.random.default_rng(1)
    assert mixed_actions(expert[:50], model[:50], 1.0, rng)[1].all()
    assert not mixed_actions(expert[:50], model[:50], 0.0, rng)[1].any()
    with pytest.raises(ValueError, match="epsilon"):
        mixed_actions(expert, model, 1.5, rng)
    with pytest.raises(ValueError, match=r"\(B, A\)"):
        mixed_actions(expert, model[:10], 0.5, rng)


# --- aggregation --------------------------------------------------------------------------------


def test_aggregate_grows_and_returns_everything() -> None:
    agg = DAggerAggregate((3,), 2)
    rng = np.random.default_rng(0)
    batches = [(rng.standard_normal((7, 3)), rng.standard_normal((7, 2))) for _ in range(10)]
    for i, (o, a) in enumerate(batches):
        agg.append(o, a, round_index=i // 5)
    assert len(agg) == 70
    obs, labels = agg.as_arrays()
    np.testing.assert_allclose(obs, np.concatenate([o for o, _ in batches]), rtol=1e-6)
    np.testing.assert_allclose(labels, np.concatenate([a for _, a in batches]), rtol=1e-6)
    assert labels.dtype == np.float32
    assert agg.rounds.tolist() == [0] * 35 + [1] * 35
    obs[:] = 0.0  # a copy: the aggregate is untouched
    assert np.abs(agg.as_arrays()[0]).sum() > 0
    with pytest.raises(ValueError, match="labels"):
        agg.append(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        agg.append(np.zeros((1, 3)), np.full((1, 2), np.inf))


def test_one_dagger_round_on_the_vector_env_labels_every_visited_state() -> None:
    """The pieces together: the vector env drives a mix of expert and (untrained) model, and
    every visited observation is labelled with the expert's action."""
    env = kerb.make_vec("kerb/LaneKeeping-v0", 4, track="oval", pedal=True)
    expert = PController()
    low, high = env.single_action_space.low, env.single_action_space.high
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (64, env.single_observation_space.shape[0])).astype(np.float32)
    model, _ = train_regression(
        obs, np.zeros((64, 2), np.float32), BCConfig(hidden=(8,), epochs=1), low, high
    )
    agg = DAggerAggregate(env.single_observation_space.shape, 2)
    o, _ = env.reset(seed=0)
    expert_steps = 0
    for _ in range(50):
        label = expert_to_env_actions(expert.act(env.scr_sensors()), pedal=True)
        agg.append(o, label, round_index=1)
        act, used = mixed_actions(label, predict_actions(model, o), 0.5, rng)
        expert_steps += int(used.sum())
        o, *_ = env.step(act)
    x, y = agg.as_arrays()
    assert x.shape == (200, env.single_observation_space.shape[0]) and y.shape == (200, 2)
    assert np.all(y >= low) and np.all(y <= high)
    assert 60 < expert_steps < 140  # Binomial(200, 0.5)
