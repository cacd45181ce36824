"""Checkpoints: round trip, clear errors for damaged files, keep-last-K, env snapshots."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import kerb
from kerb.agents.registry import make_agent
from kerb.train.checkpoint import (
    AGENT_FILE,
    BUFFER_FILE,
    STATE_FILE,
    CheckpointError,
    list_checkpoints,
    load_arrays,
    load_checkpoint,
    restore_agent,
    restore_env,
    save_arrays,
    save_checkpoint,
    snapshot_env,
)


def _agent(**overrides: str):
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 2)
    opts = {"hidden": "16", "learning_starts": "8", "batch_size": "8", "buffer_size": "64"}
    agent = make_agent("dqn", venv.single_observation_space, venv.single_action_space, 2,
                       {**opts, **overrides})  # fmt: skip
    return agent, venv


def _trained_agent():
    from kerb.envs.actions import TiledVectorActions

    agent, venv = _agent()
    venv = TiledVectorActions(venv, agent.config.tiling)
    obs, _ = venv.reset(seed=0)
    for _ in range(20):
        a = agent.act(obs, explore=True)
        nxt, r, term, trunc, _ = venv.step(a)
        agent.observe(obs, a, r, nxt, term, trunc)
        agent.update()
        obs = nxt
    return agent


def _save(tmp_path, step: int, agent, keep: int = 3):
    return save_checkpoint(tmp_path, step, agent, {"episodes": 1, "loop": {}}, keep=keep)


def test_round_trip_restores_agent_and_buffer(tmp_path) -> None:
    agent = _trained_agent()
    path = _save(tmp_path, 40, agent)
    assert path.name == "step_000000040"
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == path.name
    ckpt = load_checkpoint(tmp_path)
    assert ckpt.step == 40 and ckpt.train_state["episodes"] == 1
    fresh, _ = _agent()
    restore_agent(fresh, ckpt)
    for key, value in agent.state_dict().items():
        assert torch.equal(value, fresh.state_dict()[key]), key
    for key, value in agent.buffer_state().items():
        np.testing.assert_array_equal(value, fresh.buffer_state()[key])
    obs = np.zeros((2, 29), np.float32)
    np.testing.assert_array_equal(agent.act(obs, explore=True), fresh.act(obs, explore=True))


def test_keeps_the_last_k(tmp_path) -> None:
    agent = _trained_agent()
    for step in (10, 20, 30, 40, 50):
        _save(tmp_path, step, agent, keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_000000040", "step_000000050"]
    assert load_checkpoint(tmp_path).step == 50
    assert load_checkpoint(tmp_path, 40).step == 40


def test_missing_latest_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="latest is missing"):
        load_checkpoint(tmp_path)
    agent = _trained_agent()
    _save(tmp_path, 10, agent)
    with pytest.raises(CheckpointError, match=r"does not exist \(available: step_000000010\)"):
        load_checkpoint(tmp_path, 99)


def test_corrupt_safetensors_is_named(tmp_path) -> None:
    path = _save(tmp_path, 10, _trained_agent())
    data = bytearray((path / AGENT_FILE).read_bytes())
    data[100] ^= 0xFF
    (path / AGENT_FILE).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=f"{AGENT_FILE} is corrupt"):
        load_checkpoint(tmp_path)


def test_truncated_npz_is_named(tmp_path) -> None:
    path = _save(tmp_path, 10, _trained_agent())
    data = (path / BUFFER_FILE).read_bytes()
    (path / BUFFER_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=f"{BUFFER_FILE} is truncated"):
        load_checkpoint(tmp_path)
    # Without the recorded sizes (an older or hand-made state file) the reader itself objects.
    state = json.loads((path / STATE_FILE).read_text())
    state["files"] = {}
    (path / STATE_FILE).write_text(json.dumps(state))
    with pytest.raises(CheckpointError, match=f"{BUFFER_FILE} is corrupt or truncated"):
        load_checkpoint(tmp_path)
    (path / STATE_FILE).write_text('{"format": 1, ')
    with pytest.raises(CheckpointError, match=f"{STATE_FILE} is corrupt or truncated"):
        load_checkpoint(tmp_path)


def test_npz_never_holds_pickles(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="dtype object"):
        save_arrays(tmp_path / "x.npz", {"a": np.array([{"x": 1}], dtype=object)})
    np.save(tmp_path / "evil.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    import zipfile

    with zipfile.ZipFile(tmp_path / "evil.npz", "w") as zf:
        zf.write(tmp_path / "evil.npy", "a.npy")
    with pytest.raises(CheckpointError, match="allow_pickle"):
        load_arrays(tmp_path / "evil.npz")


def test_mismatched_agent_is_named(tmp_path) -> None:
    _save(tmp_path, 10, _trained_agent())
    ckpt = load_checkpoint(tmp_path)
    wider, _ = _agent(hidden="32")
    with pytest.raises(CheckpointError, match=f"{AGENT_FILE} does not fit this dqn agent"):
        restore_agent(wider, ckpt)
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 2)
    ddac = make_agent("ddac", venv.single_observation_space, venv.single_action_space, 2, {})
    with pytest.raises(CheckpointError, match=f"{STATE_FILE}: written by algo 'dqn'"):
        restore_agent(ddac, ckpt)


def test_env_snapshot_restores_the_episode_exactly() -> None:
    a = kerb.make_vec("kerb/LaneKeeping-v0", 3, track="oval")
    b = kerb.make_vec("kerb/LaneKeeping-v0", 3, track="oval")
    act = np.tile(np.array([0.02, 0.6, 0.0], np.float32), (3, 1))
    a.reset(seed=1)
    for _ in range(200):
        a.step(act)
    arrays, plain = snapshot_env(a)
    b.reset(seed=7)
    assert restore_env(b, arrays, json.loads(json.dumps(plain))) == []
    for _ in range(300):
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)
    other = kerb.make_vec("kerb/LaneKeeping-v0", 2, track="oval")
    other.reset(seed=0)
    assert any("[3] in the snapshot" in p for p in restore_env(other, arrays, plain))


def test_env_snapshot_restores_several_tracks_at_once_across_their_redraws() -> None:
    kw = {"track": "random", "pedal": True, "new_track_every": 40, "tracks_at_once": 3}
    a = kerb.make_vec("kerb/LaneKeeping-v0", 7, **kw)
    b = kerb.make_vec("kerb/LaneKeeping-v0", 7, **kw)
    act = np.tile(np.array([0.0, 0.5], np.float32), (7, 1))
    a.reset(seed=1)
    for _ in range(55):  # past task 0's and task 1's first redraws, before task 2's
        a.step(act)
    arrays, plain = snapshot_env(a)
    b.reset(seed=8)
    assert restore_env(b, arrays, json.loads(json.dumps(plain))) == []
    assert [t.track_seed for t in b.tasks] == [t.track_seed for t in a.tasks]
    for _ in range(100):
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)


HILL = """<params name="hill"><section name="Main Track"><section name="Track Segments">
  <section name="up"><attstr name="type" val="str"/><attnum name="lg" val="300"/>
    <attnum name="grade" unit="%" val="6"/></section>
  <section name="b1"><attstr name="type" val="lft"/><attnum name="radius" val="60"/>
    <attnum name="arc" unit="deg" val="180"/></section>
  <section name="down"><attstr name="type" val="str"/><attnum name="lg" val="300"/>
    <attnum name="z end" val="0"/></section>
  <section name="b2"><attstr name="type" val="lft"/><attnum name="radius" val="60"/>
    <attnum name="arc" unit="deg" val="180"/></section>
</section></section></params>"""


def test_a_snapshot_from_before_grades_restores_with_the_grade_recomputed(tmp_path) -> None:
    path = tmp_path / "hill.xml"
    path.write_text(HILL)
    a = kerb.make_vec("kerb/LaneKeeping-v0", 3, track=str(path), pedal=True)
    b = kerb.make_vec("kerb/LaneKeeping-v0", 3, track=str(path), pedal=True)
    a.reset(seed=1)
    act = np.tile(np.array([0.0, 0.6], np.float32), (3, 1))
    for _ in range(30):
        a.step(act)
    arrays, plain = snapshot_env(a)
    assert np.abs(a.task.world.grade).max() == pytest.approx(0.06)  # a car on a slope
    old = {k: v for k, v in arrays.items() if k != "world.grade"}  # written before grades
    b.reset(seed=5)
    assert restore_env(b, old, json.loads(json.dumps(plain))) == []
    np.testing.assert_array_equal(b.task.world.grade, a.task.world.grade)
    for _ in range(50):
        oa, *_ = a.step(act)
        ob, *_ = b.step(act)
    np.testing.assert_array_equal(oa, ob)


def test_an_orphan_checkpoint_of_a_killed_run_is_replaced(tmp_path) -> None:
    agent = _trained_agent()
    _save(tmp_path, 10, agent)
    orphan = tmp_path / "checkpoints" / "step_000000020"
    orphan.mkdir()
    (orphan / AGENT_FILE).write_bytes(b"half")
    _save(tmp_path, 20, agent)
    assert load_checkpoint(tmp_path).step == 20
