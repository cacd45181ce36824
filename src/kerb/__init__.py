"""kerb: deep reinforcement learning for autonomous driving, on a fast TORCS-like simulator.

``import kerb`` registers the Gymnasium ids ``kerb/LaneKeeping-v0``, ``kerb/LaneKeepingPixels-v0``,
``kerb/Traffic-v0``, ``kerb/LaneKeepingFlicker-v0`` and ``kerb/MultiCar-v0`` (several learnt
cars on one track: ``kerb.make_parallel`` gives its PettingZoo ``ParallelEnv``).
"""

from __future__ import annotations

from typing import Any

from kerb.envs.registration import register_envs

__version__ = "0.2.0"

register_envs()


def make_vec(env_id: str, num_envs: int = 1, **kwargs: Any):  # noqa: ANN201
    """A natively batched ``gymnasium.vector.VectorEnv`` of a kerb env id."""
    from kerb.envs.vector_env import make_vec as _make_vec

    return _make_vec(env_id, num_envs, **kwargs)


def make_parallel(env_id: str, num_cars: int | None = None, **kwargs: Any):  # noqa: ANN201
    """A PettingZoo ``ParallelEnv`` of a many-car kerb env id (``kerb/MultiCar-v0``): one agent
    per learnt car, ``num_cars`` of them (default: the id's, 8); ``kwargs`` as
    :class:`kerb.envs.parallel_env.MultiCarParallelEnv` takes them."""
    from kerb.envs.parallel_env import MultiCarParallelEnv
    from kerb.envs.registration import MANY_CAR_IDS, PARALLEL_ENV_IDS

    if env_id not in PARALLEL_ENV_IDS:
        raise ValueError(
            f"unknown parallel env id {env_id!r}; the ids: {', '.join(PARALLEL_ENV_IDS)}"
        )
    base = dict(MANY_CAR_IDS[env_id])
    cars = int(base.pop("learnt_cars")) if num_cars is None else num_cars
    base.pop("learnt_cars", None)
    return MultiCarParallelEnv(cars, **{**base, **kwargs})


__all__ = ["__version__", "make_parallel", "make_vec"]
