"""SequenceReplay: consecutive windows of one stream, circular validity, episode starts, true
final observations, stored vs zero initial states, seeding, checkpoint round trip, errors."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pytest
import safetensors.numpy
from hypothesis import given, settings
from hypothesis import strategies as st

from kerb.buffers import SequenceReplay

S = 3  # recurrent state size of the stored-mode buffers


def make(
    capacity: int = 40,
    num_envs: int = 2,
    seq_len: int = 4,
    burn_in: int = 0,
    mode: str = "zero",
    state_size: int = S,
    seed: int = 0,
) -> SequenceReplay:
    return SequenceReplay(
        capacity,
        num_envs,
        (2,),
        np.float32,
        (),
        np.int64,
        state_size=state_size,
        seq_len=seq_len,
        burn_in=burn_in,
        mode=mode,
        seed=seed,
    )


def fill(
    buf: SequenceReplay,
    steps: range,
    term: Mapping[int, set[int]] | None = None,
    trunc: Mapping[int, set[int]] | None = None,
) -> None:
    """Write steps k of every stream e: obs [e, k], action k, reward 100 e + k, state
    [e, k, 7]. Where step k ends an episode (k in term[e] or trunc[e]) next_obs is the final
    observation [e, k + 0.5]; otherwise it is the next observation [e, k + 1]."""
    term, trunc = term or {}, trunc or {}
    e = np.arange(buf.num_envs, dtype=np.float32)
    for k in steps:
        te = np.array([k in term.get(i, set()) for i in range(buf.num_envs)])
        tr = np.array([k in trunc.get(i, set()) for i in range(buf.num_envs)])
        obs = np.stack([e, np.full_like(e, k)], axis=1)
        next_obs = np.stack([e, k + np.where(te | tr, 0.5, 1.0)], axis=1)
        state = np.stack([e, np.full_like(e, k), np.full_like(e, 7.0)], axis=1)
        buf.add(obs, np.full(buf.num_envs, k), 100 * e + k, next_obs, te, tr, state)


def check_windows(batch: dict[str, np.ndarray], window: int) -> tuple[np.ndarray, np.ndarray]:
    """Assert each window is consecutive steps of one stream; return its (env, first step)."""
    obs = batch["obs"]
    env, step = obs[..., 0], obs[..., 1]
    assert obs.shape[0] == window
    np.testing.assert_array_equal(env, np.broadcast_to(env[0], env.shape))
    np.testing.assert_array_equal(np.diff(step, axis=0), np.ones_like(step[1:]))
    np.testing.assert_array_equal(batch["action"], step.astype(np.int64))
    np.testing.assert_array_equal(batch["reward"], 100 * env + step)
    return env[0].astype(int), step[0].astype(int)


def test_windows_are_consecutive_steps_of_one_stream() -> None:
    buf = make(capacity=40, seq_len=4, burn_in=2)
    fill(buf, range(15))
    assert len(buf) == 30 and buf.num_windows == 2 * (15 - 6 + 1)
    batch = buf.sample(64)
    assert batch["obs"].shape == (6, 64, 2) and batch["obs"].dtype == np.float32
    assert batch["next_obs"].shape == (6, 64, 2)
    assert batch["action"].shape == (6, 64) and batch["action"].dtype == np.int64
    for key in ("reward", "terminated", "done", "mask"):
        assert batch[key].shape == (6, 64) and batch[key].dtype == np.float32, key
    assert batch["starts"].shape == (6, 64) and batch["starts"].dtype == np.bool_
    assert batch["init_state"].shape == (64, S) and batch["init_state"].dtype == np.float32
    env, first = check_windows(batch, 6)
    assert set(env.tolist()) == {0, 1}
    assert first.min() >= 0 and first.max() <= 9
    np.testing.assert_array_equal(batch["next_obs"][..., 1], batch["obs"][..., 1] + 1)


def test_windows_stay_inside_the_held_part_after_wrapping() -> None:
    buf = make(capacity=20, seq_len=3, burn_in=1)  # 10 slots per stream, windows of 4
    fill(buf, range(6))
    assert buf.num_windows == 2 * 3
    _, first = check_windows(buf.sample(200), 4)
    assert set(first.tolist()) == {0, 1, 2}  # never the unwritten slots 6..9
    fill(buf, range(6, 23))  # 23 steps into 10 slots: steps 13..22 held
    assert len(buf) == 20 and buf.pos == 3 and buf.num_windows == 2 * 7
    batch = buf.sample(2000)
    env, first = check_windows(batch, 4)
    assert batch["obs"][..., 1].min() == 13 and batch["obs"][..., 1].max() == 22
    windows, counts = np.unique(env * 100 + first, return_counts=True)
    expected = [e * 100 + k for e in (0, 1) for k in range(13, 20)]
    np.testing.assert_array_equal(windows, expected)  # every valid window, nothing else
    assert counts.min() > 100 and counts.max() < 190  # uniform: 2000 / 14 = 143 each


def test_starts_mark_first_step_and_steps_after_episode_ends() -> None:
    buf = make(capacity=40, seq_len=5)
    term, trunc = {0: {3}, 1: {5}}, {0: {7}, 1: {2, 5}}  # env 1 step 5: both flags
    fill(buf, range(12), term, trunc)
    np.testing.assert_array_equal(np.flatnonzero(buf.starts[:12, 0]), [0, 4, 8])
    np.testing.assert_array_equal(np.flatnonzero(buf.starts[:12, 1]), [0, 3, 6])
    batch = buf.sample(300)
    env, first = check_windows(batch, 5)
    step = batch["obs"][..., 1].astype(int)
    assert set(first.tolist()) == set(range(8))
    start_steps = {0: {0, 4, 8}, 1: {0, 3, 6}}
    for n in range(300):
        e = env[n]
        ends_t = [s in term[e] for s in step[:, n]]
        ends_any = [s in term[e] | trunc[e] for s in step[:, n]]
        np.testing.assert_array_equal(
            batch["starts"][:, n], [s in start_steps[e] for s in step[:, n]]
        )
        np.testing.assert_array_equal(batch["terminated"][:, n], np.float32(ends_t))
        np.testing.assert_array_equal(batch["done"][:, n], np.float32(ends_any))


def test_next_obs_of_the_last_step_is_the_final_observation() -> None:
    buf = make(capacity=40, seq_len=4)
    fill(buf, range(8), term={0: {3}}, trunc={1: {3}})
    batch = buf.sample(100)
    obs, next_obs = batch["obs"][..., 1], batch["next_obs"][..., 1]
    ended = obs == 3
    assert ended.any()
    np.testing.assert_array_equal(next_obs[ended], 3.5)  # the stored final obs
    np.testing.assert_array_equal(next_obs[~ended], obs[~ended] + 1)
    after = np.argwhere(obs == 4)
    assert len(after) > 0
    np.testing.assert_array_equal(obs[after[:, 0], after[:, 1]], 4.0)  # reset obs kept apart
    assert np.all(batch["starts"][obs == 4])


def test_stored_mode_returns_first_step_state_and_masks_burn_in() -> None:
    buf = make(capacity=60, seq_len=2, burn_in=3, mode="stored")
    fill(buf, range(20), term={0: {5}}, trunc={1: {9}})
    batch = buf.sample(400)
    env, first = check_windows(batch, 5)
    expected = np.stack([env, first, np.full_like(first, 7)], axis=1).astype(np.float32)
    at_start = (first == 0) | ((env == 0) & (first == 6)) | ((env == 1) & (first == 10))
    assert at_start.any() and (~at_start).any()
    expected[at_start] = 0.0  # an episode's first step starts from the zero state
    np.testing.assert_array_equal(batch["init_state"], expected)
    np.testing.assert_array_equal(
        batch["mask"], np.repeat([[0.0], [0.0], [0.0], [1.0], [1.0]], 400, 1)
    )
    zero_burn = make(capacity=60, seq_len=3, burn_in=0, mode="stored")
    fill(zero_burn, range(5))
    np.testing.assert_array_equal(zero_burn.sample(8)["mask"], np.ones((3, 8), np.float32))


def test_zero_mode_returns_zero_initial_state() -> None:
    buf = make(capacity=40, seq_len=3, burn_in=2, mode="zero", state_size=5)
    fill(buf, range(10))
    batch = buf.sample(32)
    np.testing.assert_array_equal(batch["init_state"], np.zeros((32, 5), np.float32))
    assert batch["mask"][:2].sum() == 0 and batch["mask"][2:].sum() == 3 * 32
    stateless = make(capacity=40, mode="zero", state_size=0)
    fill(stateless, range(6))
    assert stateless.sample(4)["init_state"].shape == (4, 0)
    assert stateless.state is None


def test_sampling_follows_the_seed() -> None:
    a, b, c = (make(mode="stored", burn_in=1, seed=s) for s in (3, 3, 4))
    for buf in (a, b, c):
        fill(buf, range(17), term={0: {4}}, trunc={1: {8}})
    x, y, z = a.sample(32), b.sample(32), c.sample(32)
    for key in x:
        np.testing.assert_array_equal(x[key], y[key])
    assert not np.array_equal(x["obs"], z["obs"])


def test_state_dict_round_trip_resumes_identically() -> None:
    buf = make(capacity=20, seq_len=3, burn_in=1, mode="stored", seed=3)
    fill(buf, range(14), term={0: {12, 13}}, trunc={1: {13}})  # wrapped, episode ends pending
    buf.sample(5)
    state = buf.state_dict()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in state.values())
    state = safetensors.numpy.load(safetensors.numpy.save(state))  # the checkpoint format
    expected = [buf.sample(16) for _ in range(2)]
    other = make(capacity=20, seq_len=3, burn_in=1, mode="stored", seed=99)
    other.load_state_dict(state)
    assert len(other) == len(buf) == 20 and other.pos == buf.pos == 4
    for want in expected:
        got = other.sample(16)
        for key in want:
            np.testing.assert_array_equal(want[key], got[key])
    for b in (buf, other):  # the pending starts survive: step 14 begins an episode in both
        fill(b, range(14, 16))
    np.testing.assert_array_equal(other.starts[4], [True, True])
    for key in buf.state_dict():
        np.testing.assert_array_equal(buf.state_dict()[key], other.state_dict()[key])
    partial = make(capacity=40, seed=1)
    fill(partial, range(5))
    again = make(capacity=40, seed=2)
    again.load_state_dict(partial.state_dict())
    assert len(again) == 10 and again.pos == 5
    np.testing.assert_array_equal(again.sample(8)["obs"], partial.sample(8)["obs"])


def test_load_state_dict_rejects_mismatches() -> None:
    src = make(capacity=20, mode="stored")
    fill(src, range(6))
    state = src.state_dict()
    with pytest.raises(ValueError, match="'capacity'"):
        make(capacity=30, mode="stored").load_state_dict(state)
    with pytest.raises(ValueError, match="'num_envs'"):
        make(capacity=20, num_envs=4, seq_len=2, mode="stored").load_state_dict(state)
    with pytest.raises(ValueError, match="'state' has shape"):
        make(capacity=20, mode="stored", state_size=4).load_state_dict(state)
    with pytest.raises(ValueError, match=r"unexpected entries \['state'\]"):
        make(capacity=20, mode="zero").load_state_dict(state)
    bad = dict(state, obs=state["obs"].astype(np.float64))
    with pytest.raises(ValueError, match="'obs' has dtype"):
        make(capacity=20, mode="stored").load_state_dict(bad)
    bad = dict(state, pos=np.asarray(3, np.int64))
    with pytest.raises(ValueError, match="'pos'"):
        make(capacity=20, mode="stored").load_state_dict(bad)
    zero_state = make(capacity=20, mode="zero").state_dict()
    with pytest.raises(ValueError, match="no entry 'state'"):
        make(capacity=20, mode="stored").load_state_dict(zero_state)
    del state["rng"]
    target = make(capacity=20, mode="stored")
    with pytest.raises(ValueError, match="'rng'"):
        target.load_state_dict(state)
    assert len(target) == 0  # untouched on error


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"'bogus'.*\('zero', 'stored'\)"):
        make(mode="bogus")
    with pytest.raises(ValueError, match="seq_len must be >= 1"):
        make(seq_len=0)
    with pytest.raises(ValueError, match="burn_in must be >= 0"):
        make(burn_in=-1)
    with pytest.raises(ValueError, match="state_size >= 1"):
        make(mode="stored", state_size=0)
    with pytest.raises(ValueError, match="state_size must be >= 0"):
        make(state_size=-2)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        make(num_envs=0)
    with pytest.raises(ValueError, match="capacity >= num_envs"):
        make(capacity=1, num_envs=2, seq_len=1)
    with pytest.raises(ValueError, match="3 \\+ 8 = 11 steps is longer than the 10 slots"):
        make(capacity=21, num_envs=2, seq_len=8, burn_in=3)
    make(capacity=22, num_envs=2, seq_len=8, burn_in=3)  # exactly one window per stream fits


def test_add_checks_shapes_and_dtypes() -> None:
    buf = make(capacity=20, mode="stored")
    ok = {
        "obs": np.zeros((2, 2), np.float32),
        "action": np.zeros(2, np.int64),
        "reward": np.zeros(2),
        "next_obs": np.zeros((2, 2), np.float32),
        "terminated": np.zeros(2, bool),
        "truncated": np.zeros(2, bool),
        "state": np.zeros((2, S), np.float32),
    }
    cases = {
        "obs has shape": {"obs": np.zeros((3, 2))},
        "next_obs has shape": {"next_obs": np.zeros((2, 3))},
        "action has shape": {"action": np.zeros((2, 1), np.int64)},
        "action has dtype float64": {"action": np.zeros(2)},
        "reward has shape": {"reward": np.zeros(3)},
        "terminated has shape": {"terminated": np.zeros(1, bool)},
        "truncated must be bool": {"truncated": np.array([0.5, 0.0])},
        "state has shape": {"state": np.zeros((2, S + 1))},
        "needs the actor's recurrent state": {"state": None},
    }
    for message, change in cases.items():
        with pytest.raises(ValueError, match=message):
            buf.add(**{**ok, **change})
    assert len(buf) == 0
    buf.add(**{**ok, "terminated": np.array([1, 0])})  # 0/1 integers are accepted as flags
    assert len(buf) == 2 and buf.next_start.tolist() == [True, False]
    pixels = SequenceReplay(8, 1, (2, 2), np.uint8, seq_len=2)
    with pytest.raises(ValueError, match="obs has dtype float32, which does not cast to uint8"):
        pixels.add(np.zeros((1, 2, 2), np.float32), [0], [0.0], np.zeros((1, 2, 2)), [0], [0])


def test_sampling_too_early_fails_clearly() -> None:
    buf = make(capacity=40, seq_len=3, burn_in=1)
    with pytest.raises(ValueError, match="no window of 4 steps to sample yet: 0 steps held"):
        buf.sample(1)
    fill(buf, range(3))
    assert not buf.can_sample(1) and buf.num_windows == 0
    with pytest.raises(ValueError, match="3 steps held per stream, a window needs 4"):
        buf.sample(1)
    fill(buf, range(3, 4))
    assert buf.num_windows == 2
    assert buf.can_sample(2) and not buf.can_sample(3) and not buf.can_sample(0)
    batch = buf.sample(5)  # with replacement: one window is enough to draw from
    assert batch["obs"].shape == (4, 5, 2)
    np.testing.assert_array_equal(batch["obs"][:, :, 1], np.repeat(np.arange(4.0)[:, None], 5, 1))
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        buf.sample(0)


@settings(max_examples=40, deadline=None)
@given(
    num_envs=st.integers(1, 3),
    slots=st.integers(2, 12),
    seq_len=st.integers(1, 4),
    burn_in=st.integers(0, 3),
    n_steps=st.integers(0, 30),
    lengths=st.lists(st.integers(1, 6), min_size=1, max_size=8),
    seed=st.integers(0, 2**16),
)
def test_windows_are_valid_for_random_episode_lengths(
    num_envs: int,
    slots: int,
    seq_len: int,
    burn_in: int,
    n_steps: int,
    lengths: list[int],
    seed: int,
) -> None:
    window = burn_in + seq_len
    if window > slots:
        with pytest.raises(ValueError, match="longer than"):
            make(slots * num_envs, num_envs, seq_len, burn_in)
        return
    buf = make(slots * num_envs, num_envs, seq_len, burn_in, mode="stored", seed=seed)
    term: dict[int, set[int]] = {}
    trunc: dict[int, set[int]] = {}
    for e in range(num_envs):  # stream e cycles through the lengths, shifted by e
        ends = np.cumsum(np.roll(lengths * 8, e)) - 1
        term[e] = set(ends[0::2].tolist())
        trunc[e] = set(ends[1::2].tolist())
    fill(buf, range(n_steps), term, trunc)
    held = min(n_steps, slots)
    assert len(buf) == held * num_envs
    assert buf.num_windows == num_envs * max(0, held - window + 1)
    if not buf.can_sample(1):
        with pytest.raises(ValueError, match="no window"):
            buf.sample(1)
        return
    batch = buf.sample(16)
    env, first = check_windows(batch, window)
    step = batch["obs"][..., 1].astype(int)
    assert step.min() >= n_steps - held and step.max() <= n_steps - 1
    for n in range(16):
        ends = term[env[n]] | trunc[env[n]]
        starts = [s == 0 or (s - 1) in ends for s in step[:, n]]
        np.testing.assert_array_equal(batch["starts"][:, n], starts)
        final = [s + (0.5 if s in ends else 1.0) for s in step[:, n]]
        np.testing.assert_array_equal(batch["next_obs"][:, n, 1], final)
        want = [0.0] * S if starts[0] else [env[n], first[n], 7.0]
        np.testing.assert_array_equal(batch["init_state"][n], want)
    np.testing.assert_array_equal(batch["mask"][:burn_in], 0.0)
    np.testing.assert_array_equal(batch["mask"][burn_in:], 1.0)
