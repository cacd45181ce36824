"""``kerb reproduce paper``: units run once, finished units are kept, a killed unit resumes, and
the report's numbers are those of the units' results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kerb.apps.cli import main
from kerb.apps.experiments.jobs import (
    DEMONSTRATOR,
    EvalSpec,
    ExperimentError,
    JobSpec,
    run_unit,
)
from kerb.apps.experiments.paper_cells import CELLS, LAPS, cells_named, paper_jobs
from kerb.apps.experiments.report import score_matrix
from kerb.apps.experiments.runner import plan_units, reproduce, unit_dir
from kerb.apps.experiments.stats import iqm
from kerb.train.config import make_train_config
from kerb.train.rollout import EXPERTS

TRACKS = ("test",)


def tiny_job(steps: int = 400, **train: object) -> JobSpec:
    return JobSpec(
        name="tiny",
        algo="dqn",
        env_id="kerb/LaneKeeping-v0",
        steps=steps,
        env_kwargs=(("track", "oval"),),
        agent_overrides=(("batch_size", "16"), ("learning_starts", "100")),
        train=tuple(sorted({"num_envs": 2, "eval_every": 0, **train}.items())),
        evaluation=EvalSpec(
            "kerb/LaneKeeping-v0", TRACKS, max_laps=1, max_steps=150, checkpoint="latest"
        ),  # fmt: skip
    )


def test_units_shared_by_cells_run_once_in_cell_order() -> None:
    cells = cells_named(("lane_keeping", "replay", "smoothness"))
    units = plan_units(cells, [0, 1])
    assert units == [
        ("dqn", 0), ("ddac", 0), ("dqn", 1), ("ddac", 1), ("dqn_online", 0), ("dqn_online", 1)
    ]  # fmt: skip
    with pytest.raises(ValueError, match="unknown cell"):
        cells_named(("lane_keeping", "nope"))


def test_every_cell_names_jobs_with_valid_train_configs() -> None:
    for tier in ("full", "quick"):
        jobs = paper_jobs(tier, ("test", "g-track-1"))
        for cell in CELLS:
            for arm in cell.arms:
                job = jobs[arm]
                if job.algo == DEMONSTRATOR:
                    assert job.expert in EXPERTS and job.steps == 0
                    continue
                fields = {**dict(job.train), "steps": job.steps, "seed": 0}
                make_train_config(job.algo, job.env_id, fields, dict(job.env_kwargs))
    full = paper_jobs("full", TRACKS)
    # The budgets of the measured benchmarks: DQN's is 20 minutes at one core's rate.
    assert (full["dqn"].steps, full["ddac"].steps, full["dagger"].steps) == (
        1_560_000, 450_000, 160_000
    )  # fmt: skip
    assert dict(full["dqn_online"].agent_overrides)["replay"] == "false"
    assert "replay" not in dict(full["dqn"].agent_overrides)
    # The attention cell distils pixel students with the pixel env's tuned DAgger.
    for net in ("cnn", "soft_attention", "glimpse"):
        job = full[net]
        assert (job.algo, dict(job.agent_overrides)["net"], job.profile) == ("dagger", net, True)
        assert dict(job.env_kwargs)["speed_bar"] is True and job.steps == 160_000
    # The best validation checkpoint is judged where the job keeps one, else the last.
    assert full["dqn"].evaluation.checkpoint == "best"
    assert full["dagger"].evaluation.checkpoint == "latest"
    with pytest.raises(ValueError, match="tier"):
        paper_jobs("medium", TRACKS)


def test_a_finished_unit_is_read_back_and_a_changed_job_is_refused(tmp_path: Path) -> None:
    job = tiny_job()
    first = run_unit(job, 0, tmp_path / "u")
    assert first["train"]["steps"] == 400
    assert first["resumed"] is False
    assert set(first["eval"]) == set(TRACKS)
    assert first["eval"]["test"]["laps_mean"] == 0.0
    assert json.loads((tmp_path / "u" / "result.json").read_text()) == first
    metrics = tmp_path / "u" / "run" / "metrics.jsonl"
    stamp = metrics.stat().st_mtime_ns
    assert run_unit(job, 0, tmp_path / "u") == first
    assert metrics.stat().st_mtime_ns == stamp  # not trained again
    with pytest.raises(ExperimentError, match="another job"):
        run_unit(tiny_job(steps=500), 0, tmp_path / "u")


@pytest.mark.parametrize("left", [("metrics.jsonl", ".lock"), ("config.yaml", "metrics.jsonl")])
def test_a_unit_killed_before_its_first_checkpoint_starts_afresh(
    tmp_path: Path, left: tuple[str, ...]
) -> None:
    """A worker killed while creating its run directory leaves files but no checkpoint: the
    retried unit trains from scratch instead of refusing a non-empty directory."""
    job = tiny_job()
    fresh = run_unit(job, 0, tmp_path / "fresh")
    run = tmp_path / "u" / "run"
    run.mkdir(parents=True)
    for name in left:
        (run / name).write_text("partial\n")
    again = run_unit(job, 0, tmp_path / "u")
    assert again["resumed"] is False and again["train"]["steps"] == 400
    assert again["eval"] == fresh["eval"]


def test_a_demonstrator_unit_trains_nothing_and_is_judged_like_a_policy(tmp_path: Path) -> None:
    """The traffic demonstrator among 2 slower cars on a lap of ``test``: no run directory,
    no training steps, the evaluation's metrics, the same for the same seed."""
    env = (("num_opponents", 2), ("opponent_speed_kmh", (54.0, 72.0)), ("pedal", True),
           ("speed_limit_kmh", 90.0))  # fmt: skip
    job = JobSpec(
        name="demo", algo=DEMONSTRATOR, env_id="kerb/Traffic-v0", steps=0, env_kwargs=env,
        agent_overrides=(("expert", "traffic"),),
        evaluation=EvalSpec("kerb/Traffic-v0", TRACKS, max_laps=1, checkpoint="latest"),
    )  # fmt: skip
    first = run_unit(job, 0, tmp_path / "u0")
    assert first["train"]["steps"] == 0 and not (tmp_path / "u0" / "run").exists()
    assert first["command"].startswith("kerb drive --expert traffic --env kerb/Traffic-v0")
    ev = first["eval"]["test"]
    assert ev["laps_mean"] == 1.0 and ev["off_track_rate"] == 0.0
    assert ev["collision_events"] == 0 and ev["distance_km"] > 1.0
    assert run_unit(job, 0, tmp_path / "u0") == first
    again = run_unit(job, 0, tmp_path / "u0b")  # same seed, same traffic, same drive
    assert again["eval"] == first["eval"]


def test_reproduce_writes_the_report_from_the_units_and_resumes(tmp_path: Path) -> None:
    lines: list[str] = []
    report = reproduce(
        tmp_path, quick=True, cells=("smoothness",), seeds=2, workers=1, log=lines.append
    )
    text = (tmp_path / "report.md").read_text()
    assert "3. Steering smoothness" in text and "IQM [95% CI]" in text
    assert report["cells"]["smoothness"]["finished_units"] == 4
    assert "smoothness" not in report["cells_not_run"] and "attention" in report["cells_not_run"]
    assert "Cells not in this run:" in text and "(`--cells attention`)" in text
    # Every number comes from the units' result.json: recompute one.
    results = {
        (j, s): json.loads((unit_dir(tmp_path, j, s) / "result.json").read_text())
        for j in ("dqn", "ddac")
        for s in (0, 1)
    }
    tracks = tuple(report["tracks"])
    jerk = report["cells"]["smoothness"]["steer_jerk"]["dqn"]["iqm"]["value"]
    metric = next(m for m in CELLS[2].metrics if m.key == "steer_jerk")
    assert jerk == pytest.approx(iqm(score_matrix(results, "dqn", [0, 1], tracks, metric)))
    assert np.isfinite(jerk) and jerk > 0.0
    again: list[str] = []
    reproduce(tmp_path, quick=True, cells=("smoothness",), seeds=2, workers=1, log=again.append)
    assert "4 units (4 already finished)" in again[0]
    only: list[str] = []
    reproduce(tmp_path, quick=True, cells=("smoothness", "replay"), seeds=2, report_only=True,
              log=only.append)  # fmt: skip
    assert "6 units (4 already finished)" in only[0] and "report only" in only[0]
    assert not unit_dir(tmp_path, "dqn_online", 0).exists()  # nothing ran
    assert "Units finished: 2 of 4" in (tmp_path / "report.md").read_text()
    with pytest.raises(ExperimentError, match="tier"):
        reproduce(tmp_path, quick=False, cells=("smoothness",), seeds=2, log=again.append)
    # A finished unit of a changed job is refused, not reported as the new job's result.
    path = unit_dir(tmp_path, "ddac", 1) / "result.json"
    changed = json.loads(path.read_text())
    changed["spec"]["steps"] += 1
    path.write_text(json.dumps(changed))
    with pytest.raises(ExperimentError, match="holds another job"):
        reproduce(tmp_path, quick=True, cells=("smoothness",), seeds=2, log=again.append)
    assert score_matrix(results, "dqn", [0, 1], tracks, LAPS).shape == (2, len(tracks))


def test_the_cli_names_bad_cells_and_too_few_seeds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        main(["reproduce", "paper", "--out", str(tmp_path), "--cells", "lane_keeping,nope"])
    assert "unknown cell" in capsys.readouterr().err
    assert main(["reproduce", "paper", "--out", str(tmp_path), "--seeds", "1", "--quick"]) == 2
    assert "--seeds must be >= 2" in capsys.readouterr().err


def test_units_run_as_ray_tasks_on_a_local_cluster(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    lines: list[str] = []
    report = reproduce(
        tmp_path, quick=True, cells=("apprenticeship",), seeds=2, ray_address="local",
        log=lines.append,
    )  # fmt: skip
    assert report["cells"]["apprenticeship"]["finished_units"] == 4
    for job in ("dagger", "bc"):
        for seed in (0, 1):
            result = json.loads((unit_dir(tmp_path, job, seed) / "result.json").read_text())
            assert result["train"]["steps"] == 2 * 1_200
    assert sum(line.startswith("  finished") for line in lines) == 4


def test_a_label_is_not_part_of_the_job() -> None:
    import dataclasses

    job = tiny_job()
    assert dataclasses.replace(job, label="renamed").to_plain() == job.to_plain()


def test_lower_is_better_metrics_compare_the_right_way_round() -> None:
    from kerb.apps.experiments.paper_cells import JERK, Cell
    from kerb.apps.experiments.report import _metric_section

    jobs = {"a": tiny_job(), "b": tiny_job()}
    cell = Cell("c", "c", "claim", ("a", "b"), (JERK,))
    smooth = {("a", s): {"eval": {"test": {"steer_jerk": 0.01 + 0.001 * s}}} for s in range(5)}
    abrupt = {("b", s): {"eval": {"test": {"steer_jerk": 0.30 + 0.01 * s}}} for s in range(5)}
    _, data = _metric_section(cell, JERK, jobs, {**smooth, **abrupt}, list(range(5)), TRACKS)
    cmp = data["comparison"]
    assert cmp["difference"] < 0 and cmp["a_better_clearly"] is True
    assert cmp["probability_of_improvement"] == 1.0
    _, data = _metric_section(cell, JERK, jobs, {("a", s): abrupt[("b", s)] for s in range(5)}
                              | {("b", s): smooth[("a", s)] for s in range(5)},
                              list(range(5)), TRACKS)  # fmt: skip
    assert data["comparison"]["a_better_clearly"] is False


def test_constant_arms_print_no_welch_p() -> None:
    from kerb.apps.experiments.paper_cells import JERK, Cell
    from kerb.apps.experiments.report import _metric_section

    jobs = {"a": tiny_job(), "b": tiny_job()}
    cell = Cell("c", "c", "claim", ("a", "b"), (JERK,))
    for jerk_b in (0.02, 0.05):
        results = {("a", s): {"eval": {"test": {"steer_jerk": 0.02}}} for s in range(3)}
        results |= {("b", s): {"eval": {"test": {"steer_jerk": jerk_b}}} for s in range(3)}
        lines, data = _metric_section(cell, JERK, jobs, results, list(range(3)), TRACKS)
        assert data["comparison"]["welch_p_value"] is None
        text = "\n".join(lines)
        assert "Welch p = n/a (every seed alike in both arms);" in text
        assert "Welch p = 1" not in text and "Welch p = 0" not in text
        json.dumps(data, allow_nan=False)
    # With variance in one arm the p-value is printed.
    results[("b", 0)] = {"eval": {"test": {"steer_jerk": 0.2}}}
    lines, data = _metric_section(cell, JERK, jobs, results, list(range(3)), TRACKS)
    p = data["comparison"]["welch_p_value"]
    assert 0.0 < p < 1.0 and f"Welch p = {p:.2g};" in "\n".join(lines)


def test_a_drive_that_stood_still_is_a_named_failure_not_a_zero_rate() -> None:
    """A seed whose drive made no distance has no contacts-per-km rate: the report names it
    as a failed drive and keeps it out of the statistics, instead of averaging in a 0."""
    from kerb.apps.experiments.paper_cells import COLL, Cell
    from kerb.apps.experiments.report import _metric_section

    jobs = {"a": tiny_job(), "b": tiny_job()}
    cell = Cell("c", "c", "claim", ("a", "b"), (COLL,))
    results = {("a", s): {"eval": {"test": {"collision_events_per_km": 0.5 * s}}} for s in range(3)}
    results |= {("b", s): {"eval": {"test": {"collision_events_per_km": 1.0}}} for s in range(3)}
    results[("a", 1)] = {"eval": {"test": {"collision_events_per_km": None}}}
    lines, data = _metric_section(cell, COLL, jobs, results, list(range(3)), TRACKS)
    text = "\n".join(lines)
    assert "counts as a failure, not as 0" in text
    assert data["dropped_seeds"] == [f"{jobs['a'].title}: seed 1"]
    assert data["a"]["per_run"] == [0.0, 1.0]
