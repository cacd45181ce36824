"""What the benchmarks that set Stable-Baselines3 beside kerb share (``learning_speed.py``,
``ppo_vs_sb3.py``): kerb's native vector env behind SB3's VecEnv API, an SB3 model as the
policy kerb's evaluation drives, the activation names, the short form of an evaluation, and
kerb's training throughput read back from a run's metrics.

Not a package: the scripts beside it import it by name (``python benchmarks/<script>.py`` puts
this folder on ``sys.path``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from kerb.envs.actions import ActionTiling
from kerb.train.logger import read_metrics

EVAL_KEYS = ("laps_mean", "off_track_rate", "mean_speed_kmh", "mean_abs_track_pos", "steer_jerk")
"""The metrics of an evaluation that the result files keep (:func:`short_eval`)."""


def short_eval(ev: dict[str, Any]) -> dict[str, Any]:
    """The :data:`EVAL_KEYS` of an evaluation (``kerb.train.evaluate.evaluate``'s result)."""
    return {k: ev[k] for k in EVAL_KEYS}


class SB3Policy:
    """The deterministic policy of a Stable-Baselines3 model, as kerb's evaluation expects
    (``act(obs, explore=False)``, ``discrete``, ``start_episodes``). ``normalize_obs``: what
    turns the env's observation into the model's input (a ``VecNormalize``'s
    ``normalize_obs``, which leaves its statistics alone), if anything."""

    algo: ClassVar[str] = "sb3"

    def __init__(
        self,
        model: Any,
        discrete: bool,
        tiling: ActionTiling | None,
        normalize_obs: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.model = model
        self.discrete = discrete
        self.normalize_obs = normalize_obs

        class _Config:
            pass

        self.config = _Config()
        self.config.tiling = tiling

    def start_episodes(self, starts: np.ndarray) -> None:
        """Feed-forward: nothing is kept between steps."""

    def act(self, obs: np.ndarray, *, explore: bool) -> np.ndarray:
        if self.normalize_obs is not None:
            obs = self.normalize_obs(obs)
        action, _ = self.model.predict(obs, deterministic=not explore)
        return np.asarray(action)


def sb3_vec_env(venv: Any) -> Any:
    """kerb's native vector env (the batched world kerb's own loop steps, with its track
    schedule) behind Stable-Baselines3's VecEnv API: same-step autoreset, the episode's last
    observation in ``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]`` on a
    truncation (so SB3 bootstraps it, as kerb does)."""
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    class _Adapter(VecEnv):
        def __init__(self) -> None:
            super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
            self._actions: np.ndarray | None = None

        def reset(self) -> np.ndarray:
            obs, _ = venv.reset(seed=self._seeds[0])
            self._reset_seeds()
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
            obs, rewards, terminated, truncated, info = venv.step(self._actions)
            dones = terminated | truncated
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = info["final_obs"][i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            return obs, rewards.astype(np.float32), dones, infos

        def close(self) -> None:
            venv.close()

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            return [getattr(venv, attr_name)] * len(self._get_indices(indices))

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            raise NotImplementedError("kerb's vector env has no per-env attributes to set")

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
            raise NotImplementedError("kerb's vector env has no per-env methods")

        def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
            return [False] * len(self._get_indices(indices))

    return _Adapter()


def activation(name: str) -> Any:
    """The torch module class of kerb's activation ``name`` (SB3's ``activation_fn``)."""
    import torch

    table = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}
    if name not in table:
        raise SystemExit(f"no SB3 counterpart of kerb's activation {name!r}")
    return table[name]


def kerb_windows(run_dir: Path) -> Iterator[tuple[dict[str, Any], int, float]]:
    """Each row of a kerb run's ``metrics.jsonl`` with the env steps and the seconds of
    training up to it: the sums over the logged windows (``charts/steps_per_s``, each window's
    time without the evaluations and checkpoints in it)."""
    steps = 0
    seconds = 0.0
    prev = 0
    for row in read_metrics(run_dir):
        rate = row.get("charts/steps_per_s")
        if rate is not None:
            d = row["step"] - prev
            prev = row["step"]
            if d > 0 and rate > 0:
                steps += d
                seconds += d / rate
        yield row, steps, seconds


def kerb_throughput(run_dir: Path) -> dict[str, Any]:
    """Env steps/s of kerb's training loop over its logged windows (see :func:`kerb_windows`),
    and the updates/s."""
    steps, seconds, updates = 0, 0.0, 0.0
    total_updates = None
    for row, row_steps, row_seconds in kerb_windows(run_dir):
        total_updates = row.get("charts/updates", total_updates)
        if row_seconds > seconds:
            updates += (row_seconds - seconds) * row.get("charts/updates_per_s", 0.0)
        steps, seconds = row_steps, row_seconds
    if not seconds:
        raise SystemExit(f"no charts/steps_per_s logged in {run_dir}")
    return {
        "steps": int(steps),
        "seconds": seconds,
        "steps_per_s": steps / seconds,
        "updates": None if total_updates is None else int(total_updates),
        "updates_per_s": updates / seconds,
    }
