"""ReplayBuffer: circular storage, seeded sampling, terminated vs truncated, state round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kerb.buffers.replay import ReplayBuffer


def filled(capacity: int = 10, n_batches: int = 3, b: int = 4, seed: int = 0) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, (2,), np.float32, (3,), np.float32, seed=seed)
    for k in range(n_batches):
        ids = np.arange(k * b, (k + 1) * b, dtype=np.float32)
        obs = np.stack([ids, -ids], axis=1)
        buf.add_batch(obs, np.repeat(ids[:, None], 3, 1), ids, obs + 0.5, ids % 2 == 1)
    return buf


def test_shapes_dtypes_and_sampling() -> None:
    buf = filled(capacity=100)
    assert len(buf) == 12 and buf.pos == 12
    batch = buf.sample(7)
    assert set(batch) == {"obs", "action", "reward", "next_obs", "terminated"}
    assert batch["obs"].shape == (7, 2) and batch["obs"].dtype == torch.float32
    assert batch["action"].shape == (7, 3) and batch["next_obs"].shape == (7, 2)
    assert batch["reward"].shape == (7,) and batch["reward"].dtype == torch.float32
    assert batch["terminated"].dtype == torch.float32
    # each sampled row is one consistent transition
    ids = batch["obs"][:, 0]
    torch.testing.assert_close(batch["reward"], ids)
    torch.testing.assert_close(batch["next_obs"][:, 0], ids + 0.5)
    torch.testing.assert_close(batch["terminated"], (ids % 2 == 1).float())

    tiles = ReplayBuffer(5, (4, 4, 3), np.uint8, (), np.int64, seed=0)
    tiles.add_batch(
        np.ones((2, 4, 4, 3), np.uint8),
        np.array([3, 1]),
        np.zeros(2),
        np.ones((2, 4, 4, 3), np.uint8),
        np.zeros(2, bool),
    )
    b = tiles.sample(3)
    assert b["obs"].dtype == torch.uint8 and b["action"].dtype == torch.int64
    assert b["action"].shape == (3,)


def test_circular_overwrite_keeps_the_latest() -> None:
    buf = filled(capacity=10, n_batches=3, b=4)  # 12 transitions into 10 slots
    assert len(buf) == 10 and buf.pos == 2
    assert set(buf.reward.tolist()) == set(range(2, 12))
    assert buf.reward[0] == 10 and buf.reward[1] == 11  # wrapped around
    recent = buf.recent(5)
    np.testing.assert_array_equal(recent["reward"].numpy(), [7, 8, 9, 10, 11])
    big = ReplayBuffer(3, (1,), np.float32, (), np.int64)
    big.add_batch(
        np.arange(5.0)[:, None], np.arange(5), np.arange(5.0), np.zeros((5, 1)), np.zeros(5)
    )
    assert len(big) == 3 and sorted(big.reward.tolist()) == [2.0, 3.0, 4.0]
    np.testing.assert_array_equal(big.recent(3)["reward"].numpy(), [2.0, 3.0, 4.0])


def test_sampling_follows_the_seed() -> None:
    a, b, c = filled(seed=5), filled(seed=5), filled(seed=6)
    x, y, z = a.sample(32), b.sample(32), c.sample(32)
    assert torch.equal(x["obs"], y["obs"])
    assert not torch.equal(x["obs"], z["obs"])


def test_terminated_and_truncated_are_stored_apart() -> None:
    """A truncated transition keeps its bootstrap: terminated False, next_obs the final obs."""
    buf = ReplayBuffer(4, (1,), np.float32, (), np.int64)
    obs = np.array([[0.0], [1.0]], np.float32)
    final = np.array([[10.0], [11.0]], np.float32)  # true final observations
    terminated = np.array([True, False])  # env 1 was truncated, not terminated
    buf.add_batch(obs, np.array([0, 1]), np.array([-10.0, 1.0]), final, terminated)
    batch = buf.recent(2)
    np.testing.assert_array_equal(batch["terminated"].numpy(), [1.0, 0.0])
    np.testing.assert_array_equal(batch["next_obs"].numpy(), final)


def test_state_round_trip_continues_sampling() -> None:
    buf = filled(capacity=10, seed=3)
    buf.sample(4)
    state = buf.state()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in state.values())
    expected = buf.sample(16)
    other = ReplayBuffer(10, (2,), np.float32, (3,), np.float32, seed=99)
    other.load_state(state)
    assert len(other) == len(buf) and other.pos == buf.pos
    got = other.sample(16)
    for k in expected:
        assert torch.equal(expected[k], got[k]), k
    partial = filled(capacity=50, n_batches=1, seed=3)
    again = ReplayBuffer(50, (2,), np.float32, (3,), np.float32)
    again.load_state(partial.state())
    assert len(again) == 4 and again.pos == 4


def test_load_state_rejects_mismatches() -> None:
    state = filled(capacity=10).state()
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(20, (2,), np.float32, (3,), np.float32).load_state(state)
    with pytest.raises(ValueError, match="'obs'"):
        ReplayBuffer(10, (3,), np.float32, (3,), np.float32).load_state(state)
    with pytest.raises(ValueError, match="dtype"):
        ReplayBuffer(10, (2,), np.float64, (3,), np.float32).load_state(state)
    del state["rng"]
    with pytest.raises(ValueError, match="rng"):
        ReplayBuffer(10, (2,), np.float32, (3,), np.float32).load_state(state)


def test_add_batch_checks_shapes_and_empty_sample_fails() -> None:
    buf = ReplayBuffer(10, (2,), np.float32, (3,), np.float32)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    with pytest.raises(ValueError, match="actions"):
        buf.add_batch(
            np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2), np.zeros((2, 2)), np.zeros(2)
        )


def test_a_million_sensor_transitions_fit() -> None:
    buf = ReplayBuffer(1_000_000, (29,), np.float32, (3,), np.float32)
    assert buf.nbytes < 260e6  # two 116 MB observation arrays, actions, rewards, flags
