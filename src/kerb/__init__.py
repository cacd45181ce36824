"""kerb: deep reinforcement learning for autonomous driving, on a fast TORCS-like simulator.

``import kerb`` registers the Gymnasium ids ``kerb/LaneKeeping-v0``, ``kerb/LaneKeepingPixels-v0``,
``kerb/Traffic-v0`` and ``kerb/LaneKeepingFlicker-v0``.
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


__all__ = ["__version__", "make_vec"]
