"""A trained kerb run as the privileged teacher of DAgger and behaviour cloning (``kerb train
--algo dagger --teacher RUN_DIR``): the student reads what its env gives (pixels, say), the
teacher the state its own env gave it in training, built from the same cars' SCR sensors.

The teacher's observation layout (``obs_keys``, rangefinder angles) comes from its run's env; its
actions must lie in the student env's action box (the same ``pedal`` setting). A recurrent
teacher keeps one state per sub-environment, started afresh where an episode starts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from kerb.envs.observations import ObservationSpec
from kerb.envs.vector_env import env_spaces
from kerb.errors import ConfigError
from kerb.train.config import action_tiling, global_generators_kept, read_run_config
from kerb.train.evaluate import load_agent


@dataclasses.dataclass
class Teacher:
    """A run's policy acting on the state of a student's vector env."""

    run_dir: Path
    agent: Any
    """The teacher agent, built as for evaluation and restored from its checkpoint."""
    spec: ObservationSpec
    """The teacher's observation layout over the SCR sensor rows."""
    venv: Any
    """The student's kerb vector env (pixels or not), whose cars the teacher reads."""
    table: np.ndarray | None
    """A discrete teacher's tile table (tile index -> action), else None."""

    def observations(self) -> np.ndarray:
        """The teacher's observations (B, D) float32 of the student env's current states."""
        rows = [
            self.spec.build_rows(
                t.world.sensors, t.ego, np.zeros((len(t.ego), self.spec.size), np.float32)
            )  # fmt: skip
            for t in self.venv.tasks
        ]
        return np.concatenate(rows) if len(rows) > 1 else rows[0].copy()

    def __call__(self) -> np.ndarray:
        """The teacher's actions (B, A) float32 in env units for the current states."""
        actions = np.asarray(self.agent.act(self.observations(), explore=False))
        if self.table is not None:
            actions = self.table[actions.astype(np.int64)]
        return actions.astype(np.float32)

    def start_episodes(self, starts: np.ndarray) -> None:
        """Start a recurrent teacher's state afresh in the sub-environments ``starts`` (B,)."""
        start = getattr(self.agent, "start_episodes", None)
        if start is not None:
            start(np.asarray(starts, dtype=np.bool_))


def _env_kwargs(env_id: str, options: dict[str, Any]) -> dict[str, Any]:
    return {**gym.spec(env_id).kwargs, **options}


def load_teacher(run_dir: str | Path, venv: Any, checkpoint: str | int = "latest") -> Teacher:
    """The policy of ``run_dir``'s checkpoint as the teacher of ``venv``'s sub-environments.

    ConfigError when the directory is not a run, the teacher reads pixels (it must read the
    state), its rangefinders point elsewhere than the student env's, or it acts in another action
    box."""
    from kerb.agents.registry import ALGOS

    run_dir = Path(run_dir)
    run = read_run_config(run_dir)
    cfg = run.train
    teacher_env = _env_kwargs(cfg.env_id, cfg.env_options)
    if teacher_env.get("pixels"):
        raise ConfigError(
            f"teacher {run_dir} reads pixels ({cfg.env_id}); a privileged teacher reads the "
            "state: train it on a sensor env such as kerb/LaneKeeping-v0"
        )
    _, factory = ALGOS[cfg.algo]
    if factory is None:
        raise ConfigError(f"teacher {run_dir}: --algo {cfg.algo} runs hold no single policy")
    student = venv.task.config
    angles = teacher_env.get("track_angles_deg")
    if (tuple(angles) if angles is not None else None) != student.track_angles_deg:
        raise ConfigError(
            f"teacher {run_dir} reads rangefinders at {angles or 'the default angles'}, the "
            f"student env at {student.track_angles_deg or 'the default angles'}: set "
            "env.track_angles_deg to match"
        )
    obs_space, action_space = env_spaces(cfg.env_id, **cfg.env_options)
    student_space = venv.single_action_space
    # Built as evaluation builds it (on the CPU); the student's global draws stay as they were.
    with global_generators_kept():
        agent, _ = load_agent(run_dir, checkpoint)
    table = None
    if agent.discrete:
        table = np.asarray(action_tiling(agent).table, dtype=np.float32)
    low = table.min(axis=0) if table is not None else np.asarray(action_space.low)
    high = table.max(axis=0) if table is not None else np.asarray(action_space.high)
    if (
        low.shape != student_space.shape
        or np.any(low < student_space.low - 1e-6)
        or np.any(high > student_space.high + 1e-6)
    ):
        raise ConfigError(
            f"teacher {run_dir} acts in {action_space} (pedal={bool(teacher_env.get('pedal'))}), "
            f"the student env in {student_space} (pedal={bool(student.pedal)}): set env.pedal "
            "to match"
        )
    spec = ObservationSpec.from_keys(teacher_env.get("obs_keys", "default"))
    expected = tuple(obs_space.shape)
    if (spec.size,) != expected:
        raise ConfigError(
            f"teacher {run_dir} reads observations of shape {expected}; its sensors give "
            f"({spec.size},)"
        )
    return Teacher(run_dir=run_dir, agent=agent, spec=spec, venv=venv, table=table)


def teacher_source(run_dir: str | Path, venv: Any) -> Callable[[], np.ndarray]:
    """:func:`load_teacher` as a demonstrator for :meth:`DAggerAgent.bind_expert`."""
    return load_teacher(run_dir, venv)
