"""kerb tune end to end on tiny budgets: the default as the first trial, every trial judged on
the validation track, the records, a resumed search and a search killed mid-trial."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from kerb.apps import defaults
from kerb.apps.tune.study import TuneError, tune

ENV = "kerb/LaneKeeping-v0"
FIXED = {"num_envs": "64", "eval_every": "2048", "eval_max_laps": "1"}
SRC = str(Path(__file__).resolve().parents[3] / "src")


def _rows(out: Path) -> list[dict]:
    return json.loads((out / "trials.json").read_text())


def test_a_search_its_records_and_its_resume(tmp_path):
    out = tmp_path / "tune"
    record = tune("ppo", ENV, out, trials=2, budget=4096, fixed=FIXED, log=lambda _: None)
    rows = _rows(out)
    assert [r["state"] for r in rows] == ["COMPLETE", "COMPLETE"]
    assert rows[0]["baseline"] and not rows[1]["baseline"]
    tuned = defaults.tuned("ppo", ENV)
    assert json.loads(rows[0]["overrides"]["hidden"]) == tuned.agent["hidden"]  # the default
    assert rows[0]["overrides"] != rows[1]["overrides"]
    for row in rows:
        assert list(row["scores_by_step"]) == ["2048", "4096"]
        for rungs in row["rungs"].values():
            assert [r["eval_track"] for r in rungs] == ["training", "training"]
            assert [r["steps"] for r in rungs] == [2048, 4096]
        assert (out / row["dir"] / "seed100" / "run" / "config.yaml").exists()
    assert record["best"]["number"] in (0, 1)
    best = yaml.safe_load((out / "best.yaml").read_text())["ppo"]
    assert best["steps"] == 4096 and best["train"]["num_envs"] == 64
    assert best["agent"]["hidden"] == json.loads(record["best"]["overrides"]["hidden"])
    search = json.loads((out / "search.json").read_text())
    assert search["budget"] == 4096 and len(search["trials"]) == 2
    assert "commit" in search["provenance"]

    first = (out / rows[0]["dir"] / "seed100" / "rung4096.json").stat().st_mtime_ns
    tune("ppo", ENV, out, trials=3, budget=4096, fixed=FIXED, log=lambda _: None)
    rows = _rows(out)
    assert len(rows) == 3 and rows[2]["state"] == "COMPLETE"
    assert (out / rows[0]["dir"] / "seed100" / "rung4096.json").stat().st_mtime_ns == first
    sessions = json.loads((out / "search.json").read_text())["sessions"]
    assert [s["rungs"] for s in sessions] == [4, 2]  # 2 trials x 2 rungs, then one more trial
    tune("ppo", ENV, out, trials=3, budget=4096, fixed=FIXED, log=lambda _: None)
    again = json.loads((out / "search.json").read_text())
    assert again["sessions"] == sessions  # a resume that trains nothing records no session
    assert again["wall_time_s"] == round(sum(s["wall_time_s"] for s in sessions), 1)

    with pytest.raises(TuneError, match="another search .*budget"):
        tune("ppo", ENV, out, trials=3, budget=8192, fixed=FIXED, log=lambda _: None)


def test_a_killed_search_resumes_its_running_trial(tmp_path):
    out = tmp_path / "tune"
    cmd = [sys.executable, "-m", "kerb.apps.cli", "tune", "--algo", "ppo", "--env", ENV,
           "--out", str(out), "--trials", "2", "--budget", "4096",
           *(f"{k}={v}" for k, v in FIXED.items())]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": SRC}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # fmt: skip
    marker = out / "trials" / "trial0001" / "seed100" / "rung2048.json"
    deadline = time.monotonic() + 120
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert marker.exists(), "trial 1 never finished its first rung"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    mtime = marker.stat().st_mtime_ns
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    assert "trial 1 was running when the search stopped" in done.stdout
    rows = _rows(out)
    by_dir = {}
    for row in rows:
        by_dir.setdefault(row["dir"], []).append(row["state"])
    assert by_dir["trials/trial0001"] == ["KILLED", "COMPLETE"]
    assert marker.stat().st_mtime_ns == mtime  # the finished rung was kept, not trained again
    assert (marker.parent / "rung4096.json").exists()
    assert sum(s == "COMPLETE" for s in sum(by_dir.values(), [])) == 2
