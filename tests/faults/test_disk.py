"""A full disk, a read-only run directory and a run directory deleted mid-run: one line naming
the path, nothing written before lost, and ``--resume`` going on once the cause is gone."""

from __future__ import annotations

import errno
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from fault_helpers import kerb_cmd, kerb_env, private_mounts_allowed

from kerb.train import checkpoint
from kerb.train.checkpoint import list_checkpoints, load_checkpoint
from kerb.train.config import make_train_config, split_overrides
from kerb.train.logger import read_metrics
from kerb.train.loop import train
from kerb.train.write_errors import RunDirWriteError

PAIRS = ["hidden=32,32", "batch_size=32", "learning_starts=300", "buffer_size=20000",
         "epsilon_decay_steps=2000", "num_envs=2", "log_every=500", "eval_every=0",
         "checkpoint_every_s=0", "env.track=oval", "checkpoint_every=1000",
         "keep_checkpoints=2"]  # fmt: skip
STEPS = 6000
TIMING = {"wall_time_s", "charts/steps_per_s", "charts/updates_per_s"}


def _config(steps: int = STEPS):
    tr, env, agent = split_overrides(PAIRS)
    return make_train_config("dqn", "kerb/LaneKeeping-v0", {"steps": steps, **tr}, env), agent


def _rows(run: Path, up_to: int | None = None) -> list[dict]:
    return [
        {k: v for k, v in r.items() if k not in TIMING}
        for r in read_metrics(run)
        if up_to is None or r["step"] <= up_to
    ]


def _one_error_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if line.startswith("kerb: error:")]
    assert len(errors) == 1, stderr
    return errors[0]


FULL_DISK = """
set -u
mount -t tmpfs -o size=3m tmpfs "$DISK"
"$@" --out "$DISK/run" 2>"$OUT/fail.err"; echo $? >"$OUT/fail.rc"
cp -a "$DISK/run" "$OUT/after_fail"
mount -o remount,size=64m "$DISK"
$KERB train --resume "$DISK/run" --no-progress >/dev/null 2>"$OUT/resume.err"
echo $? >"$OUT/resume.rc"
cp -a "$DISK/run" "$OUT/resumed"
"""


def test_a_full_disk_is_one_line_keeps_the_last_checkpoint_and_resume_goes_on(
    tmp_path: Path,
) -> None:
    why = private_mounts_allowed()
    if why:
        pytest.skip(why)
    disk = tmp_path / "disk"
    disk.mkdir()
    kerb = kerb_cmd()
    script = tmp_path / "full_disk.sh"
    script.write_text(FULL_DISK)
    cmd = [*kerb, "train", "--algo", "dqn", "--env", "kerb/LaneKeeping-v0", "--steps",
           str(STEPS), "--no-progress", *PAIRS]  # fmt: skip
    env = {**kerb_env(), "DISK": str(disk), "OUT": str(tmp_path), "KERB": " ".join(kerb)}
    subprocess.run(
        ["unshare", "-m", "--propagation", "private", "bash", str(script), *cmd],
        env=env, check=True, timeout=300,
    )  # fmt: skip
    assert (tmp_path / "fail.rc").read_text().strip() == "2"
    line = _one_error_line((tmp_path / "fail.err").read_text())
    assert "No space left on device" in line and f"{disk}/run/checkpoints/step_" in line
    assert f"kerb train --resume {disk}/run" in line
    failed = tmp_path / "after_fail"
    kept = load_checkpoint(failed)  # sizes and hashes checked
    assert f"the last good checkpoint {kept.path.name} is intact" in line
    assert not [p for p in (failed / "checkpoints").iterdir() if p.name.startswith(".tmp-")]
    resume_err = (tmp_path / "resume.err").read_text()
    assert (tmp_path / "resume.rc").read_text().strip() == "0", resume_err

    # Nothing written before the failure is lost: the resumed run keeps every row up to the
    # kept checkpoint and goes on from there (that a resume continues exactly is
    # tests/faults/test_kill.py's).
    resumed = tmp_path / "resumed"
    assert load_checkpoint(resumed).step == STEPS
    before = _rows(failed, kept.step)
    assert before and _rows(resumed, kept.step) == before
    steps = [r["step"] for r in _rows(resumed)]
    assert steps == sorted(set(steps)) and steps[-1] == STEPS


@pytest.mark.parametrize(
    ("code", "cause", "fix"),
    [(errno.ENOSPC, "No space left on device", "free some space"),
     (errno.EROFS, "Read-only file system", "make it writable")],
)  # fmt: skip
def test_a_failed_checkpoint_write_names_the_path_and_resume_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, code: int, cause: str, fix: str
) -> None:
    real = checkpoint.save_arrays
    calls: list[Path] = []

    def failing(path: Path, arrays: dict) -> None:
        calls.append(path)
        if len(calls) == 5:  # the buffer of the third checkpoint (steps 0, 1000, 2000)
            raise OSError(code, "injected")
        real(path, arrays)

    monkeypatch.setattr(checkpoint, "save_arrays", failing)
    cfg, agent = _config(steps=3000)
    run = tmp_path / "run"
    with pytest.raises(RunDirWriteError) as caught:
        train(cfg, agent, run, progress=False)
    message = str(caught.value)
    assert message.startswith(f"cannot write {run}/checkpoints/step_000002000: {cause}; ")
    assert "the last good checkpoint step_000001000 is intact and `latest` names it" in message
    assert f"{fix}, then continue with `kerb train --resume {run}`" in message
    assert "\n" not in message
    assert [p.name for p in list_checkpoints(run)] == ["step_000000000", "step_000001000"]
    assert load_checkpoint(run).step == 1000
    monkeypatch.setattr(checkpoint, "save_arrays", real)
    summary = train(None, None, run, resume=True, progress=False)
    assert summary["resumed_from"] == 1000 and summary["steps"] == 3000


READ_ONLY = """
set -u
mount --bind "$RUN" "$RUN"
mount -o remount,bind,ro "$RUN"
"$@" 2>"$OUT/ro.err"; echo $? >"$OUT/ro.rc"
"""


def test_a_read_only_run_directory_is_one_line(tmp_path: Path) -> None:
    why = private_mounts_allowed()
    if why:
        pytest.skip(why)
    cfg, agent = _config(steps=1000)
    run = tmp_path / "run"
    train(cfg, agent, run, progress=False)
    before = {p.name: p.stat().st_mtime_ns for p in run.rglob("*")}
    script = tmp_path / "ro.sh"
    script.write_text(READ_ONLY)
    env = {**kerb_env(), "RUN": str(run), "OUT": str(tmp_path)}
    cmd = [*kerb_cmd(), "train", "--resume", str(run), "--steps", "2000", "--no-progress"]
    subprocess.run(["unshare", "-m", "--propagation", "private", "bash", str(script), *cmd],
                   env=env, check=True, timeout=120)  # fmt: skip
    assert (tmp_path / "ro.rc").read_text().strip() == "2"
    line = _one_error_line((tmp_path / "ro.err").read_text())
    assert f"cannot write {run}/" in line and "Read-only file system" in line
    assert "step_000001000 is intact" in line and "make it writable" in line
    assert {p.name: p.stat().st_mtime_ns for p in run.rglob("*")} == before


def test_a_run_directory_deleted_mid_run_is_one_line_and_not_made_again(tmp_path: Path) -> None:
    run = tmp_path / "run"
    pairs = [p for p in PAIRS if not p.startswith("checkpoint_every=")] + ["checkpoint_every=500"]
    cmd = kerb_cmd("train", "--algo", "dqn", "--env", "kerb/LaneKeeping-v0", "--steps",
                   "1000000", "--out", str(run), "--no-progress", *pairs)  # fmt: skip
    proc = subprocess.Popen(cmd, env=kerb_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and len(list_checkpoints(run)) < 2:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.02)
        while run.exists():
            shutil.rmtree(run, ignore_errors=True)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, stderr
    line = _one_error_line(stderr)
    assert f"the run directory {run} was deleted while training" in line
    time.sleep(0.2)
    assert not run.exists()
