"""One rung of one trial of ``kerb tune``: train one seed of a configuration up to a step
count (resuming its run directory from the last checkpoint) and score its validation
evaluations.

A seed's directory holds ``run/`` (an ordinary kerb run directory, evaluated on the validation
track only) and ``rung<STEP>.json`` (written atomically when the rung is done), so a rung
killed at any point is trained again from the run's last checkpoint and a finished one is
read back.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from kerb.fileio import atomic_write_text

RUN_DIR = "run"


@dataclass(frozen=True)
class RungTask:
    """Train ``seed`` of a configuration (a tuned base and overrides) to ``steps``."""

    algo: str
    env_id: str
    base: dict[str, Any]
    """The run's base: the tuned default's sections (:attr:`kerb.apps.defaults.Tuned.base`)."""
    overrides: dict[str, str]
    """``kerb train`` override texts on top of ``base`` (the trial's point and fixed keys)."""
    seed: int
    steps: int
    """Env steps the run has trained when the rung ends."""
    directory: str
    """The seed's directory (``run/`` and the rung records)."""

    def to_plain(self) -> dict[str, Any]:
        return asdict(self)


def rung_file(directory: Path, steps: int) -> Path:
    return directory / f"rung{steps}.json"


def validation_score(scalars: dict[str, float], max_laps: int, speed_limit: float | None) -> float:
    """What a trial maximises, from one validation evaluation: the fraction of the laps driven
    times the mean speed [km/h], a speed over the env's limit counting as far below it as it
    is over (the ranking of ``best_by=speed``). A policy that never leaves the road at the
    limit scores the limit; one that leaves it halfway scores half its speed."""
    speed = float(scalars["mean_speed_kmh"])
    if speed_limit:
        speed = min(speed, 2.0 * speed_limit - speed)
    laps = min(float(scalars["laps_mean"]), float(max_laps))
    return round(laps / max_laps * max(speed, 0.0), 4)


def _ray_node() -> str | None:
    """The id of the Ray node this rung ran on (None outside a Ray task)."""
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return None
    return str(ray.get_runtime_context().get_node_id())


def train_rung(task: RungTask) -> dict[str, Any]:
    """Train ``task``'s seed up to ``task.steps`` and score its latest validation
    evaluation; the rung's record (also written to ``rung<STEP>.json``)."""
    from kerb.train.checkpoint import list_checkpoints
    from kerb.train.config import CONFIG_FILE, make_run_config, read_run_config, with_steps
    from kerb.train.loop import train

    directory = Path(task.directory)
    record_path = rung_file(directory, task.steps)
    if record_path.exists():
        return json.loads(record_path.read_text())
    directory.mkdir(parents=True, exist_ok=True)
    run_dir = directory / RUN_DIR
    if run_dir.exists() and not list_checkpoints(run_dir):
        # Killed before its step-0 checkpoint: nothing to keep, and a new run needs it empty.
        shutil.rmtree(run_dir)
    t0 = time.perf_counter()
    if (run_dir / CONFIG_FILE).exists():
        saved = read_run_config(run_dir).train
        summary = train(with_steps(saved, task.steps), None, run_dir, resume=True, progress=False)
    else:
        texts = {**task.overrides, "seed": str(task.seed), "steps": str(task.steps)}
        run = make_run_config(task.algo, task.env_id, texts, base=task.base)
        summary = train(run, None, run_dir, progress=False)
    if summary["interrupted"]:
        raise KeyboardInterrupt(f"{run_dir}: training interrupted by {summary['interrupted']}")
    cfg = read_run_config(run_dir).train
    scalars = summary.get("final_eval")
    if not scalars:
        raise RuntimeError(f"{run_dir}: the run made no validation evaluation")
    record = {
        "seed": task.seed,
        "steps": summary["steps"],
        "eval_track": cfg.eval_track,
        "eval": scalars,
        "score": validation_score(
            scalars, cfg.eval_max_laps, cfg.env_options.get("speed_limit_kmh")
        ),
        "train_wall_time_s": summary["wall_time_s"],
        "session_wall_time_s": round(time.perf_counter() - t0, 1),
        "steps_per_s": summary["steps_per_s"],
        "ray_node": _ray_node(),
    }
    atomic_write_text(record_path, json.dumps(record, indent=2))
    return record
