"""Every registered ``kerb/`` id through ``gym.make``: Gymnasium's and Stable-Baselines3's env
checkers over several tracks and option sets, with warnings as errors, and same-seed
determinism (observations, rewards, episode ends and the numbers in ``info``)."""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import kerb  # noqa: F401  (registers the ids)
from kerb.envs.registration import ENV_IDS, MANY_CAR_IDS, SCR_ENV_ID
from kerb.scr.server import SCRServer
from kerb.sim.torcs_xml import find_torcs_track

SIM_IDS = sorted(ENV_IDS)
ALL_IDS = sorted([*ENV_IDS, SCR_ENV_ID])
TORCS_TRACK = "g-track-1"
SCR_TRACK = "oval"
FAST = {"max_steps": 40}
"""Short episodes: the checkers and the rollouts below see a truncation and a reset."""

SB3_BOX_WARNING = r".*We recommend you to use a symmetric and normalized Box action space"
GYM_BOX_WARNING = r".*For Box action spaces, we recommend using a symmetric and normalized space"
# The two action-space recommendations are the only warnings let through, and only by their
# message: the action space is the SCR protocol's (docs/design.md's contract), steer in [-1, 1],
# accel and brake in [0, 1] (SB3 asks for [-1, 1]) and the manual gear in -1..6 (Gymnasium asks
# for [-1, 1] or [0, 1]). It is a recommendation, not a mismatch: SB3's squashed policies
# (SAC, TD3, DDPG) rescale [-1, 1] onto the Box and PPO/A2C clip to it. Whoever wants the
# normalised box wraps the env in gymnasium.wrappers.RescaleAction, and
# test_rescaled_actions_pass_sb3_without_any_warning checks that this passes with no filter.


def option_sets(env_id: str) -> list[dict[str, Any]]:
    """Tracks (a built-in layout, ``"random"``, an oval, a TORCS track when installed) and
    options (pedal, manual gear, opponents) valid for ``env_id``."""
    if env_id == SCR_ENV_ID:  # the server owns the track and the world
        return [{}, {"pedal": True, "gear": "manual"}, {"obs_keys": "full", "focus_deg": 30.0}]
    sets: list[dict[str, Any]] = [
        {"track": "test"},
        {"track": "random"},
        {"track": "oval", "pedal": True, "gear": "manual"},
        {"track": "hairpins", "initial_speed_kmh": 80.0, "noisy": True},
    ]
    if env_id == "kerb/Traffic-v0":
        sets += [{"track": "training", "num_opponents": 1}, {"track": "oval", "num_opponents": 9}]
    else:
        sets += [{"track": "esses", "num_opponents": 2}]
    if find_torcs_track(TORCS_TRACK) is not None:
        sets.append({"track": TORCS_TRACK})
    return sets


def cases(ids: list[str]) -> list[Any]:
    return [
        pytest.param(env_id, opts, id=f"{env_id.split('/')[1]}-{i}")
        for env_id in ids
        for i, opts in enumerate(option_sets(env_id))
    ]


@contextlib.contextmanager
def make(env_id: str, **options: Any) -> Iterator[gym.Env]:
    """``gym.make(env_id, ...)``; for the SCR env, against kerb's own SCR server on a free port."""
    with contextlib.ExitStack() as stack:
        if env_id == SCR_ENV_ID:
            # No start countdown (TORCS holds the car for 49 steps first): the car moves at once.
            srv = stack.enter_context(
                SCRServer(port=0, track=SCR_TRACK, auto_gear=True, countdown_steps=0)
            )
            options = {"port": srv.ports[0], "connect_timeout_s": 5.0, **options}
        env = gym.make(env_id, **{**FAST, **options})
        stack.callback(env.close)
        yield env


@contextlib.contextmanager
def warnings_are_errors(*allowed: str) -> Iterator[None]:
    """Every warning raises, but those whose message matches one of ``allowed``."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for message in allowed:
            warnings.filterwarnings("ignore", message=message)
        yield


def box_is_normalised(space: gym.spaces.Box) -> bool:
    return bool(np.all(space.low == -1.0) and np.all(space.high == 1.0))


@pytest.mark.parametrize("env_id, options", cases(ALL_IDS))
def test_gymnasium_check_env(env_id: str, options: dict[str, Any]) -> None:
    with make(env_id, **options) as env:
        assert isinstance(env.unwrapped, gym.Env) and env.unwrapped is not env
        allowed = () if options.get("gear") != "manual" else (GYM_BOX_WARNING,)
        with warnings_are_errors(*allowed):
            gym_check_env(env.unwrapped, skip_render_check=True)
            # The wrapper stack users get (order enforcing, passive checker) on a few steps.
            env.reset(seed=0)
            env.action_space.seed(0)
            for _ in range(5):
                env.step(env.action_space.sample())


@pytest.mark.parametrize("env_id, options", cases(ALL_IDS))
def test_sb3_check_env(env_id: str, options: dict[str, Any]) -> None:
    with make(env_id, **options) as env:
        assert not box_is_normalised(env.action_space)  # else the filter below is not needed
        with warnings_are_errors(SB3_BOX_WARNING):
            sb3_check_env(env.unwrapped, warn=True)


@pytest.mark.parametrize("env_id", SIM_IDS)
def test_render_passes_both_checkers(env_id: str) -> None:
    with make(env_id, track="oval", render_mode="rgb_array") as env, warnings_are_errors():
        gym_check_env(env.unwrapped, skip_render_check=False)
    with (
        make(env_id, track="oval", render_mode="rgb_array") as env,
        warnings_are_errors(SB3_BOX_WARNING),
    ):
        sb3_check_env(env.unwrapped, warn=True, skip_render_check=False)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_rescaled_actions_pass_sb3_without_any_warning(env_id: str) -> None:
    opts = {} if env_id == SCR_ENV_ID else {"track": "oval"}
    with make(env_id, gear="manual", **opts) as env:
        rescaled = gym.wrappers.RescaleAction(env, -1.0, 1.0)
        assert box_is_normalised(rescaled.action_space)
        with warnings_are_errors():
            sb3_check_env(rescaled, warn=True)


# --- determinism ------------------------------------------------------------------------------


def info_numbers(info: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """Every number (bools included) in ``info``, nested dicts flattened to ``a/b`` keys."""
    out: dict[str, float] = {}
    for key, value in info.items():
        if isinstance(value, dict):
            out.update(info_numbers(value, f"{prefix}{key}/"))
        elif isinstance(value, (bool, int, float, np.number, np.bool_)):
            out[f"{prefix}{key}"] = float(value)
        elif isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
            for j, v in enumerate(value.ravel()):
                out[f"{prefix}{key}[{j}]"] = float(v)
    return out


def trajectory(env: gym.Env, seed: int, actions: np.ndarray) -> list[tuple]:
    """(obs, reward, terminated, truncated, info numbers) of every step, from ``reset(seed)``,
    reset without a seed after each episode end (the env's own RNG stream carries on)."""
    obs, info = env.reset(seed=seed)
    out: list[tuple] = [(obs, 0.0, False, False, info_numbers(info))]
    for a in actions:
        obs, reward, term, trunc, info = env.step(a)
        out.append((obs, reward, term, trunc, info_numbers(info)))
        if term or trunc:
            obs, info = env.reset()
            out.append((obs, 0.0, False, False, info_numbers(info)))
    return out


def assert_same(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b)
    for t, (x, y) in enumerate(zip(a, b, strict=True)):
        np.testing.assert_array_equal(x[0], y[0], err_msg=f"observation at step {t}")
        assert x[1:4] == y[1:4], f"reward, terminated, truncated at step {t}"
        assert x[4].keys() == y[4].keys(), f"info keys at step {t}"
        for key, v in x[4].items():
            w = y[4][key]
            assert v == w or (math.isnan(v) and math.isnan(w)), f"info[{key!r}] at step {t}"


def driving_actions(space: gym.spaces.Box, steps: int) -> np.ndarray:
    """Random actions [steer, accel, brake(, gear)] that move the car: steering within
    +-0.3, throttle 0.5..1, a brake touch every 10th step, first or second manual gear."""
    rng = np.random.default_rng(123)
    a = np.zeros((steps, space.shape[0]), dtype=space.dtype)
    a[:, 0] = rng.uniform(-0.3, 0.3, steps)
    a[:, 1] = rng.uniform(0.5, 1.0, steps)
    a[::10, 2] = 0.5
    if space.shape[0] == 4:
        a[:, 3] = rng.integers(1, 3, steps)
    assert all(space.contains(x) for x in a)
    return a


DETERMINISM = {
    "kerb/LaneKeeping-v0": {"track": "random", "initial_speed_kmh": 60.0},
    "kerb/LaneKeepingPixels-v0": {"track": "random", "noisy": True, "initial_speed_kmh": 60.0},
    "kerb/Traffic-v0": {"track": "training", "num_opponents": 5, "initial_speed_kmh": 60.0},
    "kerb/LaneKeepingFlicker-v0": {"track": "random", "noisy": True, "initial_speed_kmh": 60.0},
    "kerb/Racing-v0": {"track": "test", "initial_speed_kmh": 150.0},
    SCR_ENV_ID: {"gear": "manual"},
}


def test_every_registered_id_has_a_determinism_case() -> None:
    """Single-car ids here; the many-car ones in test_parallel_env."""
    registered = sorted(k for k in gym.registry if k.startswith("kerb/") and k not in MANY_CAR_IDS)
    assert registered == sorted(DETERMINISM) == ALL_IDS


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_same_seed_same_trajectory(env_id: str) -> None:
    """Two envs, the same reset seed and the same actions give identical steps, through
    episode ends (``max_steps=40``) and unseeded resets; another seed gives another trajectory
    (where the seed reaches the simulator: the SCR server always starts its race on the start
    line, so the client's seed cannot change it)."""
    options = DETERMINISM[env_id]
    with make(env_id, **options) as env:
        actions = driving_actions(env.action_space, 150)
        a = trajectory(env, 7, actions)
    with make(env_id, **options) as env:
        b = trajectory(env, 7, actions)
    assert_same(a, b)
    ends = sum(step[2] or step[3] for step in a)
    assert ends >= 2, f"only {ends} episode ends in {len(actions)} steps"
    assert max(step[4]["dist_raced_m"] for step in a) > 1.0  # the car moves
    if env_id == SCR_ENV_ID:
        return
    with make(env_id, **options) as env:
        c = trajectory(env, 8, actions)
    assert not np.array_equal(a[0][0], c[0][0]) or a[0][4] != c[0][4]
