"""Gymnasium ids of the kerb environments (registered on ``import kerb``)."""

from __future__ import annotations

import gymnasium as gym

ENV_IDS: dict[str, dict[str, object]] = {
    "kerb/LaneKeeping-v0": {},
    "kerb/LaneKeepingPixels-v0": {"pixels": True},
    "kerb/Traffic-v0": {"num_opponents": 5, "obs_keys": "traffic"},
    "kerb/LaneKeepingFlicker-v0": {"flicker_p": 0.5},
    "kerb/Racing-v0": {"reward": "racing"},
}
"""The single-car envs on the embedded simulator (each also natively batched through
``kerb.make_vec``)."""

MANY_CAR_IDS: dict[str, dict[str, object]] = {
    "kerb/MultiCar-v0": {"learnt_cars": 8, "obs_keys": "traffic", "start": "start_line"},
}
"""Envs with several learnt cars per track: a PettingZoo ``ParallelEnv`` through
``kerb.make_parallel``, and a vector env of one sub-environment per car through
``kerb.make_vec`` (for kerb's trainer); ``gymnasium.make`` says so."""

PARALLEL_ENV_IDS = tuple(MANY_CAR_IDS)
"""The ids ``kerb.make_parallel`` builds a PettingZoo ``ParallelEnv`` of."""

SCR_ENV_ID = "kerb/TorcsSCR-v0"
"""The lane-keeping task over an SCR server (real TORCS or ``kerb serve``); one env, no
native vector env."""


def register_envs() -> None:
    """Register every kerb env id with Gymnasium (idempotent)."""
    for env_id, kwargs in {**ENV_IDS, **MANY_CAR_IDS}.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="kerb.envs.driving_env:DrivingEnv",
            kwargs=dict(kwargs),
            vector_entry_point="kerb.envs.vector_env:DrivingVectorEnv",
        )
    if SCR_ENV_ID not in gym.registry:
        gym.register(id=SCR_ENV_ID, entry_point="kerb.envs.scr_env:TorcsSCREnv")
