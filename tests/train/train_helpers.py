"""Small real agents and configs shared by the training tests."""

from __future__ import annotations

from typing import Any

from kerb.train.config import TrainConfig, make_train_config, split_overrides

DQN_SMALL = [
    "hidden=32,32",
    "batch_size=32",
    "learning_starts=300",
    "buffer_size=5000",
    "epsilon_decay_steps=2000",
]
DDAC_SMALL = [
    "actor_hidden=32,32",
    "critic_hidden=32,32",
    "batch_size=32",
    "learning_starts=300",
    "buffer_size=5000",
]
TIMING_KEYS = {"wall_time_s", "charts/steps_per_s", "charts/updates_per_s"}


def small_pairs(algo: str = "dqn", extra: list[str] | None = None) -> list[str]:
    """``key=value`` overrides of a fast run on the oval: tiny networks, 2 envs, frequent logs,
    no evaluation, no time-based checkpoints; ``extra`` adds or replaces keys."""
    base = (DQN_SMALL if algo == "dqn" else DDAC_SMALL) + [
        "num_envs=2",
        "log_every=500",
        "eval_every=0",
        "checkpoint_every_s=0",
        "env.track=oval",
    ]
    pairs = {p.partition("=")[0]: p for p in base}
    pairs.update({p.partition("=")[0]: p for p in extra or []})
    return list(pairs.values())


def small_run(
    algo: str = "dqn", steps: int = 3000, extra: list[str] | None = None
) -> tuple[TrainConfig, dict[str, str]]:
    """The :func:`small_pairs` run as (TrainConfig, agent overrides)."""
    train, env, agent = split_overrides(small_pairs(algo, extra))
    cfg = make_train_config(algo, "kerb/LaneKeeping-v0", {"steps": steps, **train}, env)
    return cfg, agent


def without_timing(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Metric lines without the wall-clock dependent values."""
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]
