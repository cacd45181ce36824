"""One training job of an experiment, run for one seed: train (or resume), evaluate on held-out
tracks, and record everything in the unit's ``result.json``.

A unit directory holds ``spec.json`` (the job it runs, written first), ``run/`` (an ordinary
kerb run directory), ``result.json`` (written atomically, last: the unit finished) and, for a
profiled job, ``profile.json``. A unit killed at any point is picked up again by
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

from kerb.errors import KerbError
from kerb.fileio import atomic_write_text

RESULT_FILE = "result.json"
SPEC_FILE = "spec.json"
PROFILE_FILE = "profile.json"
RUN_DIR = "run"

Unit = tuple[str, int]
"""(job name, seed)."""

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


DEMONSTRATOR = "demonstrator"
"""The ``algo`` of a job that trains nothing: it evaluates the demonstrator named by its
``expert`` agent override (:data:`kerb.train.rollout.EXPERTS`) as a policy."""


class ExperimentError(KerbError, ValueError):
    """An experiment directory that does not fit the experiment asked for, or a failed unit."""


class UnitInterrupted(KeyboardInterrupt):
    """A unit's training stopped on SIGINT or SIGTERM (its checkpoint is saved)."""


def unit_dir(out: Path, job: str, seed: int) -> Path:
    """Where the unit (``job``, ``seed``) of the experiment in ``out`` lives."""
    return Path(out) / "units" / job / f"seed{seed}"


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
    """Also count MACs and measure latency per decision (``kerb profile``, after training)."""
    label: str = field(default="", compare=False)
    """A human name for tables and legends (default: ``name``)."""

    @property
    def title(self) -> str:
        return self.label or self.name

    @property
    def expert(self) -> str | None:
        """The demonstrator a :data:`DEMONSTRATOR` job evaluates (None for a training job)."""
        return dict(self.agent_overrides).get("expert") if self.algo == DEMONSTRATOR else None

    def command(self, seed: int, out: str) -> str:
        """The ``kerb train`` command line that trains this job's ``seed`` alone (for a
        demonstrator, the ``kerb drive`` that drives it)."""
        if self.algo == DEMONSTRATOR:
            return f"kerb drive --expert {self.expert} --env {self.env_id} --track T --json"
        parts = ["kerb train", f"--algo {self.algo}", f"--env {self.env_id}"]
        parts += [f"--steps {self.steps}", f"--seed {seed}", f"--out {out}"]
        parts += [f"{k}={_cli_value(v)}" for k, v in self.train]
        parts += [f"env.{k}={_cli_value(v)}" for k, v in self.env_kwargs]
        parts += [f"{k}={v}" for k, v in self.agent_overrides]
        return " ".join(parts)

    def to_plain(self) -> dict[str, Any]:
        """JSON-ready form (what ``result.json`` records and a resume compares), without the
        display label."""
        plain = json.loads(json.dumps(asdict(self)))
        plain.pop("label")
        return plain


def _cli_value(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, dict):
        return "'" + json.dumps(value, separators=(",", ":")) + "'"
    if isinstance(value, list | tuple):
        return json.dumps(list(value), separators=(",", ":"))
    return str(value)


def sorted_items(mapping: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted(mapping.items()))


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON file of an experiment directory (None when absent); ExperimentError naming it
    when unreadable."""
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ExperimentError(f"{path} is unreadable ({err}); delete it to redo it") from None


def read_result(unit: Path) -> dict[str, Any] | None:
    """The finished unit's result, or None when it has not finished."""
    return read_json(unit / RESULT_FILE)


def check_spec(spec: JobSpec, seed: int, unit: Path) -> None:
    """ExperimentError when ``unit`` was started or finished for another job or seed."""
    plain = spec.to_plain()
    for name in (RESULT_FILE, SPEC_FILE):
        saved = read_json(unit / name)
        if saved is None:
            continue
        # Labels are for display: results written with one still belong to their job.
        old = {k: v for k, v in (saved.get("spec") or {}).items() if k != "label"}
        if old != plain or saved.get("seed") != seed:
            raise ExperimentError(
                f"{unit} holds another job ({name} differs from job {spec.name!r}, seed {seed}):"
                " use a new --out for a changed experiment"
            )


def run_unit(spec: JobSpec, seed: int, directory: str | Path) -> dict[str, Any]:
    """Train ``spec`` for ``seed`` into the unit ``directory`` (resuming a started run) and
    evaluate it; the unit's result (also written to ``directory/result.json``)."""
    from kerb.train.checkpoint import list_checkpoints
    from kerb.train.config import CONFIG_FILE, make_train_config
    from kerb.train.loop import train

    unit = Path(directory)
    check_spec(spec, seed, unit)
    done = read_result(unit)
    if done is not None:
        return done
    plain = spec.to_plain()
    unit.mkdir(parents=True, exist_ok=True)
    atomic_write_text(unit / SPEC_FILE, json.dumps({"spec": plain, "seed": seed}, indent=2))
    if spec.algo == DEMONSTRATOR:
        return _demonstrator_unit(spec, seed, unit)
    run_dir = unit / RUN_DIR
    t0 = time.perf_counter()
    if run_dir.exists() and not list_checkpoints(run_dir):
        # Killed before its step-0 checkpoint (while creating the directory or after writing
        # config.yaml): nothing to keep, and a fresh run needs the directory empty.
        shutil.rmtree(run_dir)
    started = (run_dir / CONFIG_FILE).exists()
    if started:
        summary = train(None, None, run_dir, resume=True, progress=False)
    else:
        fields = {**dict(spec.train), "steps": spec.steps, "seed": seed}
        cfg = make_train_config(spec.algo, spec.env_id, fields, dict(spec.env_kwargs))
        summary = train(cfg, dict(spec.agent_overrides), run_dir, progress=False)
    if summary["interrupted"]:
        raise UnitInterrupted(f"{run_dir}: training interrupted by {summary['interrupted']}")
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
    result["unit_wall_time_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(unit / RESULT_FILE, json.dumps(result, indent=2))
    return result


def _demonstrator_unit(spec: JobSpec, seed: int, unit: Path) -> dict[str, Any]:
    """A demonstrator job's unit: no training, its evaluation under seed ``seed``."""
    from kerb.train.evaluate import evaluate_demonstrator

    if spec.expert is None or spec.evaluation is None:
        raise ExperimentError(
            f"job {spec.name!r}: a demonstrator needs an expert and an evaluation"
        )
    t0 = time.perf_counter()
    ev = spec.evaluation
    evals = {}
    for track in ev.tracks:
        res = evaluate_demonstrator(
            spec.expert, ev.env_id, track, ev.episodes, seed=seed * 1000, max_laps=ev.max_laps,
            env_kwargs=dict(spec.env_kwargs if ev.env_kwargs is None else ev.env_kwargs),
            max_steps=ev.max_steps,
        )  # fmt: skip
        evals[track] = {k: res[k] for k in EVAL_KEYS if k in res}
        evals[track]["checkpoint_step"] = None
    result = {
        "job": spec.name,
        "seed": seed,
        "spec": spec.to_plain(),
        "command": spec.command(seed, ""),
        "train": {"steps": 0, "wall_time_s": 0.0, "steps_per_s": None},
        "resumed": False,
        "eval": evals,
        "unit_wall_time_s": round(time.perf_counter() - t0, 1),
    }
    atomic_write_text(unit / RESULT_FILE, json.dumps(result, indent=2))
    return result


def profile_unit(unit: Path) -> dict[str, Any]:
    """MACs, parameters and latency per decision of a finished unit's policy (``kerb
    profile``), measured once and kept in ``profile.json``. Run it while nothing else trains:
    the latency is wall time."""
    saved = read_json(unit / PROFILE_FILE)
    if saved is not None:
        return saved
    from kerb.apps.profile import profile_run

    prof = {k: v for k, v in profile_run(unit / RUN_DIR).items() if k != "run_dir"}
    atomic_write_text(unit / PROFILE_FILE, json.dumps(prof, indent=2))
    return prof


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
