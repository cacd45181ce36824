"""Several procedural tracks driven at once in one vector env: each share of the
sub-environments is its own task on its own track, the redraws are staggered, and the batch
is the tasks' batches in order."""

from __future__ import annotations

import numpy as np
import pytest

import kerb
from kerb.sim.layouts import procedural_track
from kerb.sim.track import WIDTH

KW = {"track": "random", "pedal": True}


def test_the_shares_are_the_tasks_of_one_track_each() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 10, tracks_at_once=3, **KW)
    obs, info = venv.reset(seed=0)
    assert [t.num_envs for t in venv.tasks] == [4, 3, 3]
    seeds = [t.track_seed for t in venv.tasks]
    assert len(set(seeds)) == 3
    np.testing.assert_array_equal(obs[4:7], venv.tasks[1].observe())
    np.testing.assert_array_equal(info["track_pos"][7:], venv.tasks[2].info()["track_pos"])
    np.testing.assert_array_equal(
        venv.scr_sensors()[:4], venv.tasks[0].world.sensors[venv.tasks[0].ego]
    )


def test_redraws_are_staggered_and_end_only_their_share() -> None:
    every, k = 30, 3
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 6, tracks_at_once=k, new_track_every=every, **KW)
    venv.reset(seed=1)
    act = np.tile(np.array([0.0, 0.3], np.float32), (6, 1))
    redraws: dict[int, list[int]] = {}
    for step in range(1, 2 * every + 1):
        before = [t.track_seed for t in venv.tasks]
        _, _, term, trunc, _ = venv.step(act)
        changed = [i for i, t in enumerate(venv.tasks) if t.track_seed != before[i]]
        for i in changed:
            redraws.setdefault(i, []).append(step)
            share = slice(2 * i, 2 * i + 2)
            assert np.all(term[share] | trunc[share])
    # task i redraws every 30 steps, i * 10 steps after task 0.
    assert redraws == {0: [30, 60], 1: [40], 2: [50]}


def test_one_track_at_once_is_the_plain_env() -> None:
    a = kerb.make_vec("kerb/LaneKeeping-v0", 4, new_track_every=20, **KW)
    b = kerb.make_vec("kerb/LaneKeeping-v0", 4, new_track_every=20, tracks_at_once=1, **KW)
    act = np.tile(np.array([0.05, 0.5], np.float32), (4, 1))
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    for _ in range(50):
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)


def test_bad_settings_are_named() -> None:
    with pytest.raises(ValueError, match="tracks_at_once must be >= 1"):
        kerb.make_vec("kerb/LaneKeeping-v0", 4, tracks_at_once=0, **KW)
    with pytest.raises(ValueError, match="needs at least as many envs"):
        kerb.make_vec("kerb/LaneKeeping-v0", 2, tracks_at_once=3, **KW)
    with pytest.raises(ValueError, match="needs track='random'"):
        kerb.make_vec("kerb/LaneKeeping-v0", 4, track="oval", tracks_at_once=2)
    with pytest.raises(ValueError, match="actions must have 4 rows"):
        venv = kerb.make_vec("kerb/LaneKeeping-v0", 4, tracks_at_once=2, **KW)
        venv.reset(seed=0)
        venv.step(np.zeros((3, 2), np.float32))


def test_procedural_widths_are_drawn_in_the_range_from_each_tracks_seed() -> None:
    venv = kerb.make_vec(
        "kerb/LaneKeeping-v0", 8, tracks_at_once=8, track_width_m=(10.0, 16.0), **KW
    )
    venv.reset(seed=0)
    widths = [t.track.width for t in venv.tasks]
    assert all(10.0 <= w <= 16.0 for w in widths) and len(set(widths)) == 8
    # The width belongs to the track: the same seed gives the same width on any task.
    again = kerb.make_vec("kerb/LaneKeeping-v0", 1, track_width_m=(10.0, 16.0), **KW).tasks[0]
    again.use_procedural_track(venv.tasks[3].track_seed)
    assert again.track.width == widths[3]
    np.testing.assert_allclose(again.track.table[:, WIDTH], widths[3])


def test_the_default_width_is_twelve_metres_and_bad_ranges_are_named() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 4, tracks_at_once=4, **KW)
    venv.reset(seed=0)
    assert {t.track.width for t in venv.tasks} == {12.0}
    with pytest.raises(ValueError, match="track_width_m"):
        kerb.make_vec("kerb/LaneKeeping-v0", 2, track_width_m=(16.0, 10.0), **KW)


def test_procedural_sizes_are_drawn_in_the_range_and_make_longer_straights() -> None:
    """``track_size_m`` draws each circuit's size from its seed; the default range leaves the
    generator's own draw, so the circuits of every earlier run are unchanged."""
    default = kerb.make_vec("kerb/LaneKeeping-v0", 1, **KW).tasks[0]
    large = kerb.make_vec("kerb/LaneKeeping-v0", 1, track_size_m=(700.0, 800.0), **KW).tasks[0]
    lengths = []
    for seed in (3, 11):
        default.use_procedural_track(seed)
        assert default.track.segments == procedural_track(seed).segments
        large.use_procedural_track(seed)
        size = large.procedural_size(seed)["size"]
        assert 700.0 <= size <= 800.0
        assert large.track.segments == procedural_track(seed, size=size, max_length=8000).segments
        lengths.append((default.track.length, large.track.length))
    assert all(big > 1.4 * small for small, big in lengths)
    with pytest.raises(ValueError, match="track_size_m"):
        kerb.make_vec("kerb/LaneKeeping-v0", 2, track_size_m=(500.0, 300.0), **KW)


def test_a_track_pool_is_drawn_among_the_circuits_by_each_draws_seed() -> None:
    """``track_pool``: a draw is a named track with probability ``track_pool_share``, else a
    procedural circuit; the track seed alone decides, so a redraw of the same seed (a resume)
    gives the same track."""
    from kerb.sim.track import Track

    pool = ("sweeper", "hairpins")
    task = kerb.make_vec(
        "kerb/LaneKeeping-v0", 1, track_pool=list(pool), track_pool_share=0.5, **KW
    ).tasks[0]
    named = 0
    for seed in range(200):
        choice = task.pool_track(seed)
        task.use_procedural_track(seed)
        if choice is None:
            assert task.track.segments == procedural_track(seed).segments
        else:
            assert choice in pool
            assert task.track is Track.load(choice)
            named += 1
        assert task.pool_track(seed) == choice
    assert 70 <= named <= 130  # binomial(200, 0.5): mean 100, sd 7
    assert task.config.track_pool == pool
    every = kerb.make_vec("kerb/LaneKeeping-v0", 1, track_pool=["esses"], track_pool_share=1.0,
                          **KW).tasks[0]  # fmt: skip
    every.use_procedural_track(5)
    assert every.track is Track.load("esses")


def test_a_track_pool_is_checked_and_dropped_on_a_fixed_track() -> None:
    with pytest.raises(ValueError, match="track_pool: .*no-such-track"):
        kerb.make_vec("kerb/LaneKeeping-v0", 1, track_pool=["no-such-track"], **KW)
    with pytest.raises(ValueError, match="track_pool_share"):
        kerb.make_vec("kerb/LaneKeeping-v0", 1, track_pool=["oval"], track_pool_share=0.0, **KW)
    with pytest.raises(ValueError, match="named tracks"):
        kerb.make_vec("kerb/LaneKeeping-v0", 1, track_pool=["random:3"], **KW)
    with pytest.raises(ValueError, match="track_pool needs track='random'"):
        kerb.make_vec("kerb/LaneKeeping-v0", 1, track="test", track_pool=["oval"])
    from kerb.envs.core import TRAIN_ONLY_OPTIONS, TaskConfig

    assert {"track_pool", "track_pool_share"} <= TRAIN_ONLY_OPTIONS
    forced = TaskConfig.implied({"track": "test", "track_pool": ["oval"]})
    assert forced["track_pool"][0] == ()
