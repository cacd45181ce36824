"""The training loop end to end: run directory, determinism, exact resume, crash safety."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from train_helpers import small_pairs, small_run, without_timing

from kerb.train.checkpoint import list_checkpoints, load_checkpoint
from kerb.train.config import ConfigError, read_run_config, with_steps
from kerb.train.logger import read_metrics
from kerb.train.loop import train

SRC = str(Path(__file__).resolve().parents[2] / "src")


def _steps(rows: list[dict]) -> list[int]:
    return [r["step"] for r in rows]


def _strictly_increasing(xs: list[int]) -> bool:
    return all(b > a for a, b in zip(xs, xs[1:], strict=False))


def test_short_run_writes_the_run_directory(tmp_path) -> None:
    cfg, agent = small_run(steps=3000, extra=["eval_every=1500", "checkpoint_every=1000",
                                              "keep_checkpoints=2"])  # fmt: skip
    summary = train(cfg, agent, tmp_path / "run", progress=False)
    run = tmp_path / "run"
    assert summary["steps"] == 3000 and summary["episodes"] >= 1
    assert summary["interrupted"] is None
    assert set(summary["final_eval"]) >= {"mean_return", "laps_mean", "off_track_rate"}
    assert read_run_config(run).train == cfg
    rows = read_metrics(run)
    assert _strictly_increasing(_steps(rows))
    keys = set().union(*rows)
    assert {"charts/episode_return", "charts/episode_length", "charts/laps",
            "charts/steps_per_s", "charts/updates_per_s", "losses/td",
            "eval/mean_return", "eval/steer_jerk"} <= keys  # fmt: skip
    assert all(k in ("step", "wall_time_s") or k.split("/")[0] in ("charts", "losses", "eval")
               for k in keys)  # fmt: skip
    assert [r["step"] for r in rows if "eval/mean_return" in r] == [1500, 3000]
    assert [p.name for p in list_checkpoints(run)] == ["step_000002000", "step_000003000"]
    assert summary["checkpoint"].endswith("step_000003000")

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = list(run.glob("events.out.tfevents.*"))
    assert events
    acc = EventAccumulator(str(run))
    acc.Reload()
    tb_steps = [e.step for e in acc.Scalars("charts/episode_return")]
    assert tb_steps == [r["step"] for r in rows if "charts/episode_return" in r]


def test_same_seed_same_curve_other_seed_other_curve(tmp_path) -> None:
    def returns(name: str, seed: int) -> list[float]:
        cfg, agent = small_run(steps=2500, extra=[f"seed={seed}"])
        train(cfg, agent, tmp_path / name, progress=False)
        return [r["charts/episode_return"] for r in read_metrics(tmp_path / name)
                if "charts/episode_return" in r]  # fmt: skip

    first = returns("a", 3)
    assert len(first) >= 3
    assert returns("b", 3)[:5] == first[:5]
    assert returns("c", 4)[:5] != first[:5]


def test_resume_continues_exactly(tmp_path) -> None:
    cfg, agent = small_run("ddac", steps=3000, extra=["checkpoint_every=1000"])
    train(cfg, agent, tmp_path / "whole", progress=False)
    train(dataclasses.replace(cfg, steps=1500), agent, tmp_path / "parts", progress=False)
    summary = train(cfg, None, tmp_path / "parts", resume=True, progress=False)
    assert summary["resumed_from"] == 1500 and summary["env_restored"] is True
    whole = without_timing(read_metrics(tmp_path / "whole"))
    parts = without_timing(read_metrics(tmp_path / "parts"))
    assert parts == whole
    assert read_run_config(tmp_path / "parts").train.steps == 3000


def test_resume_continues_exactly_on_rotating_procedural_tracks(tmp_path) -> None:
    extra = ["checkpoint_every=1000", "env.track=random", "env.new_track_every=300"]
    cfg, agent = small_run("ddac", steps=2000, extra=extra)
    train(cfg, agent, tmp_path / "whole", progress=False)
    train(dataclasses.replace(cfg, steps=1000), agent, tmp_path / "parts", progress=False)
    summary = train(cfg, None, tmp_path / "parts", resume=True, progress=False)
    assert summary["env_restored"] is True
    whole = without_timing(read_metrics(tmp_path / "whole"))
    assert without_timing(read_metrics(tmp_path / "parts")) == whole


def test_a_run_killed_before_its_first_periodic_checkpoint_resumes(tmp_path) -> None:
    import shutil

    cfg, agent = small_run(steps=500, extra=["keep_checkpoints=5"])
    train(cfg, agent, tmp_path / "whole", progress=False)
    run = tmp_path / "run"
    train(cfg, agent, run, progress=False)
    names = [p.name for p in list_checkpoints(run)]
    assert names == ["step_000000000", "step_000000500"]
    # What a kill before the first periodic checkpoint leaves: only the step-0 checkpoint.
    shutil.rmtree(run / "checkpoints" / "step_000000500")
    (run / "checkpoints" / "latest").write_text("step_000000000\n")
    summary = train(None, None, run, resume=True, progress=False)
    assert summary["resumed_from"] == 0 and summary["steps"] == 500
    assert without_timing(read_metrics(run)) == without_timing(read_metrics(tmp_path / "whole"))


def test_refuses_a_non_empty_out_and_a_changed_resume(tmp_path) -> None:
    (tmp_path / "old.txt").write_text("x")
    cfg, agent = small_run(steps=500)
    with pytest.raises(ConfigError, match="not empty"):
        train(cfg, agent, tmp_path, progress=False)
    run = tmp_path / "run"
    train(cfg, agent, run, progress=False)
    with pytest.raises(ConfigError, match="num_envs"):
        train(dataclasses.replace(cfg, num_envs=3), None, run, resume=True, progress=False)
    with open(run / ".lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        with pytest.raises(ConfigError, match="another kerb train"):
            train(None, None, run, resume=True, progress=False)


KILL_IN_CHECKPOINT = """
import os, signal, sys
from kerb.train import checkpoint, loop
from kerb.train.config import make_train_config, split_overrides
calls = []
real_save_arrays = checkpoint.save_arrays

def dying_save_arrays(path, arrays):
    calls.append(path)
    # Each checkpoint saves the buffer and the env state; the 7th call is the buffer of the
    # checkpoint at step 1500 (after those of steps 0, 500 and 1000): agent.safetensors is written.
    if len(calls) == 7:
        os.kill(os.getpid(), signal.SIGKILL)
    real_save_arrays(path, arrays)

checkpoint.save_arrays = dying_save_arrays
train, env, agent = split_overrides(sys.argv[2:])
cfg = make_train_config("dqn", "kerb/LaneKeeping-v0", {"steps": 100000, **train}, env)
loop.train(cfg, agent, sys.argv[1], progress=False)
"""


def test_kill_inside_a_checkpoint_write_keeps_the_previous_one(tmp_path) -> None:
    run = tmp_path / "run"
    pairs = small_pairs(extra=["checkpoint_every=500"])
    proc = subprocess.run(
        [sys.executable, "-c", KILL_IN_CHECKPOINT, str(run), *pairs],
        env={**os.environ, "PYTHONPATH": SRC},
        capture_output=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    leftovers = [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".tmp-")]
    assert leftovers and leftovers[0].startswith(".tmp-step_000001500")
    assert (run / "checkpoints" / "latest").read_text().strip() == "step_000001000"
    assert load_checkpoint(run).step == 1000
    summary = train(with_steps(read_run_config(run).train, 2000), None, run, resume=True,
                    progress=False)  # fmt: skip
    assert summary["resumed_from"] == 1000
    assert _strictly_increasing(_steps(read_metrics(run)))
    state = run / "checkpoints" / "step_000002000" / "train_state.json"
    assert json.loads(state.read_text())["step"] == 2000


def test_time_limit_stops_training_early(tmp_path) -> None:
    from kerb.train.config import make_train_config
    from kerb.train.loop import train

    cfg = make_train_config(
        "ddac",
        "kerb/LaneKeeping-v0",
        {"steps": 10_000_000, "seed": 0, "num_envs": 2, "eval_every": 0, "time_limit_s": 2.0},
        {"track": "oval"},
    )
    summary = train(cfg, {"learning_starts": "100"}, tmp_path / "run", progress=False)
    assert summary["steps"] < 10_000_000
    assert 2.0 <= summary["wall_time_s"] < 10.0
    assert summary["checkpoint"] is not None


def test_keep_best_saves_the_best_evaluation(tmp_path) -> None:
    from kerb.train.checkpoint import load_checkpoint
    from kerb.train.config import make_train_config
    from kerb.train.evaluate import evaluate
    from kerb.train.loop import train

    cfg = make_train_config(
        "ddac",
        "kerb/LaneKeeping-v0",
        {
            "steps": 3000,
            "seed": 0,
            "num_envs": 2,
            "eval_every": 1000,
            "keep_best": True,
            "eval_track": "oval",
            "eval_max_laps": 1,
        },  # fmt: skip
        {"track": "oval"},
    )
    run = tmp_path / "run"
    train(cfg, {"learning_starts": "200"}, run, progress=False)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval/mean_return" in r]
    assert len(evals) == 3
    best = max(evals, key=lambda r: (r["eval/laps_mean"], r["eval/mean_return"]))
    ckpt = load_checkpoint(run, "best", with_buffer=False)
    assert ckpt.step == best["step"]
    again = evaluate(run, "kerb/LaneKeeping-v0", "oval", 1, seed=0, max_laps=1, checkpoint="best")
    assert again["mean_return"] == pytest.approx(best["eval/mean_return"])


def test_a_ppo_population_is_evaluated_member_by_member_and_keeps_the_best(tmp_path) -> None:
    """Each evaluation scores every member; the logged evaluation is the best member's, which
    becomes the policy that ``kerb eval`` of the best checkpoint drives."""
    from kerb.train.config import make_train_config
    from kerb.train.evaluate import evaluate
    from kerb.train.loop import train

    cfg = make_train_config(
        "ppo",
        "kerb/LaneKeeping-v0",
        {
            "steps": 1536,
            "seed": 0,
            "num_envs": 4,
            "eval_every": 512,
            "keep_best": True,
            "eval_track": "oval",
            "eval_max_laps": 1,
            "checkpoint_every_s": 0,
        },  # fmt: skip
        {"track": "oval"},
    )
    run = tmp_path / "run"
    train(cfg, {"population": "2", "hidden": "16,16", "n_steps": "32"}, run, progress=False)
    evals = [r for r in read_metrics(run) if "eval/mean_return" in r]
    assert [r["step"] for r in evals] == [512, 1024, 1536]
    # Before any copy the two members are two learners: they drive differently.
    first = evals[0]
    assert first["eval/member0/mean_speed_kmh"] != first["eval/member1/mean_speed_kmh"]
    for r in evals:
        best = int(r["eval/best_member"])
        assert {f"eval/member{k}/off_track_rate" for k in range(2)} <= set(r)
        assert r["eval/laps_mean"] == r[f"eval/member{best}/laps_mean"]
        assert r["eval/mean_speed_kmh"] == r[f"eval/member{best}/mean_speed_kmh"]
    ckpt = load_checkpoint(run, "best", with_buffer=False)
    chosen = next(r for r in evals if r["step"] == ckpt.step)
    assert int(ckpt.agent_state["population.current"][0]) == int(chosen["eval/best_member"])
    again = evaluate(run, "kerb/LaneKeeping-v0", "oval", 1, seed=0, max_laps=1, checkpoint="best")
    assert again["mean_return"] == pytest.approx(chosen["eval/mean_return"])
