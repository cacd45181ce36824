"""kerb train / eval / render / plot end to end with the real agents of the registry."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kerb.apps.cli import main
from kerb.train.logger import read_metrics

SRC = str(Path(__file__).resolve().parents[2] / "src")
FAST = ["num_envs=2", "log_every=500", "eval_max_laps=1",
        "checkpoint_every_s=0", "env.track=oval", "batch_size=32", "learning_starts=300",
        "buffer_size=5000"]  # fmt: skip
NETS = {
    "dqn": ["hidden=32,32"],
    "ddac": ["actor_hidden=32,32", "critic_hidden=32,32"],
    "drqn": ["hidden=16", "rnn_hidden=16", "seq_len=4"],
}


def run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("algo", ["dqn", "ddac", "drqn"])
def test_train_eval_render_plot(capsys: pytest.CaptureFixture, tmp_path, algo: str) -> None:
    out = tmp_path / "run"
    code, text, err = run(capsys, "train", "--algo", algo, "--env", "kerb/LaneKeeping-v0",
                          "--steps", 2000, "--seed", 1, "--out", out, "--json", *FAST,
                          "eval_every=1000", *NETS[algo])  # fmt: skip
    assert code == 0, err
    summary = json.loads(text)
    assert summary["steps"] == 2000 and summary["algo"] == algo
    assert (out / "config.yaml").is_file() and (out / "checkpoints" / "latest").is_file()

    code, text, err = run(capsys, "eval", out, "--track", "oval", "--episodes", 2, "--json",
                          "--checkpoint", "latest")  # fmt: skip
    assert code == 0, err
    result = json.loads(text)
    for key in ("mean_return", "laps_mean", "off_track_rate", "mean_abs_track_pos",
                "mean_speed_kmh", "steer_jerk", "lateral_accel_mean"):  # fmt: skip
        assert isinstance(result[key], float), key
    assert result["checkpoint_step"] == 2000 and len(result["per_episode"]) == 2
    assert json.loads(Path(result["out"]).read_text())["mean_return"] == result["mean_return"]

    # By default the run is judged by the checkpoint its validation evaluations picked, on the
    # run's evaluation track (the tuned default validates on the `training` layout).
    best = (out / "checkpoints" / "best").read_text().strip()
    code, text, _ = run(capsys, "eval", out, "--json")
    assert code == 0
    judged = json.loads(text)
    assert judged["track"] == "training"
    assert best.endswith(f"step_{judged['checkpoint_step']:09d}")

    gif = tmp_path / "episode.gif"
    code, text, err = run(capsys, "render", out, "--out", gif, "--track", "oval")
    assert code == 0, err
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")

    png = tmp_path / "curves.png"
    code, text, err = run(capsys, "plot", out, "--out", png, "--json")
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(text)["runs"][0]["points"] > 0


def test_train_errors_are_clear(capsys: pytest.CaptureFixture, tmp_path) -> None:
    (tmp_path / "x").write_text("keep me")
    code, _, err = run(capsys, "train", "--algo", "dqn", "--env", "kerb/LaneKeeping-v0",
                       "--steps", 100, "--out", tmp_path)  # fmt: skip
    assert code == 2 and "not empty" in err
    code, _, err = run(capsys, "train", "--algo", "nope", "--env", "kerb/LaneKeeping-v0",
                       "--steps", 100, "--out", tmp_path / "new")  # fmt: skip
    assert code == 2 and "unknown algorithm 'nope'" in err
    code, _, err = run(capsys, "train", "--algo", "dqn", "--env", "kerb/LaneKeeping-v0",
                       "--steps", 100, "--out", tmp_path / "new2", "lr=fast")  # fmt: skip
    assert code == 2 and "lr" in err
    code, _, err = run(capsys, "train", "--resume", tmp_path, "lr=1")
    assert code == 2 and "--resume takes only --steps" in err
    code, _, err = run(capsys, "eval", tmp_path)
    assert code == 2 and "config.yaml" in err


def test_sigint_saves_a_checkpoint_and_resume_finishes(capsys, tmp_path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "kerb.apps.cli", "train", "--algo", "dqn", "--env",
           "kerb/LaneKeeping-v0", "--steps", "1000000", "--out", str(out), "--json",
           *FAST, "eval_every=0", *NETS["dqn"]]  # fmt: skip
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": SRC},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 60
    while not (out / "metrics.jsonl").is_file():  # created just before the first step
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read().decode()
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr.decode()
    summary = json.loads(stdout)
    assert summary["interrupted"] == "SIGINT"
    stopped = summary["steps"]
    assert summary["checkpoint"].endswith(f"step_{stopped:09d}")
    code, text, err = run(capsys, "train", "--resume", out, "--steps", stopped + 600, "--json")
    assert code == 0, err
    assert json.loads(text)["resumed_from"] == stopped
    steps = [r["step"] for r in read_metrics(out)]
    assert steps == sorted(set(steps)) and steps[-1] == stopped + 600


def test_recurrent_ddac_train_eval_resume(capsys: pytest.CaptureFixture, tmp_path) -> None:
    out = tmp_path / "run"
    code, text, err = run(capsys, "train", "--algo", "ddac", "--env", "kerb/LaneKeepingFlicker-v0",
                          "--steps", 1500, "--seed", 1, "--out", out, "--json", *FAST,
                          "eval_every=0", "net=lstm", "rnn_hidden=16", "seq_len=4", "burn_in=2",
                          "seq_mode=stored", "actor_hidden=16", "critic_hidden=16")  # fmt: skip
    assert code == 0, err
    summary = json.loads(text)
    assert summary["steps"] == 1500 and summary["algo"] == "ddac"
    code, text, err = run(capsys, "eval", out, "--track", "oval", "--episodes", 1, "--json")
    assert code == 0, err
    result = json.loads(text)
    assert result["checkpoint_step"] == 1500 and isinstance(result["mean_return"], float)
    code, text, err = run(capsys, "train", "--resume", out, "--steps", 2000, "--json")
    assert code == 0, err
    assert json.loads(text)["resumed_from"] == 1500
    steps = [r["step"] for r in read_metrics(out)]
    assert steps == sorted(set(steps)) and steps[-1] == 2000


@pytest.mark.parametrize("algo", ["dagger", "bc"])
def test_apprenticeship_trains_with_the_pcontroller(capsys, tmp_path, algo: str) -> None:
    out = tmp_path / algo
    code, text, err = run(capsys, "train", "--algo", algo, "--expert", "pcontroller", "--env",
                          "kerb/LaneKeeping-v0", "--steps", 1600, "--out", out, "--json",
                          "num_envs=2", "eval_every=0", "checkpoint_every_s=0", "env.track=oval",
                          "rounds=2", "round_steps=800", "regression.hidden=16",
                          "regression.epochs=5")  # fmt: skip
    assert code == 0, err
    assert json.loads(text)["steps"] == 1600
    metrics = [m for m in read_metrics(out) if "charts/expert_share" in m]
    shares = [m["charts/expert_share"] for m in metrics]
    assert shares[0] == 1.0 and (shares[-1] == 1.0 if algo == "bc" else shares[-1] < 0.2)
    code, text, err = run(capsys, "eval", out, "--track", "oval", "--max-laps", 1, "--json")
    assert code == 0, err
    assert json.loads(text)["checkpoint_step"] == 1600
    code, _, err = run(capsys, "train", "--resume", out, "--expert", "pcontroller")
    assert code == 2 and "--expert" in err


def test_a_trained_run_teaches_a_pixel_student(capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    tiny = ["num_envs=2", "eval_every=0", "checkpoint_every_s=0", "env.track=oval",
            "env.pedal=true", "rounds=2", "round_steps=64", "regression.hidden=16",
            "regression.epochs=1"]  # fmt: skip
    code, _, err = run(capsys, "train", "--algo", "bc", "--env", "kerb/LaneKeeping-v0",
                       "--steps", 128, "--out", "teacher", *tiny)  # fmt: skip
    assert code == 0, err
    code, text, err = run(capsys, "train", "--algo", "dagger", "--teacher", "teacher",
                          "--env", "kerb/LaneKeepingPixels-v0", "--steps", 128, "--out",
                          "student", "--json", *tiny, "net=cnn", "env.image_size=36")  # fmt: skip
    assert code == 0, err
    assert json.loads(text)["steps"] == 128
    config = (tmp_path / "student" / "config.yaml").read_text()
    assert f"teacher: {tmp_path / 'teacher'}" in config
    code, _, err = run(capsys, "train", "--resume", "student", "--teacher", "teacher")
    assert code == 2 and "--teacher" in err
    code, _, err = run(capsys, "train", "--algo", "ppo", "--teacher", "teacher", "--env",
                       "kerb/LaneKeeping-v0", "--out", "ppo")  # fmt: skip
    assert code == 2 and "teacher" in err
