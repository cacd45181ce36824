"""Demonstrations: recording the P-controller, the on-disk format and its checks."""

import json
from pathlib import Path

import numpy as np
import pytest

import kerb  # noqa: F401  (registers the env ids)
from kerb.agents.demos import (
    DATA_FILE,
    META_FILE,
    DemoDataset,
    DemoError,
    concatenate,
    expert_to_env_actions,
    record_expert,
)
from kerb.agents.experts import PController, PControllerConfig
from kerb.envs.observations import ObservationSpec

ENV_ID = "kerb/LaneKeeping-v0"


@pytest.fixture(scope="module")
def oval() -> DemoDataset:
    """Two 300-step episodes of the expert on the oval."""
    return record_expert(ENV_ID, 2, seed=0, env_kwargs={"track": "oval"}, max_steps=300)


def small(steps: int = 10, start2: int = 6, obs_dim: int = 3) -> DemoDataset:
    """A synthetic dataset of two episodes: steps 0..start2-1 (terminated) and the rest."""
    rng = np.random.default_rng(1)
    starts = np.zeros(steps, bool)
    starts[[0, start2]] = True
    term = np.zeros(steps, bool)
    term[start2 - 1] = True
    trunc = np.zeros(steps, bool)
    trunc[-1] = True
    return DemoDataset(
        obs=rng.standard_normal((steps, obs_dim)).astype(np.float32),
        actions=rng.uniform(0, 1, (steps, 3)),
        rewards=np.arange(steps, dtype=np.float64),
        episode_starts=starts,
        terminated=term,
        truncated=trunc,
        env_id=ENV_ID,
        env_kwargs={"track": "oval", "obs_keys": ("angle", "trackPos", "speedX")},
        source={"name": "synthetic"},
    )


# --- recording ----------------------------------------------------------------------------------


def test_recorded_episodes_have_the_env_shapes_and_the_experts_actions(oval: DemoDataset) -> None:
    d = oval
    assert d.num_steps == 600 and d.num_episodes == 2
    assert np.flatnonzero(d.episode_starts).tolist() == [0, 300]
    assert [s.stop - s.start for s in d.episode_slices()] == [300, 300]
    assert d.obs.shape == (600, 29) and d.obs.dtype == np.float32
    assert d.actions.shape == (600, 3) and d.actions.dtype == np.float32
    assert d.sensors is not None and d.sensors.shape == (600, 79)
    # The expert stays on the road: no termination, each episode cut at max_steps.
    assert not d.terminated.any()
    assert np.flatnonzero(d.truncated).tolist() == [299, 599]
    low, high = np.array([-1, 0, 0]), np.array([1, 1, 1])
    assert np.all(d.actions >= low) and np.all(d.actions <= high)
    # Stored actions are the P-controller's (90 km/h, the env sets no limit) on the stored rows.
    expert = PController(PControllerConfig(speed_limit_kmh=90.0))
    np.testing.assert_array_equal(d.actions, expert.act(d.sensors).astype(np.float32))
    # The stored observation is the env's view of the same sensor rows.
    spec = ObservationSpec.from_keys("default")
    np.testing.assert_array_equal(d.obs, spec.build(d.sensors, np.zeros((600, 29), np.float32)))
    assert d.source["name"] == "pcontroller"
    assert d.source["config"]["speed_limit_kmh"] == 90.0
    assert d.env_kwargs == {"track": "oval"}
    assert np.all(np.isfinite(d.rewards)) and d.rewards.dtype == np.float32
    # The car is driving (throttle) and steering small corrections on the oval.
    assert d.actions[:, 1].mean() > 0.3 and np.abs(d.actions[:, 0]).max() < 0.5


def test_recording_is_seeded(oval: DemoDataset) -> None:
    again = record_expert(ENV_ID, 1, seed=0, env_kwargs={"track": "oval"}, max_steps=300)
    np.testing.assert_array_equal(again.obs, oval.obs[:300])
    np.testing.assert_array_equal(again.actions, oval.actions[:300])
    other = record_expert(ENV_ID, 1, seed=5, env_kwargs={"track": "oval"}, max_steps=300)
    assert not np.array_equal(other.obs[0], oval.obs[0])


def test_pedal_envs_get_two_dimensional_actions() -> None:
    d = record_expert(ENV_ID, 1, seed=2, env_kwargs={"track": "oval", "pedal": True}, max_steps=80)
    assert d.actions.shape == (80, 2)
    assert np.all(np.abs(d.actions) <= 1.0)
    full = PController().act(d.sensors)
    np.testing.assert_allclose(d.actions[:, 0], full[:, 0], atol=1e-7)
    np.testing.assert_allclose(d.actions[:, 1], full[:, 1] - full[:, 2], atol=1e-7)
    assert d.actions[:, 1].max() > 0.5  # throttle from standstill


def test_expert_actions_convert_by_hand() -> None:
    a = np.array([[0.1, 0.7, 0.0], [-0.2, 0.0, 0.4], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(
        expert_to_env_actions(a, pedal=True), [[0.1, 0.7], [-0.2, -0.4], [0.0, 0.0]], atol=1e-7
    )
    out = expert_to_env_actions(a, pedal=False)
    assert out.dtype == np.float32 and out.shape == (3, 3)
    with pytest.raises(ValueError, match=r"\(G, 3\)"):
        expert_to_env_actions(np.zeros((2, 2)), pedal=True)


def test_speed_limit_comes_from_the_caller_then_the_env_then_90() -> None:
    kw = {"track": "oval", "speed_limit_kmh": 60.0}
    assert record_expert(ENV_ID, 1, 0, kw, max_steps=2).source["config"]["speed_limit_kmh"] == 60
    d = record_expert(ENV_ID, 1, 0, kw, max_steps=2, speed_limit_kmh=75.0)
    assert d.source["config"]["speed_limit_kmh"] == 75.0


def test_manual_gear_and_bad_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="gear"):
        record_expert(ENV_ID, 1, 0, {"gear": "manual"}, max_steps=2)
    with pytest.raises(ValueError, match="episodes"):
        record_expert(ENV_ID, 0, 0)
    with pytest.raises(ValueError, match="max_steps"):
        record_expert(ENV_ID, 1, 0, max_steps=0)


def test_pixel_observations_round_trip(tmp_path: Path) -> None:
    d = record_expert("kerb/LaneKeepingPixels-v0", 1, 0, {"track": "oval"}, max_steps=4)
    assert d.obs.shape == (4, 64, 64, 3) and d.obs.dtype == np.uint8
    back = DemoDataset.load(d.save(tmp_path / "px"), obs_shape=(64, 64, 3))
    assert back.obs.dtype == np.uint8
    np.testing.assert_array_equal(back.obs, d.obs)


# --- the format ---------------------------------------------------------------------------------


def test_save_load_round_trip_is_exact(oval: DemoDataset, tmp_path: Path) -> None:
    root = oval.save(tmp_path / "demos")
    assert sorted(p.name for p in root.iterdir()) == [DATA_FILE, META_FILE]
    meta = json.loads((root / META_FILE).read_text())
    assert meta["format"] == "kerb-demos" and meta["version"] == 1
    assert meta["env_id"] == ENV_ID and meta["env_kwargs"] == {"track": "oval"}
    assert meta["obs_shape"] == [29] and meta["obs_dtype"] == "float32"
    assert meta["action_shape"] == [3]
    assert meta["num_steps"] == 600 and meta["num_episodes"] == 2
    assert meta["has_sensors"] is True and len(meta["data_sha256"]) == 64
    back = DemoDataset.load(root, env_id=ENV_ID, obs_shape=(29,))
    for name in ("obs", "actions", "rewards", "episode_starts", "terminated", "truncated"):
        a, b = getattr(oval, name), getattr(back, name)
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    np.testing.assert_array_equal(back.sensors, oval.sensors)
    assert back.source == oval.source and back.env_kwargs == oval.env_kwargs
    # Saving again over the same directory replaces it and leaves no temporary files.
    small().save(root)
    assert sorted(p.name for p in root.iterdir()) == [DATA_FILE, META_FILE]
    assert DemoDataset.load(root).num_steps == 10


def test_tuples_in_kwargs_come_back_as_lists(tmp_path: Path) -> None:
    back = DemoDataset.load(small().save(tmp_path))
    assert back.env_kwargs["obs_keys"] == ["angle", "trackPos", "speedX"]
    assert back.sensors is None


def _rewrite(root: Path, arrays: dict | None = None, sha: bool = True, **meta_changes) -> None:
    """Tamper with a saved dataset: replace arrays and/or meta fields (keeping the hash valid
    unless ``sha=False``)."""
    import hashlib

    if arrays is not None:
        with np.load(root / DATA_FILE, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
        data.update(arrays)
        data = {k: v for k, v in data.items() if v is not None}
        with open(root / DATA_FILE, "wb") as fh:
            np.savez(fh, **data)
    meta = json.loads((root / META_FILE).read_text())
    if sha:
        meta["data_sha256"] = hashlib.sha256((root / DATA_FILE).read_bytes()).hexdigest()
    meta.update(meta_changes)
    (root / META_FILE).write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("tamper", "match"),
    [
        (lambda r: (r / META_FILE).unlink(), "missing meta.json"),
        (lambda r: (r / DATA_FILE).unlink(), "missing data.npz"),
        (lambda r: (r / META_FILE).write_text("{not json"), "not readable JSON"),
        (lambda r: _rewrite(r, format="other-demos"), "format is 'other-demos'"),
        (lambda r: _rewrite(r, version=2), "version 2 is not supported"),
        (lambda r: _rewrite(r, num_steps=11), "10 steps, meta.json says 11"),
        (lambda r: _rewrite(r, num_episodes=3), "2 episode starts, meta.json says 3"),
        (lambda r: _rewrite(r, action_shape=[2]), r"actions rows have shape \(3,\)"),
        (lambda r: _rewrite(r, obs_dtype="float64"), "obs has dtype float32, expected float64"),
        (lambda r: _rewrite(r, {"rewards": np.zeros(9, np.float32)}), "rewards has 9 steps"),
        (lambda r: _rewrite(r, {"actions": np.zeros((10, 3))}), "actions has dtype float64"),
        (lambda r: _rewrite(r, {"extra": np.zeros(10)}), "unexpected array"),
        (lambda r: _rewrite(r, {"terminated": np.zeros(10)}), "terminated has dtype float64"),
        (lambda r: _rewrite(r, {"terminated": None}), "missing array.*terminated"),
        (
            lambda r: _rewrite(r, {"episode_starts": np.zeros(10, bool)}),
            "first step must begin an episode",
        ),
        (lambda r: _rewrite(r, {"rewards": np.ones(10, np.float32)}, sha=False), "SHA-256"),
    ],
)
def test_broken_directories_raise_demo_errors(tmp_path: Path, tamper, match: str) -> None:
    root = small().save(tmp_path / "d")
    DemoDataset.load(root)
    tamper(root)
    with pytest.raises(DemoError, match=match):
        DemoDataset.load(root)


def test_pickled_arrays_are_refused(tmp_path: Path) -> None:
    root = small().save(tmp_path / "d")
    obj = np.empty(10, dtype=object)
    _rewrite(root, {"rewards": obj})
    with pytest.raises(DemoError, match="without pickles"):
        DemoDataset.load(root)


def test_unexpected_env_or_shape_and_missing_dirs_are_named(tmp_path: Path) -> None:
    root = small().save(tmp_path / "d")
    with pytest.raises(DemoError, match="kerb/LaneKeeping-v0.*expected 'kerb/Traffic-v0'"):
        DemoDataset.load(root, env_id="kerb/Traffic-v0")
    with pytest.raises(DemoError, match=r"shape \(3,\), expected \(29,\)"):
        DemoDataset.load(root, obs_shape=(29,))
    with pytest.raises(DemoError, match="no such demonstrations directory"):
        DemoDataset.load(tmp_path / "nowhere")
    assert issubclass(DemoError, ValueError)


def test_inconsistent_datasets_are_refused_on_construction() -> None:
    d = small()
    with pytest.raises(DemoError, match="actions has 9 steps"):
        DemoDataset(**{**vars(d), "actions": d.actions[:9]})
    starts = d.episode_starts.copy()
    starts[6] = False
    with pytest.raises(DemoError, match="step 6 follows an episode end"):
        DemoDataset(**{**vars(d), "episode_starts": starts})
    with pytest.raises(DemoError, match="JSON"):
        DemoDataset(**{**vars(d), "source": {"bad": object()}})
    with pytest.raises(DemoError, match="sensors"):
        DemoDataset(**{**vars(d), "sensors": np.zeros((10, 5))})


# --- episodes and concatenation ---------------------------------------------------------------


def test_episode_helpers_split_at_the_starts() -> None:
    d = small()
    assert d.episode_slices() == [slice(0, 6), slice(6, 10)]
    assert d.episode_index().tolist() == [0] * 6 + [1] * 4
    eps = list(d.episodes())
    assert [len(e) for e in eps] == [6, 4]
    np.testing.assert_array_equal(eps[1].rewards, [6, 7, 8, 9])
    assert d.episode(-1).num_episodes == 1 and d.episode(-1).truncated[-1]
    with pytest.raises(IndexError, match="episode 2"):
        d.episode(2)


def test_concatenate_checks_consistency(oval: DemoDataset) -> None:
    a, b = small(), small(steps=8, start2=3)
    both = concatenate([a, b])
    assert both.num_steps == 18 and both.num_episodes == 4
    np.testing.assert_array_equal(both.rewards[10:], np.arange(8))
    assert both.source == {"name": "synthetic"}
    first, second = oval.episodes()
    joined = concatenate([first, second])
    np.testing.assert_array_equal(joined.sensors, oval.sensors)
    other_source = DemoDataset(**{**vars(b), "source": {"name": "human"}})
    assert concatenate([a, other_source]).source["name"] == "concatenated"
    with pytest.raises(DemoError, match="dataset 1 has obs_shape"):
        concatenate([a, small(obs_dim=4)])
    with pytest.raises(DemoError, match="dataset 1 has env_id"):
        concatenate([a, DemoDataset(**{**vars(b), "env_id": "kerb/Traffic-v0"})])
    with_sensors = DemoDataset(**{**vars(a), "sensors": np.zeros((10, 79))})
    with pytest.raises(DemoError, match="dataset 1 has sensors"):
        concatenate([a, with_sensors])
    with pytest.raises(DemoError, match="at least one"):
        concatenate([])
