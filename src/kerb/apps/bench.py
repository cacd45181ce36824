"""Throughput of the embedded simulator: one env through Gymnasium, and a large batched world."""

from __future__ import annotations

import os
import platform
import time

import gymnasium as gym
import numpy as np

from kerb.sim import car
from kerb.sim.layouts import DEFAULT_TRACK
from kerb.sim.track import Track
from kerb.sim.world import World


def _timed_loop(step, seconds: float) -> tuple[int, float]:  # noqa: ANN001
    """Call ``step(i)`` until ``seconds`` have passed; (calls, elapsed [s])."""
    n = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(100):
            step(n)
            n += 1
        now = time.perf_counter()
        if now >= deadline:
            return n, now - start


def bench_single_env(seconds: float, track: str, env_id: str = "kerb/LaneKeeping-v0") -> dict:
    """Steps/s of one env through ``gymnasium.make`` (its full wrapper stack)."""
    env = gym.make(env_id, track=track, max_steps=10**9, max_laps=None)
    rng = np.random.default_rng(0)
    actions = np.stack(
        [rng.uniform(-0.05, 0.05, 4096), rng.uniform(0.3, 0.6, 4096), np.zeros(4096)], axis=1
    ).astype(np.float32)
    env.reset(seed=0)
    resets = [0]

    def step(i: int) -> None:
        _, _, term, trunc, _ = env.step(actions[i % 4096])
        if term or trunc:
            env.reset()
            resets[0] += 1

    _timed_loop(step, min(0.5, seconds / 4))  # warm-up: numba compilation, caches
    n, dt = _timed_loop(step, seconds)
    env.close()
    return {"single_env_steps_per_s": n / dt, "single_env_resets": resets[0], "env_id": env_id}


def bench_batched(seconds: float, track: str, num_envs: int) -> dict:
    """Car-steps/s of a world of ``num_envs`` cars with every SCR sensor computed each step."""
    world = World(Track.load(track), num_groups=num_envs, cars_per_group=1, seed=0)
    rng = np.random.default_rng(0)
    world.place(
        np.arange(num_envs),
        rng.uniform(0, world.track.length, num_envs),
        rng.uniform(-2, 2, num_envs),
        rng.uniform(10, 30, num_envs),
    )
    actions = np.zeros((num_envs, car.N_ACTION))
    actions[:, car.A_STEER] = rng.uniform(-0.05, 0.05, num_envs)
    actions[:, car.A_ACCEL] = 0.4

    def step(_: int) -> None:
        world.step(actions)

    _timed_loop(step, min(0.5, seconds / 4))
    n, dt = _timed_loop(step, seconds)
    return {
        "batched_car_steps_per_s": n * num_envs / dt,
        "batched_world_steps_per_s": n / dt,
        "num_envs": num_envs,
    }


def bench_sim(seconds: float = 3.0, num_envs: int = 4096, track: str = DEFAULT_TRACK) -> dict:
    """The JSON of ``kerb bench sim``."""
    out: dict = {"track": track, "seconds_per_case": seconds}
    out.update(bench_single_env(seconds, track))
    out.update(bench_batched(seconds, track, num_envs))
    out["sensors"] = "full SCR set: 19 track + 5 focus + 36 opponents + scalars, every step"
    out["machine"] = {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numba_threads": int(__import__("numba").get_num_threads()),
    }
    return out
