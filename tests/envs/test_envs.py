"""The Gymnasium envs: seeding, errors, the vector env and tiled actions (the API checkers and
same-seed determinism of every id: test_check_env.py)."""

import gymnasium as gym
import numpy as np
import pytest

import kerb
from kerb.envs.actions import ActionTiling, TiledActions, TiledVectorActions
from kerb.envs.rewards import TERM_INDEX

FAST = {"track": "oval"}


def test_random_track_is_drawn_from_the_reset_seed() -> None:
    env = gym.make("kerb/LaneKeeping-v0", track="random")
    env.reset(seed=3)
    len_a = env.unwrapped.track.length
    env.reset(seed=3)
    assert env.unwrapped.track.length == len_a
    env.reset(seed=4)
    assert env.unwrapped.track.length != len_a


def test_default_observation_is_29_values_scaled() -> None:
    env = gym.make("kerb/LaneKeeping-v0", **FAST)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (29,)
    assert obs.dtype == np.float32
    assert np.all(np.abs(obs) <= 1.5)
    paper = gym.make("kerb/LaneKeeping-v0", obs_keys="paper", **FAST)
    assert paper.observation_space.shape == (21,)
    chosen = gym.make("kerb/LaneKeeping-v0", obs_keys=["speedX", "trackPos"], **FAST)
    assert chosen.observation_space.shape == (2,)


def test_reward_terms_in_info_sum_to_the_reward() -> None:
    env = gym.make("kerb/LaneKeeping-v0", start="start_line", initial_speed_kmh=60, **FAST)
    env.reset(seed=0)
    weights = dict(env.unwrapped.task.reward_spec.weights)
    for _ in range(20):
        _, reward, _, _, info = env.step(np.array([0.0, 0.5, 0.0], np.float32))
        terms = info["reward_terms"]
        assert set(weights) <= set(terms)
        assert reward == pytest.approx(sum(weights[k] * terms[k] for k in weights))
    # Driving straight down the axis at speed: speed_along is v / 100 km/h.
    assert terms["speed_along"] == pytest.approx(info["speed_kmh"] / 100.0, rel=0.02)


def test_racing_rewards_progress_per_step_and_nothing_for_the_line_it_takes() -> None:
    """kerb/Racing-v0: a car off the centre line and at an angle is paid its speed along the
    axis and nothing else while on the road; the lane-keeping reward charges it for both."""
    rewards = {}
    for env_id in ("kerb/Racing-v0", "kerb/LaneKeeping-v0"):
        env = gym.make(env_id, start="start_line", initial_speed_kmh=100, **FAST)
        env.reset(seed=0)
        for _ in range(15):
            _, reward, term, _, info = env.step(np.array([0.3, 1.0, 0.0], np.float32))
        assert not term and abs(info["track_pos"]) > 0.05 and abs(info["angle"]) > 0.02
        rewards[env_id] = (reward, info["reward_terms"])
    racing, terms = rewards["kerb/Racing-v0"]
    assert racing == pytest.approx(terms["speed_along"])
    lane_keeping, lk_terms = rewards["kerb/LaneKeeping-v0"]
    assert lane_keeping == pytest.approx(
        lk_terms["speed_along"] + lk_terms["lateral_speed"] + lk_terms["off_centre"]
    )
    assert lane_keeping < lk_terms["speed_along"]
    over = gym.make("kerb/Racing-v0", reward_weights={"off_centre": 2.0}, **FAST)
    assert dict(over.unwrapped.task.reward_spec.weights)["off_centre"] == 2.0
    assert over.unwrapped.task.reward_spec.vector[TERM_INDEX["lateral_speed"]] == 0.0
    with pytest.raises(ValueError, match="unknown reward 'drift'"):
        gym.make("kerb/LaneKeeping-v0", reward="drift", **FAST)


def test_off_track_terminates() -> None:
    env = gym.make("kerb/LaneKeeping-v0", start="start_line", initial_speed_kmh=80, **FAST)
    env.reset(seed=0)
    for _ in range(500):
        _, _, term, trunc, info = env.step(np.array([1.0, 1.0, 0.0], np.float32))
        if term:
            break
    assert term and not trunc
    assert abs(info["track_pos"]) > 1.0
    assert info["off_track"]


def test_no_progress_truncates() -> None:
    env = gym.make("kerb/LaneKeeping-v0", start="start_line", no_progress_steps=50, **FAST)
    env.reset(seed=0)
    steps = 0
    for steps in range(1, 61):  # noqa: B007
        _, _, term, trunc, _ = env.step(np.array([0.0, 0.0, 1.0], np.float32))
        if trunc:
            break
    assert trunc and not term and steps == 50


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"track": "no-such-track"}, "no-such-track"),
        ({"obs_keys": ["speedX", "nope"]}, "nope"),
        ({"obs_keys": "bogus"}, "bogus"),
        ({"gear": "semi"}, "gear"),
        ({"flicker_p": 1.5}, "flicker_p"),
        ({"reward_weights": {"fun": 1.0}}, "fun"),
    ],
)
def test_bad_arguments_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises((ValueError, TypeError), match=message):
        gym.make("kerb/LaneKeeping-v0", **{**FAST, **kwargs})


def test_unknown_option_is_named() -> None:
    with pytest.raises(TypeError, match="colour"):
        gym.make("kerb/LaneKeeping-v0", colour="red")


@pytest.mark.parametrize(
    "action, message",
    [
        ([0.0, np.nan, 0.0], "NaN"),
        ([1.5, 0.0, 0.0], "steer"),
        ([0.0, 0.0, -0.2], "brake"),
        ([0.0, 0.0], "shape"),
    ],
)
def test_bad_actions_are_named(action: list, message: str) -> None:
    env = gym.make("kerb/LaneKeeping-v0", **FAST).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(np.asarray(action, np.float32))


def test_manual_gear_adds_an_action() -> None:
    env = gym.make("kerb/LaneKeeping-v0", gear="manual", start="start_line", **FAST)
    assert env.action_space.shape == (4,)
    env.reset(seed=0)
    for _ in range(100):
        _, _, _, _, info = env.step(np.array([0.0, 1.0, 0.0, -1.0], np.float32))
    assert env.unwrapped.scr_sensors()[6] == -1  # gear sensor reads reverse
    assert info["speed_kmh"] < -5.0


def test_pixels_are_an_image() -> None:
    env = gym.make("kerb/LaneKeepingPixels-v0", **FAST)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert obs.std() > 10  # road, kerbs and grass, not a blank frame


def test_the_speed_bar_draws_the_speed_by_hand() -> None:
    from kerb.envs.core import SPEED_BAR_FULL_KMH, SPEED_BAR_PX, draw_speed_bar

    images = np.full((5, 8, 64, 3), 7, np.uint8)
    draw_speed_bar(images, np.array([0.0, 100.0, 200.0, 300.0, -5.0]))
    lit = (images[:, -SPEED_BAR_PX:] == 255).all(axis=(1, 3)).sum(axis=1)
    assert lit.tolist() == [0, 32, 64, 64, 0]  # half the width at half of 200 km/h
    assert (images[:, -SPEED_BAR_PX:][images[:, -SPEED_BAR_PX:] != 255] == 0).all()
    assert (images[:, :-SPEED_BAR_PX] == 7).all()  # the rest of the image is left alone
    assert SPEED_BAR_FULL_KMH == 200.0
    env = gym.make("kerb/LaneKeepingPixels-v0", speed_bar=True, start="start_line",
                   initial_speed_kmh=90.0, **FAST)  # fmt: skip
    obs, info = env.reset(seed=0)
    expected = round(info["speed_kmh"] / SPEED_BAR_FULL_KMH * 64)
    assert (obs[-1] == 255).all(axis=1).sum() == expected == 29
    with pytest.raises(ValueError, match="speed_bar .*needs pixels=True"):
        gym.make("kerb/LaneKeeping-v0", speed_bar=True, **FAST)


def test_flicker_blanks_about_half_the_observations() -> None:
    env = gym.make("kerb/LaneKeepingFlicker-v0", start="start_line", **FAST)
    env.reset(seed=0)
    blank = 0
    n = 400
    for _ in range(n):
        obs, _, term, trunc, _ = env.step(np.array([0.0, 0.2, 0.0], np.float32))
        blank += not obs.any()
        if term or trunc:
            env.reset()
    assert 0.42 < blank / n < 0.58


def test_traffic_has_opponents_in_view() -> None:
    env = gym.make("kerb/Traffic-v0", **FAST)
    env.reset(seed=0)
    opponents = env.unwrapped.scr_sensors()[8:44]
    assert opponents.min() < 200.0
    assert env.unwrapped.world.cars_per_group == 6


def test_make_vec_is_batched_and_autoresets_same_step() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 8, start="start_line", initial_speed_kmh=80, **FAST)
    assert venv.world.num_groups == 8
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (8, 29)
    actions = np.zeros((8, 3), np.float32)
    actions[:4, 0] = 1.0  # the first four steer off the road
    actions[:, 1] = 0.5
    ended = np.zeros(8, bool)
    for _ in range(400):
        obs, _, term, trunc, info = venv.step(actions)
        if term.any():
            assert info["_final_obs"][term].all()
            assert np.abs(info["final_info"]["track_pos"][term]).max() > 1.0
            # The returned observation already belongs to the new episode.
            assert np.all(info["steps"][term] == 0)
        ended |= term
    assert ended[:4].all() and not ended[4:].any()


def test_vector_env_matches_single_env() -> None:
    single = gym.make("kerb/LaneKeeping-v0", start="start_line", **FAST).unwrapped
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 3, start="start_line", **FAST)
    o1, _ = single.reset(seed=1)
    ov, _ = venv.reset(seed=1)
    np.testing.assert_allclose(ov[0], o1)
    a = np.array([0.01, 0.5, 0.0], np.float32)
    for _ in range(150):
        o1, r1, term, trunc, _ = single.step(a)
        ov, rv, *_ = venv.step(np.tile(a, (3, 1)))
        assert not (term or trunc)
    np.testing.assert_allclose(ov[0], o1, rtol=1e-6, atol=1e-6)
    assert rv[0] == pytest.approx(r1)


def test_tiled_actions() -> None:
    tiling = ActionTiling(steer=(-0.5, 0.0, 0.5), pedal=(-1.0, 1.0))
    table = tiling.table
    assert table.shape == (6, 3)
    np.testing.assert_array_equal(table[0], [-0.5, 0.0, 1.0])  # left... right steer, full brake
    np.testing.assert_array_equal(table[5], [0.5, 1.0, 0.0])
    env = TiledActions(gym.make("kerb/LaneKeeping-v0", **FAST), tiling)
    assert env.action_space == gym.spaces.Discrete(6)
    env.reset(seed=0)
    env.step(4)
    with pytest.raises(ValueError, match="out of range"):
        env.step(6)
    venv = TiledVectorActions(kerb.make_vec("kerb/LaneKeeping-v0", 2, **FAST), tiling)
    venv.reset(seed=0)
    venv.step(np.array([1, 5]))
    manual = ActionTiling(gears=(1, 2))
    assert manual.table.shape == (manual.n, 4)


@pytest.mark.parametrize("view, shape", [("chase", (256, 256, 3)), ("scene", (512, 512, 3))])
def test_rgb_array_render(view: str, shape: tuple) -> None:
    env = gym.make("kerb/LaneKeeping-v0", render_mode="rgb_array", render_view=view, **FAST)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.0, 0.5, 0.0], np.float32))
    frame = env.render()
    assert frame.shape == shape and frame.dtype == np.uint8
    assert (frame == np.array([255, 0, 0], np.uint8)).all(axis=-1).any()  # the ego car is drawn


def test_new_random_track_every_k_steps_truncates_all() -> None:
    venv = kerb.make_vec("kerb/LaneKeeping-v0", 4, track="random", new_track_every=30)
    venv.reset(seed=0)
    first = venv.world.track
    a = np.tile(np.array([0.0, 0.3, 0.0], np.float32), (4, 1))
    for _ in range(30):
        _, _, term, trunc, info = venv.step(a)
    assert (term | trunc).all() and info["_final_obs"].all()
    assert venv.world.track is not first and venv.world.track.length != first.length
    assert np.all(info["steps"] == 0)
    with pytest.raises(ValueError, match="random"):
        kerb.make_vec("kerb/LaneKeeping-v0", 2, track="oval", new_track_every=10)


def test_pedal_actions_never_press_both() -> None:
    env = gym.make("kerb/LaneKeeping-v0", pedal=True, start="start_line", **FAST)
    assert env.action_space.shape == (2,)
    env.reset(seed=0)
    for _ in range(100):
        _, _, _, _, info = env.step(np.array([0.0, 1.0], np.float32))
    assert info["speed_kmh"] > 50
    w = env.unwrapped.world
    assert w.actions[0, 1] == 1.0 and w.actions[0, 2] == 0.0
    env.step(np.array([0.0, -0.5], np.float32))
    assert w.actions[0, 1] == 0.0 and w.actions[0, 2] == 0.5
    with pytest.raises(ValueError, match="pedal"):
        env.step(np.array([0.0, -1.5], np.float32))
