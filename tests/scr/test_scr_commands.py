"""``kerb serve`` as added by ``add_serve_parser``: options, a served race, the JSON summary."""

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading

from scr_reference_client import ReferenceClient

from kerb.apps.cli.serve import add_serve_parser


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kerb")
    add_serve_parser(p.add_subparsers(dest="command", required=True))
    return p


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_defaults() -> None:
    args = parser().parse_args(["serve"])
    assert (args.host, args.port, args.cars, args.track) == ("127.0.0.1", 3001, 1, None)
    assert (args.laps, args.max_steps, args.timeout_ms, args.json) == (None, None, None, False)
    args = parser().parse_args(["serve", "--cars", "3", "--timeout-ms", "10", "--laps", "2"])
    assert (args.cars, args.timeout_ms, args.laps) == (3, 10.0, 2)


def test_serve_runs_one_race_and_prints_json(capsys) -> None:  # noqa: ANN001
    port = free_udp_port()
    argv = ["serve", "--port", str(port), "--track", "oval", "--max-steps", "30", "--once"]
    args = parser().parse_args([*argv, "--json"])
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(args.func(args)), daemon=True)
    thread.start()
    client = ReferenceClient("127.0.0.1", port, timeout_s=5.0)
    try:
        res = client.drive(1000)
    finally:
        client.close()
    thread.join(10.0)
    assert not thread.is_alive()
    assert result == [0]
    # 49 countdown messages (the last reply drives step 1), then steps 1..29 of 30.
    assert res.ended_by == "shutdown" and res.steps == 30 + 48
    out = capsys.readouterr()
    summary = json.loads(out.out)
    assert summary["total_steps"] == 30 and summary["races"] == 1
    assert summary["ports"] == [port] and summary["timeouts"] == 0
    assert "kerb serve: track oval" in out.err


def test_serve_reports_bad_options(capsys) -> None:  # noqa: ANN001
    args = parser().parse_args(["serve", "--cars", "12"])
    assert args.func(args) == 2
    assert "cars must be in 1..10" in capsys.readouterr().err


SERVE = (
    "import argparse, sys\n"
    "from kerb.apps.cli.serve import add_serve_parser\n"
    "p = argparse.ArgumentParser(prog='kerb')\n"
    "add_serve_parser(p.add_subparsers(dest='command', required=True))\n"
    "args = p.parse_args(sys.argv[1:])\n"
    "sys.exit(args.func(args))\n"
)


def test_serve_stops_cleanly_on_sigterm() -> None:
    port = free_udp_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", SERVE, "serve", "--port", str(port), "--track", "oval", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    client = ReferenceClient("127.0.0.1", port, timeout_s=20.0)
    try:
        res = client.drive(48 + 5)  # 49 countdown replies, the last drives step 1
        assert res.steps == 53
        s, _ = client.sensors()  # the 5th step is done
        assert s is not None and s["curLapTime"][0] == 0.1
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err.decode()
        assert json.loads(out)["total_steps"] == 5
        shutdown = False
        for _ in range(3):
            data = client.recv(1.0)
            shutdown = shutdown or data == b"***shutdown***"
        assert shutdown
    finally:
        client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
