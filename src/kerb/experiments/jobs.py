"""One training job of an experiment, run for one seed: train (or resume), evaluate on held-out
tracks, optionally profile, and record everything in the unit's ``result.json``.

A unit directory holds ``run/`` (an ordinary kerb run directory) and, once the unit finished,
``result.json`` (written atomically, last). A unit killed at any point is picked up again by
:func:`run_unit`: a finished one is read back, a started one resumes from its last checkpoint.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from kerb.fileio import atomic_write_text

RESULT_FILE = "result.json"
RUN_DIR = "run"

EVAL_KEYS = (
    "laps_mean",
    "laps_completed",
    "off_track_rate",
    "mean_abs_track_pos",
    "mean_speed_kmh",
    "max_speed_kmh",
    "steer_jerk",
    "lateral_accel_mean",
    "distance_km",
    "collisions",
    "collisions_per_km",
    "collision_events",
    "collision_events_per_km",
)
"""What a unit keeps of :func:`kerb.train.evaluate.evaluate` per held-out track."""


class ExperimentError(ValueError):
    """An experiment directory that does not fit the experiment asked for, or a failed unit."""


@dataclass(frozen=True)
class EvalSpec:
    """How a trained policy is judged: deterministic episodes from the start line."""

    env_id: str
    """Env of the evaluation (usually the training env's id)."""
    tracks: tuple[str, ...]
    """Held-out tracks (never trained on)."""
    episodes: int = 1
    """Deterministic episodes per track (seeds 0..episodes-1)."""
    max_laps: int = 3
    """Laps after which an episode ends."""
    max_steps: int | None = None
    """Step cap of an episode (None: the evaluation default of 3 minutes per lap)."""
    checkpoint: str = "best"
    """Checkpoint judged (``best`` on the validation track, or ``latest``)."""
    env_kwargs: tuple[tuple[str, Any], ...] | None = None
    """Env options of the evaluation (None: the training env's)."""


@dataclass(frozen=True)
class JobSpec:
    """A training job: ``kerb train --algo ALGO --env ENV_ID`` with these options."""

    name: str
    """Unique name within an experiment (a directory name)."""
    algo: str
    env_id: str
    steps: int
    """Training budget [env steps]."""
    env_kwargs: tuple[tuple[str, Any], ...]
    """Training env options as sorted (key, value) pairs."""
    agent_overrides: tuple[tuple[str, str], ...] = ()
    """Agent config overrides (``key=value`` strings as on the command line)."""
    train: tuple[tuple[str, Any], ...] = ()
    """Other :class:`kerb.train.config.TrainConfig` fields (num_envs, eval_every, ...)."""
    evaluation: EvalSpec | None = None
    profile: bool = False
    """Also count MACs and measure latency per decision (``kerb profile``)."""
    label: str = field(default="", compare=False)
    """A human name for tables and legends (default: ``name``)."""

    @property
    def title(self) -> str:
        return self.label or self.name

    def command(self, seed: int, out: str) -> str:
        """The ``kerb train`` command line that trains this job's ``seed`` alone."""
        parts = ["kerb train", f"--algo {self.algo}", f"--env {self.env_id}"]
        parts += [f"--steps {self.steps}", f"--seed {seed}", f"--out {out}"]
        parts += [f"{k}={_cli_value(v)}" for k, v in self.train]
        parts += [f"env.{k}={_cli_value(v)}" for k, v in self.env_kwargs]
        parts += [f"{k}={v}" for k, v in self.agent_overrides]
        return " ".join(parts)

    def to_plain(self) -> dict[str, Any]:
        """JSON-ready form (what ``result.json`` records and a resume compares)."""
        return json.loads(json.dumps(asdict(self)))


def _cli_value(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, dict):
        return "'" + json.dumps(value, separators=(",", ":")) + "'"
    return str(value)


def sorted_items(mapping: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted(mapping.items()))


def read_result(unit_dir: Path) -> dict[str, Any] | None:
    """The finished unit's result, or None when it has not finished."""
    path = unit_dir / RESULT_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ExperimentError(
            f"{path} is unreadable ({err}); delete it to run the unit again"
        ) from None


def run_unit(spec: JobSpec, seed: int, unit_dir: str | Path) -> dict[str, Any]:
    """Train ``spec`` for ``seed`` into ``unit_dir`` (resuming a started run), evaluate and
    profile it; the unit's result (also written to ``unit_dir/result.json``)."""
    from kerb.train.checkpoint import list_checkpoints
    from kerb.train.config import CONFIG_FILE, make_train_config
    from kerb.train.loop import train

    unit = Path(unit_dir)
    done = read_result(unit)
    plain = spec.to_plain()
    if done is not None:
        if done.get("spec") != plain or done.get("seed") != seed:
            raise ExperimentError(
                f"{unit} holds a result of another job; use a new --out for a changed experiment"
            )
        return done
    run_dir = unit / RUN_DIR
    t0 = time.perf_counter()
    started = (run_dir / CONFIG_FILE).exists()
    if started and not list_checkpoints(run_dir):
        # Killed between writing config.yaml and its step-0 checkpoint: nothing to keep.
        shutil.rmtree(run_dir)
        started = False
    if started:
        summary = train(None, None, run_dir, resume=True, progress=False)
    else:
        fields = {**dict(spec.train), "steps": spec.steps, "seed": seed}
        cfg = make_train_config(spec.algo, spec.env_id, fields, dict(spec.env_kwargs))
        summary = train(cfg, dict(spec.agent_overrides), run_dir, progress=False)
    if summary["interrupted"]:
        raise ExperimentError(f"{run_dir}: training interrupted by {summary['interrupted']}")
    result: dict[str, Any] = {
        "job": spec.name,
        "seed": seed,
        "spec": plain,
        "command": spec.command(seed, str(run_dir)),
        "train": {k: summary.get(k) for k in ("steps", "wall_time_s", "steps_per_s")},
        "resumed": started,
    }
    if spec.evaluation is not None:
        result["eval"] = evaluate_unit(run_dir, spec.evaluation)
    if spec.profile:
        from kerb.train.profile import profile_run

        prof = profile_run(run_dir)
        result["profile"] = {k: v for k, v in prof.items() if k not in ("run_dir",)}
    result["unit_wall_time_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(unit / RESULT_FILE, json.dumps(result, indent=2))
    return result


def evaluate_unit(run_dir: Path, ev: EvalSpec) -> dict[str, dict[str, Any]]:
    """The metrics of ``ev`` per held-out track."""
    from kerb.train.evaluate import evaluate

    out = {}
    for track in ev.tracks:
        res = evaluate(
            run_dir,
            ev.env_id,
            track,
            episodes=ev.episodes,
            seed=0,
            max_laps=ev.max_laps,
            checkpoint=ev.checkpoint,
            env_kwargs=None if ev.env_kwargs is None else dict(ev.env_kwargs),
            max_steps=ev.max_steps,
        )
        out[track] = {k: res[k] for k in EVAL_KEYS if k in res}
        out[track]["checkpoint_step"] = res.get("checkpoint_step")
    return out
