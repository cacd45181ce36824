"""Gymnasium environments over the embedded simulator.

Importing this package is cheap: the env classes load on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

from kerb.envs.registration import ENV_IDS, register_envs

_LAZY = {
    "DrivingEnv": "kerb.envs.driving_env",
    "DrivingTask": "kerb.envs.core",
    "TaskConfig": "kerb.envs.core",
    "DrivingVectorEnv": "kerb.envs.vector_env",
    "make_vec": "kerb.envs.vector_env",
    "env_spaces": "kerb.envs.vector_env",
    "ActionTiling": "kerb.envs.actions",
    "TiledActions": "kerb.envs.actions",
    "TiledVectorActions": "kerb.envs.actions",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kerb.envs' has no attribute {name!r}")


__all__ = ["ENV_IDS", "register_envs", *_LAZY]
