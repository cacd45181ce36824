"""Real TORCS (Debian's 1.3.7) driven through the kerb_scr bridge by an SCR client.

Skipped, with the reason, where TORCS or the built bridge is not installed (``.ci/run`` installs
both). Each test starts TORCS headless in its own process group and kills it on the way out.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from torcs_scr_client import (
    IDENTIFIED,
    RESTART,
    SHUTDOWN,
    ProtocolError,
    SCRClient,
    action_message,
    drive,
    parse,
    to_row,
)

from kerb.sim.scr_fields import GYM_TORCS_TRACK_ANGLES_DEG, N_SENSORS
from kerb.torcs import bridge

pytestmark = pytest.mark.usefixtures("torcs_install", "no_leftover_torcs")

WIDTH_M = 15.0
"""g-track-1's road width [m]."""
IDLE_EXIT_S = 30.0
"""TORCS quits by itself this long after the last client datagram (against orphans)."""


def _race(port: int, **kw) -> bridge.HeadlessRace:  # noqa: ANN003
    kw.setdefault("idle_exit_s", IDLE_EXIT_S)
    return bridge.HeadlessRace("g-track-1", port=port, **kw)


def _lap_stats(res) -> dict[str, float]:  # noqa: ANN001
    return {
        "lap_time_s": res.lap_time_s,
        "mean_speed_kmh": res.mean_speed_kmh,
        "mean_abs_track_pos": res.mean_abs_track_pos,
        "off_track_steps": res.off_track_steps,
    }


def test_expert_drives_two_laps_of_g_track_1(port_base: int) -> None:
    """The P-controller completes laps of g-track-1 in real TORCS; the race then ends with
    ***shutdown*** and TORCS quits by itself."""
    laps = []

    with _race(port_base, laps=2) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        t0 = time.perf_counter()
        steps = 0
        lap_rows: list[tuple[float, float]] = []
        prev_cur = -10.0
        ended = ""
        for _ in range(30000):
            msg = client.recv()
            if msg.startswith(SHUTDOWN):
                ended = msg
                break
            s = parse(msg)
            steps += 1
            cur = s["curLapTime"][0]
            if cur < prev_cur - 1.0:  # a new lap started
                laps.append(
                    {
                        "lap_time_s": s["lastLapTime"][0],
                        "mean_speed_kmh": sum(v for v, _ in lap_rows) / len(lap_rows),
                        "mean_abs_track_pos": sum(p for _, p in lap_rows) / len(lap_rows),
                        "off_track_steps": sum(1 for _, p in lap_rows if p > 1),
                    }
                )
                lap_rows = []
            prev_cur = cur
            if cur >= 0:
                lap_rows.append((s["speedX"][0], abs(s["trackPos"][0])))
            client.send(_expert_reply(s, client, steps))
        wall = time.perf_counter() - t0
        assert ended == SHUTDOWN
        assert race.wait(10.0) is not None, "TORCS did not quit after the race"
        assert "race 1 ended, quitting TORCS" in race.log_text()

    summary = {
        "steps": steps,
        "steps_per_s": round(steps / wall),
        "lap1_standing": laps[0],
        "lap2_flying": laps[1],
    }
    print("\nreal TORCS, g-track-1, P-controller:", json.dumps(summary))
    assert len(laps) == 2
    for lap in laps:
        assert 60.0 < lap["lap_time_s"] < 150.0
        assert lap["off_track_steps"] == 0
        assert lap["mean_abs_track_pos"] < 0.3
        assert 50.0 < lap["mean_speed_kmh"] < 95.0
    # The standing lap runs 100 m more (from the grid) and starts at rest.
    assert laps[1]["lap_time_s"] < laps[0]["lap_time_s"]
    assert summary["steps_per_s"] > 300


_controllers: dict[int, object] = {}


def _expert_reply(s: dict[str, list[float]], client: SCRClient, step: int) -> bytes:
    from torcs_scr_client import Gearbox

    from kerb.agents.experts import PController

    key = id(client)
    if key not in _controllers:
        _controllers[key] = (PController(track_angles_deg=client.angles), Gearbox())
    pc, box = _controllers[key]
    steer, accel, brake = pc.act(to_row(s))
    gear = box.gear(step, s["gear"][0], s["rpm"][0])
    return action_message(accel, brake, gear, steer)


def test_sensors_on_the_grid(port_base: int) -> None:
    """The first message: every SCR sensor, with values that fit a car at rest on the grid."""
    with _race(port_base) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        s = parse(client.recv())
        row = to_row(s)  # every sensor present with its size
        assert row.shape == (N_SENSORS,)
        assert list(s) == [
            "angle", "curLapTime", "damage", "distFromStart", "distRaced", "fuel", "gear",
            "lastLapTime", "opponents", "racePos", "rpm", "speedX", "speedY", "speedZ", "track",
            "trackPos", "wheelSpinVel", "z", "focus",
        ]  # fmt: skip
        assert abs(s["angle"][0]) < 0.05
        assert -1.0 < s["curLapTime"][0] < 0.0  # the robots are called from 1 s before the start
        assert s["damage"] == [0.0]
        assert s["distRaced"] == [0.0]
        assert 1900 < s["distFromStart"][0] < 2057.6  # the grid is 100 m before the line
        assert 50 < s["fuel"][0] <= 60
        assert s["gear"] == [0.0]
        assert s["lastLapTime"] == [0.0]
        assert s["opponents"] == [200.0] * 36
        assert s["racePos"] == [1.0]
        assert 500 < s["rpm"][0] < 3000
        assert all(abs(v) < 1.0 for v in s["speedX"] + s["speedY"] + s["speedZ"])
        assert abs(s["trackPos"][0]) < 0.1
        left, right = s["track"][0], s["track"][18]  # -90 and +90 degrees
        assert left + right == pytest.approx(WIDTH_M, abs=0.05)
        half = WIDTH_M / 2
        assert right == pytest.approx(half * (1 + s["trackPos"][0]), abs=0.05)
        assert left == pytest.approx(half * (1 - s["trackPos"][0]), abs=0.05)
        assert all(0 < v <= 200 for v in s["track"])
        assert 0.2 < s["z"][0] < 0.6
        assert len(s["wheelSpinVel"]) == 4
        assert all(v > 0 for v in s["focus"])  # focus 0 asked by default: read at once
        client.send(action_message(brake=1.0, gear=0, meta=1))
        assert client.recv().startswith(RESTART)


def test_rangefinders_on_the_straight_with_custom_angles(port_base: int) -> None:
    """gym_torcs's angles: on the long first straight the ray straight ahead sees 200 m (the
    range) and the +-45 degree rays see the edges, as the geometry says."""
    with _race(port_base) as race, SCRClient(race.ports[0], angles=GYM_TORCS_TRACK_ANGLES_DEG) as c:
        c.identify()
        seen: list[dict[str, list[float]]] = []

        def stop(step: int, s: dict[str, list[float]]) -> bool:
            if s["curLapTime"][0] > 0 and 40.0 < s["distFromStart"][0] < 80.0:
                seen.append(s)
            return len(seen) >= 1

        res = drive(c, max_steps=5000, stop=stop)
        assert res.ended_by.startswith(RESTART)
    s = seen[0]
    track, angle, pos = s["track"], s["angle"][0], s["trackPos"][0]
    assert track[9] == 200.0  # 0 degrees
    half = WIDTH_M / 2
    # A ray at client angle a (+ to the right) meets the right edge at (half (1 + pos)) /
    # sin(a + angle) when the car's heading is `angle` off the track's (angle > 0: car points
    # right of the track direction, so the right edge is nearer).
    for j, a_deg in ((18, 45.0), (0, -45.0)):
        a = math.radians(a_deg)
        if a > 0:
            expected = half * (1 + pos) / math.sin(a + angle)
        else:
            expected = half * (1 - pos) / math.sin(-a - angle)
        assert track[j] == pytest.approx(expected, rel=0.01)


def test_focus_has_a_one_second_cool_down(port_base: int) -> None:
    with _race(port_base) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        readings, times = [], []
        for step in range(200):
            s = parse(client.recv())
            readings.append(s["focus"][0] != -1.0)
            times.append(s["curLapTime"][0])
            focus = 0.0 if step < 150 else 360.0  # out of range: no reading
            client.send(action_message(brake=1.0, gear=0, focus=focus))
        got = [i for i, r in enumerate(readings) if r]
        assert got[0] == 0, got
        # One reading a second of simulated time (49 or 50 steps: TORCS resets its clock to 0
        # at the start, 0.98 s after the first robot call).
        gaps = [times[b] - times[a] for a, b in zip(got, got[1:], strict=False)]
        assert len(gaps) >= 2 and all(0.98 <= g < 1.02 for g in gaps), (got, gaps)
        assert not any(readings[151:])
        parse(client.recv())  # the sensors that answer our last reply
        client.send(action_message(meta=1))
        assert client.recv().startswith(RESTART)


def test_gears_from_reverse_to_sixth(port_base: int) -> None:
    """The client's gear reaches TORCS (floats as SCR clients send them), clamped to -1..6.
    TORCS keeps the car in neutral until the start, 0.98 s after the first robot call."""
    with _race(port_base) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        s = parse(client.recv())
        assert s["gear"] == [0.0]
        for _ in range(100):
            if s["curLapTime"][0] > 0.1:
                break
            client.send(action_message(brake=1.0, gear=1))
            s = parse(client.recv())
        seen = []
        for g in (6, 7, -1, 0, 1):
            for _ in range(15):  # TORCS's gearbox takes a few steps to shift
                client.send(action_message(brake=1.0, gear=g))
                s = parse(client.recv())
            seen.append(int(s["gear"][0]))
        assert seen == [6, 6, -1, 0, 1]
        client.send(action_message(meta=1))
        assert client.recv().startswith(RESTART)


def test_restart_with_meta_1_several_times(port_base: int) -> None:
    """(meta 1) -> ***restart***; the client identifies again and a fresh race starts, within
    the same TORCS process."""
    with _race(port_base, races=10) as race, SCRClient(race.ports[0]) as client:
        pid = race.pid
        times = []
        for k in range(6):
            t0 = time.perf_counter()
            client.identify()
            res = drive(client, max_steps=1000, stop=lambda step, s, k=k: step >= 40 + 10 * k)
            times.append(time.perf_counter() - t0)
            assert res.ended_by == RESTART
            assert res.steps == 41 + 10 * k
            assert res.first["distRaced"] == [0.0]
            assert res.first["curLapTime"][0] < 0  # a fresh race, from its start
            assert race.alive() and race.pid == pid
        assert "(race 6)" in race.log_text()
    print(f"\nrestart round trip (re-identify + 40..90 steps): {max(times) * 1000:.0f} ms at most")


def test_restart_in_the_last_race_sends_shutdown(port_base: int) -> None:
    with _race(port_base, races=2) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        assert drive(client, 500, stop=lambda step, s: step >= 5).ended_by == RESTART
        client.identify()
        assert drive(client, 500, stop=lambda step, s: step >= 5).ended_by == SHUTDOWN
        assert race.wait(10.0) is not None


def test_reply_timeout_keeps_the_race_going(port_base: int) -> None:
    """With a reply timeout (TORCS's own behaviour) a slow client loses steps, not the race."""
    with _race(port_base, timeout_ms=5) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        first = parse(client.recv())["curLapTime"][0]
        time.sleep(0.3)  # the bridge waits 5 ms for each answer, then goes on
        latest = first
        client.sock.setblocking(False)
        try:
            while True:  # the newest of the queued sensor messages
                latest = parse(client.sock.recv(2048).decode())["curLapTime"][0]
        except BlockingIOError:
            pass
        # In 0.3 s of wall time the bridge stepped on: more than 20 robot calls of 0.02 s.
        assert latest - first > 20 * 0.02
        assert "Timeout for client answer" in race.log_text()


def test_client_identifies_again_mid_race(port_base: int) -> None:
    """A client that sends its init again mid-race is identified again and gets the sensors."""
    with _race(port_base) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        parse(client.recv())
        client.identify()
        s = parse(client.recv())  # the same step's sensors, sent again
        assert len(to_row(s)) == N_SENSORS
        client.send(action_message(meta=1))
        msg = client.recv()
        while msg.startswith(IDENTIFIED):
            msg = client.recv()
        assert msg.startswith(RESTART)


def test_meta_restarts_only_when_it_is_1(port_base: int) -> None:
    """As TORCS's scr_server: meta 0.5, 0.7, 2 ... are no restart; meta 1.000 is."""
    with _race(port_base) as race, SCRClient(race.ports[0]) as client:
        client.identify()
        parse(client.recv())
        for meta in (0.5, 0.7, 0.999, 1.001, 2.0):
            client.send(action_message(brake=1.0, gear=0, meta=meta))
            msg = client.recv()
            assert msg.startswith("("), (meta, msg[:40])
        client.send(b"(accel 0)(brake 1)(gear 0)(steer 0)(meta 1)")
        assert client.recv().startswith(RESTART)


def test_a_second_address_can_neither_identify_nor_drive_mid_race(port_base: int) -> None:
    """As TORCS: identification is before the race. Mid-race a second client's init and
    actions are dropped (no answer, no takeover, no control; the log says so once); after the
    first client's restart the second one identifies for the next race."""
    with (
        _race(port_base, races=2) as race,
        SCRClient(race.ports[0]) as first,
        SCRClient(race.ports[0], timeout_s=0.3) as second,
    ):
        first.identify()
        parse(first.recv())
        with pytest.raises(ProtocolError):
            second.identify(total_timeout_s=0.6, interval_s=0.2)
        for _ in range(80):  # past the countdown: the second client floors it and steers
            second.send(action_message(accel=1.0, gear=1, steer=1.0))
            first.send(action_message(brake=1.0, gear=1))
            s = parse(first.recv())
        assert s["curLapTime"][0] > 0.5
        assert abs(s["speedX"][0]) < 1.0 and abs(s["angle"][0]) < 0.05
        with pytest.raises(TimeoutError):
            second.recv(0.2)
        first.send(action_message(meta=1))
        assert first.recv().startswith(RESTART)
        second.identify()
        assert parse(second.recv())["curLapTime"][0] < 0  # the next race's countdown
        assert race.log_text().count("ignoring datagrams from 127.0.0.1:") == 1


def test_a_silent_client_is_reported_in_the_log(port_base: int) -> None:
    """Lockstep (the default): a client that stops answering, or sends only datagrams without
    an action, stalls the race; the bridge says so, at most once per KERB_SCR_STALL_WARN_S."""
    env = {"KERB_SCR_STALL_WARN_S": "0.3"}
    with _race(port_base, env=env) as race, SCRClient(race.ports[0]) as client:
        t0 = time.monotonic()
        client.identify()
        parse(client.recv())
        for _ in range(12):
            client.send(b"(bogus 1)")
            time.sleep(0.1)
        log = race.log_text()
        warnings = [line for line in log.splitlines() if "no usable answer" in line]
        assert 2 <= len(warnings) <= (time.monotonic() - t0) / 0.3 + 1, log
        assert "car 0" in warnings[-1] and "datagram(s) without an action rejected" in warnings[-1]
        assert "the race waits for it" in warnings[-1]
        client.send(action_message(brake=1.0, gear=0))  # answering again: the race goes on
        assert parse(client.recv())["curLapTime"][0] == pytest.approx(-0.962)
        client.send(action_message(meta=1))
        assert client.recv().startswith(RESTART)


def test_two_cars_see_each_other(port_base: int) -> None:
    with _race(port_base, cars=2) as race:
        assert race.ports == [port_base, port_base + 1]
        with SCRClient(race.ports[0]) as c0, SCRClient(race.ports[1]) as c1:
            c0.identify()
            c1.identify()
            s0 = parse(c0.recv())
            c0.send(action_message(brake=1.0, gear=0))
            s1 = parse(c1.recv())
            assert {s0["racePos"][0], s1["racePos"][0]} == {1.0, 2.0}
            d0, d1 = min(s0["opponents"]), min(s1["opponents"])
            assert d0 < 200 and d1 == pytest.approx(d0, abs=0.01)
            # Car 0 leads: it sees car 1 behind it (sectors 0..8 or 27..35), and car 1 sees
            # car 0 ahead (sectors 9..26).
            lead, follow = (s0, s1) if s0["racePos"] == [1.0] else (s1, s0)
            k_lead = lead["opponents"].index(min(lead["opponents"]))
            k_follow = follow["opponents"].index(min(follow["opponents"]))
            assert k_lead < 9 or k_lead > 26
            assert 9 <= k_follow <= 26
            c1.send(action_message(meta=1))
            assert c0.recv().startswith(RESTART)
            assert c1.recv().startswith(RESTART)


def test_idle_exit_quits_torcs_without_a_client(port_base: int) -> None:
    with _race(port_base, idle_exit_s=1.0) as race:
        assert race.wait(15.0) is not None
        assert "KERB_SCR_IDLE_EXIT_S" in race.log_text()


def test_idle_exit_counts_across_steps_with_a_reply_timeout(port_base: int) -> None:
    """A client that goes silent mid-race: with a reply timeout TORCS steps on, and quits once
    the client has been silent for the idle limit."""
    with _race(port_base, timeout_ms=5, idle_exit_s=1.0) as race, SCRClient(race.ports[0]) as c:
        c.identify()
        parse(c.recv())
        assert race.wait(15.0) is not None
        log = race.log_text()
        assert "Timeout for client answer" in log and "KERB_SCR_IDLE_EXIT_S" in log


def test_port_in_use_is_reported(port_base: int) -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port_base))
        with pytest.raises(bridge.TorcsError, match="in use"):
            _race(port_base).start()


@pytest.mark.slow
def test_twenty_restarts_do_not_grow_memory(port_base: int) -> None:
    with _race(port_base, races=30) as race, SCRClient(race.ports[0]) as client:
        rss = []
        for _ in range(20):
            client.identify()
            assert drive(client, 500, stop=lambda step, s: step >= 20).ended_by == RESTART
            rss.append(race.rss_kib())
        print(f"\nTORCS RSS over 20 restarts [KiB]: first {rss[0]}, last {rss[-1]}, max {max(rss)}")
        assert rss[-1] - rss[4] < 2048


@pytest.mark.slow
def test_twenty_start_stop_cycles_leave_nothing_behind(port_base: int) -> None:
    before = {pid for pid, _ in bridge.torcs_processes()}
    rss = []
    workdirs = []
    for k in range(20):
        race = _race(port_base)
        with race, SCRClient(race.ports[0]) as client:
            workdirs.append(race.workdir)
            client.identify()
            for _ in range(5):
                parse(client.recv())
                client.send(action_message(brake=1.0, gear=0))
            rss.append(race.rss_kib())
            if k % 2:  # every other cycle ends mid-step (TORCS blocked on the client)
                continue
            client.send(action_message(meta=1))
        left = [p for p, _ in bridge.torcs_processes() if p not in before]
        assert not left, f"cycle {k}: TORCS processes left: {left}"
        assert race.workdir is not None and not Path(race.workdir).exists()
    print(f"\nTORCS RSS at the 5th step of 20 fresh starts [KiB]: {min(rss)}..{max(rss)}")
    assert max(rss) - min(rss) < 2048


def test_kerb_torcs_run_command(port_base: int) -> None:
    """``kerb torcs run`` prints the port, serves a client's lap and stops on Ctrl-C."""
    script = (
        "import argparse, sys\n"
        "from kerb.apps.cli.torcs import add_torcs_parser\n"
        "p = argparse.ArgumentParser(prog='kerb')\n"
        "add_torcs_parser(p.add_subparsers(dest='command', required=True))\n"
        "a = p.parse_args(sys.argv[1:])\n"
        "sys.exit(a.func(a))\n"
    )
    cmd = [sys.executable, "-c", script, "torcs", "run", "--track", "g-track-1"]
    cmd += ["--port", str(port_base), "--idle-exit", str(IDLE_EXIT_S)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # Ctrl-C as in a terminal: a test run started in the background (``cmd &`` in a script)
    # hands its children SIGINT ignored, and Python then keeps ignoring it.
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        banner = proc.stdout.readline()
        assert f"UDP 127.0.0.1:{port_base}" in banner, banner
        with SCRClient(port_base) as client:
            client.identify()
            for _ in range(20):
                parse(client.recv())
                client.send(action_message(brake=1.0, gear=0))
        proc.send_signal(signal.SIGINT)
        # HeadlessRace.stop may take 4 x stop_timeout_s (20 s) by design when TORCS is slow to
        # die (SIGTERM, then SIGKILL), more on a loaded machine.
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, out
    assert "kerb torcs: stopped" in out


def test_protocol_error_on_missing_sensor() -> None:
    with pytest.raises(ProtocolError):
        to_row(parse("(angle 0)(curLapTime 1)"))
