"""``--ray ADDRESS`` against a cluster started the way users start one (``ray start --head``,
token authentication on as Ray 2.60 has it): it joins with the head's token, and a dead
address or a refused client ends in one line that says what to set."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kerb.apps.experiments.jobs import ExperimentError
from kerb.apps.experiments.ray_cluster import (
    AUTH_MODE_ENV,
    TOKEN_ENV,
    choose_auth_mode,
    parse_address,
    probe,
    token_source,
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("address", ["127.0.0.1", "host:", ":6379", "host:0", "host:70000"])
def test_a_malformed_address_is_named(address: str) -> None:
    with pytest.raises(ExperimentError, match="is not an address"):
        parse_address(address)


def test_addresses_ray_resolves_itself_pass_through() -> None:
    assert parse_address("local") is None and parse_address("auto") is None
    assert parse_address("ray://head:10001") is None
    assert parse_address("10.0.0.5:6390") == ("10.0.0.5", 6390)
    assert parse_address("[::1]:6390") == ("::1", 6390)


def test_an_address_where_nothing_listens_fails_at_once() -> None:
    port = _free_port()
    t0 = time.perf_counter()
    with pytest.raises(ExperimentError, match=f"no Ray head answers at 127.0.0.1:{port}"):
        probe("127.0.0.1", port)
    assert time.perf_counter() - t0 < 2.0


def test_the_auth_mode_follows_the_token_at_hand(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))
    for name in (AUTH_MODE_ENV, TOKEN_ENV, "RAY_AUTH_TOKEN_PATH"):
        monkeypatch.delenv(name, raising=False)
    said: list[str] = []
    assert token_source() is None and choose_auth_mode(said.append) == "disabled"
    assert AUTH_MODE_ENV not in os.environ
    (tmp_path / ".ray").mkdir()
    (tmp_path / ".ray" / "auth_token").write_text("secret\n")
    assert token_source() == str(tmp_path / ".ray" / "auth_token")
    assert choose_auth_mode(said.append) == "token" and os.environ[AUTH_MODE_ENV] == "token"
    assert "token from" in said[-1]
    monkeypatch.setenv(AUTH_MODE_ENV, "disabled")  # the user's own setting wins
    assert choose_auth_mode(said.append) == "disabled"
    monkeypatch.delenv(AUTH_MODE_ENV)
    monkeypatch.setenv(TOKEN_ENV, "other")
    assert token_source() == TOKEN_ENV


def _ray_processes() -> list[str]:
    out = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "gcs_server" in line or "raylet" in line]


@pytest.fixture
def ray_head(tmp_path: Path) -> tuple[str, dict[str, str]]:
    """A two-node cluster (one CPU each) started by ``ray start --head`` on a loopback port
    and ``ray start --address`` with token authentication (a token in its own HOME's
    ``~/.ray/auth_token``); ``ray stop`` after."""
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent))
    if ray_cli is None:
        pytest.skip("the ray command is not installed")
    if _ray_processes():
        pytest.skip("another Ray cluster runs on this machine; ray stop would end it")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env["HOME"] = str(tmp_path / "home")
    # The head's token, where `ray start` and a client on this machine both find it.
    subprocess.run([ray_cli, "get-auth-token", "--generate"], env=env, capture_output=True,
                   timeout=120, check=True)  # fmt: skip
    port = _free_port()
    start = [ray_cli, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
             "--num-cpus=1", "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
    started = subprocess.run(start, env=env, capture_output=True, text=True, timeout=120)
    try:
        if started.returncode != 0:
            pytest.skip(f"ray start failed here: {started.stderr.strip().splitlines()[-1:]}")
        # A second node on the same machine, as a worker machine joins.
        worker = [ray_cli, "start", f"--address=127.0.0.1:{port}", "--node-ip-address=127.0.0.1",
                  "--num-cpus=1", "--disable-usage-stats"]  # fmt: skip
        # A joining node authenticates only when told to, as a client given an address does.
        worker_env = {**env, "RAY_AUTH_MODE": "token"}
        joined = subprocess.run(worker, env=worker_env, capture_output=True, text=True,
                                timeout=120)  # fmt: skip
        assert joined.returncode == 0, joined.stderr[-2000:]
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([ray_cli, "stop", "--force"], env=env, capture_output=True, timeout=120)
    deadline = time.monotonic() + 30
    while _ray_processes() and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _ray_processes(), "ray stop left Ray processes behind"


def _command(address: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "kerb.apps.cli", "reproduce", "paper", "--quick", "--cells",
            "apprenticeship", "--seeds", "2", "--ray", address, "--out", str(out)]  # fmt: skip


def _unit_workers() -> list[int]:
    """Pids of the Ray workers running a unit (Ray titles them after the task)."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return [int(line.split()[0]) for line in out.splitlines()[1:]
            if line.split()[1:2] == ["ray::_unit_task"]]  # fmt: skip


def test_a_quick_cell_runs_on_a_cluster_started_with_ray_start(
    ray_head: tuple[str, dict[str, str]], tmp_path: Path
) -> None:
    """The cell's 4 units run on the cluster; the workers of the running units are killed
    once one has a checkpoint, and Ray's retries resume them from it."""
    address, env = ray_head
    exp = tmp_path / "exp"
    log = (tmp_path / "reproduce.log").open("w+")
    proc = subprocess.Popen(_command(address, exp), env=env, stdout=log, stderr=log, text=True)
    killed: list[int] = []
    deadline = time.monotonic() + 900
    while proc.poll() is None and not killed and time.monotonic() < deadline:
        started = [p for p in exp.glob("units/*/seed*") if (p / "run/checkpoints/latest").exists()
                   and not (p / "result.json").exists()]  # fmt: skip
        workers = _unit_workers()
        if started and workers:
            for pid in workers:
                os.kill(pid, signal.SIGKILL)
            killed = workers
        time.sleep(0.05)
    proc.wait(timeout=900)
    log.seek(0)
    output = log.read()
    log.close()
    assert proc.returncode == 0, output[-2000:]
    assert killed, "no unit worker was seen running"
    assert "token authentication with the token from" in output
    results = [json.loads(p.read_text()) for p in exp.glob("units/*/seed*/result.json")]
    assert sorted(r["job"] for r in results) == ["bc", "bc", "dagger", "dagger"]
    assert any(r["resumed"] for r in results)
    assert all(r["train"]["steps"] == 2 * 1_200 for r in results)
    assert (exp / "report.md").is_file()
    # A client told to skip authentication is refused, in one line that says what to set.
    no_auth = {**env, AUTH_MODE_ENV: "disabled"}
    refused = subprocess.run(_command(address, tmp_path / "exp2"), capture_output=True,
                             env=no_auth, text=True, timeout=600)  # fmt: skip
    assert refused.returncode != 0
    last = refused.stderr.strip().splitlines()[-1]
    assert last.startswith("kerb: error: could not join the Ray cluster at " + address)
    assert "RAY_AUTH_MODE=token" in last and "Traceback" not in refused.stderr


def test_a_search_runs_its_rungs_on_both_nodes(
    ray_head: tuple[str, dict[str, str]], tmp_path: Path
) -> None:
    address, env = ray_head
    out = tmp_path / "tune"
    cmd = [sys.executable, "-m", "kerb.apps.cli", "tune", "--algo", "ppo", "--env",
           "kerb/LaneKeeping-v0", "--out", str(out), "--trials", "2", "--seeds", "2",
           "--budget", "4096", "--ray", address, "num_envs=64", "eval_every=2048",
           "eval_max_laps=1"]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Ray: 2 rung(s) at once" in done.stdout
    rows = json.loads((out / "trials.json").read_text())
    assert [r["state"] for r in rows] == ["COMPLETE", "COMPLETE"]
    nodes = {r["ray_node"] for row in rows for rungs in row["rungs"].values() for r in rungs}
    assert len(nodes) == 2 and None not in nodes
