"""Training: the loop, its config, logging, checkpoints, evaluation and learning curves.

``train(cfg, agent, out_dir)`` fills a run directory::

    config.yaml                train config + agent config (read back by resume, eval, render)
    metrics.jsonl              one JSON object per logged step (charts/, losses/, eval/ keys)
    events.out.tfevents.*      the same scalars for TensorBoard
    checkpoints/latest         name of the newest complete checkpoint
    checkpoints/step_XXXXXXXXX/{agent.safetensors, buffer.npz, env_state.npz, train_state.json}
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "TrainConfig": "kerb.train.config",
    "split_overrides": "kerb.train.config",
    "make_train_config": "kerb.train.config",
    "read_run_config": "kerb.train.config",
    "make_run_config": "kerb.train.config",
    "train": "kerb.train.loop",
    "evaluate": "kerb.train.evaluate",
    "load_agent": "kerb.train.evaluate",
    "render_episode": "kerb.train.evaluate",
    "plot_curves": "kerb.train.plot",
    "Logger": "kerb.train.logger",
    "load_checkpoint": "kerb.train.checkpoint",
    "save_checkpoint": "kerb.train.checkpoint",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'kerb.train' has no attribute {name!r}")


__all__ = list(_LAZY)
