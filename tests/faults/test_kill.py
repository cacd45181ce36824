"""SIGKILL at a random moment: no process of kerb's outlives it, and starting the same command
again gives what an uninterrupted run gives."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from fault_helpers import alive, descendants, kerb_cmd, kerb_env, survivors

from kerb.apps.experiments.jobs import RESULT_FILE, read_result, run_unit
from kerb.apps.experiments.paper_cells import paper_jobs
from kerb.apps.experiments.runner import unit_dir
from kerb.train.checkpoint import list_checkpoints, load_checkpoint
from kerb.train.config import read_run_config, with_steps
from kerb.train.logger import read_metrics
from kerb.train.loop import train

SEED = 18
"""Seeds the moment of each kill."""
SURVIVAL_S = 5.0


def _kill_tree(proc: subprocess.Popen) -> set[int]:
    """SIGKILL ``proc`` alone; the processes that were below it."""
    below = descendants(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    return below


def test_killed_reproduce_leaves_no_worker_and_resumes_to_the_same_scores(
    tmp_path: Path,
) -> None:
    out = tmp_path / "reproduce"
    cmd = kerb_cmd("reproduce", "paper", "--quick", "--cells", "lane_keeping", "--seeds", "2",
                   "--workers", "2", "--out", str(out))  # fmt: skip
    proc = subprocess.Popen(cmd, env=kerb_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)  # fmt: skip
    jobs = paper_jobs("quick", ("test", "g-track-1"))
    units = [(job, seed) for seed in (0, 1) for job in ("dqn", "ddac")]
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read().decode()
            started = [u for u in units if list_checkpoints(unit_dir(out, *u) / "run")]
            if started:
                break
            time.sleep(0.05)
        else:
            raise AssertionError("no unit started within 120 s")
        time.sleep(random.Random(SEED).uniform(0.0, 2.0))
        workers = descendants(proc.pid)
        assert len(workers) >= 2, "the workers were not running at the kill"
        below = _kill_tree(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not survivors(below | workers, SURVIVAL_S), "workers outlived their parent"
    interrupted = [u for u in units if read_result(unit_dir(out, *u)) is None]
    assert interrupted, "every unit had finished before the kill"

    checkpointed = {u for u in interrupted if list_checkpoints(unit_dir(out, *u) / "run")}
    # Started again (one worker: the units run in this command's own process).
    again = subprocess.run([*cmd[:-3], "1", *cmd[-2:]], env=kerb_env(), capture_output=True,
                           text=True, timeout=300)  # fmt: skip
    assert again.returncode == 0, again.stderr
    for job, seed in interrupted:
        reference = tmp_path / "reference" / f"{job}{seed}"
        expected = run_unit(jobs[job], seed, reference)
        got = json.loads((unit_dir(out, job, seed) / RESULT_FILE).read_text())
        assert got["eval"] == expected["eval"], (job, seed)
        assert got["train"]["steps"] == expected["train"]["steps"]
        assert got["resumed"] is ((job, seed) in checkpointed)


def test_killed_train_leaves_nothing_running_and_resumes_to_the_same_tensors(
    tmp_path: Path,
) -> None:
    # A large replay memory makes checkpoints slow, so the kill often lands inside one.
    pairs = ["hidden=32,32", "batch_size=32", "learning_starts=300", "buffer_size=60000",
             "epsilon_decay_steps=2000", "num_envs=2", "log_every=500", "eval_every=0",
             "checkpoint_every_s=0", "env.track=oval", "checkpoint_every=500",
             "keep_checkpoints=2"]  # fmt: skip
    run = tmp_path / "killed"
    cmd = kerb_cmd("train", "--algo", "dqn", "--env", "kerb/LaneKeeping-v0", "--steps",
                   "1000000", "--out", str(run), "--no-progress", *pairs)  # fmt: skip
    proc = subprocess.Popen(cmd, env=kerb_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and len(list_checkpoints(run)) < 2:
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.02)
        time.sleep(random.Random(SEED + 1).uniform(0.0, 1.0))
        below = _kill_tree(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not survivors(below, SURVIVAL_S)
    ckpt = load_checkpoint(run)
    target = ckpt.step + 1000
    cfg = with_steps(read_run_config(run).train, target)
    train(cfg, None, run, resume=True, progress=False)
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".tmp-")]
    reference = tmp_path / "reference"
    train(cfg, read_run_config(run).agent, reference, progress=False)
    resumed, uninterrupted = load_checkpoint(run), load_checkpoint(reference)
    assert resumed.step == uninterrupted.step == target
    assert resumed.agent_state.keys() == uninterrupted.agent_state.keys()
    for key, value in uninterrupted.agent_state.items():
        assert torch.equal(resumed.agent_state[key], value), key
    timing = {"wall_time_s", "charts/steps_per_s", "charts/updates_per_s"}

    def rows(path: Path) -> list[dict]:
        return [{k: v for k, v in r.items() if k not in timing} for r in read_metrics(path)]

    assert rows(run) == rows(reference)


GUARDED = """
import subprocess, sys, time
from kerb.procs import descendants_guarded
with descendants_guarded(poll_s=0.1):
    # A child that does not die with its parent (a new session, no death signal): Ray's
    # agents are such children.
    child = subprocess.Popen(["sleep", "120"], start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(child.pid, flush=True)
    time.sleep(120)
"""


def test_the_guard_ends_children_that_outlive_their_parent() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", GUARDED], env=kerb_env(), stdout=subprocess.PIPE, text=True
    )
    try:
        child = int(proc.stdout.readline())
        time.sleep(0.5)  # the guard has seen the child
        below = _kill_tree(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert child in below
    assert not survivors(below, SURVIVAL_S)


def test_the_guard_kills_nothing_on_a_normal_exit() -> None:
    code = GUARDED.replace("time.sleep(120)", "time.sleep(0.5)")
    proc = subprocess.run([sys.executable, "-c", code], env=kerb_env(), capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    child = int(proc.stdout.split()[0])
    try:
        time.sleep(0.5)
        assert alive({child}) == {child}
    finally:
        os.kill(child, signal.SIGKILL)


def test_torcs_work_folders_of_dead_kerb_processes_are_removed() -> None:
    import tempfile

    from kerb.torcs import bridge

    dead = subprocess.Popen(["true"])
    dead.wait()
    tmp = Path(tempfile.gettempdir())
    stale = Path(tempfile.mkdtemp(prefix=f"kerb-torcs-{dead.pid}-", dir=tmp))
    (stale / "home").mkdir()
    live = Path(tempfile.mkdtemp(prefix=f"kerb-torcs-{os.getpid()}-", dir=tmp))
    try:
        bridge._remove_stale_workdirs()
        assert not stale.exists() and live.is_dir()
    finally:
        for path in (stale, live):
            if path.exists():
                for sub in sorted(path.rglob("*"), reverse=True):
                    sub.rmdir()
                path.rmdir()
