"""kerb's SCR server driven by the independent reference client over UDP loopback."""

import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from scr_reference_client import ANGLES, Controller, ReferenceClient, action_message, parse

from kerb.scr import codec
from kerb.scr.server import COUNTDOWN_STEPS, GRID_M, SCRServer, ServerConfig
from kerb.sim import car as car_model
from kerb.sim.scr_fields import GYM_TORCS_TRACK_ANGLES_DEG, SLICES
from kerb.sim.track import Track
from kerb.sim.world import World, WorldConfig

TRACK = "oval"
DEFAULT_ANGLES = " ".join(str(a) for a in range(-90, 91, 10))


def wait_for(cond: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def drain_until(client: ReferenceClient, wanted: bytes, max_msgs: int = 5000) -> bool:
    """Read (with timeouts) until ``wanted`` arrives; False after ``max_msgs`` or a timeout."""
    for _ in range(max_msgs):
        data = client.recv(2.0)
        if data is None:
            return False
        if data == wanted:
            return True
    return False


@pytest.fixture
def client_factory():  # noqa: ANN201
    clients: list[ReferenceClient] = []

    def make(port: int, timeout_s: float = 5.0) -> ReferenceClient:
        c = ReferenceClient("127.0.0.1", port, timeout_s=timeout_s)
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


def test_reference_client_drives_a_lap_and_gets_shutdown(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK, laps=1) as srv:
        client = client_factory(srv.ports[0])
        res = client.drive(20000)
        assert res.ended_by == "shutdown"
        assert res.identify_attempts == 1
        assert res.max_abs_track_pos < 0.5
        length = Track.load(TRACK).length
        assert res.last["distRaced"][0] > length - 5.0
        assert 3000 < res.steps < 8000  # 2205 m at about 60-90 km/h
        assert wait_for(lambda: srv.races == 1)
        # The 49 countdown replies move nothing but the last, which drives step 1.
        assert srv.total_steps == res.steps - (COUNTDOWN_STEPS - 1)
        assert srv.stats["per_car"][0]["replies"] == res.steps
        rate = res.steps / res.wall_s
        print(f"\nreference client over UDP loopback (server in a thread): {rate:.0f} steps/s")
    assert not srv.running


def test_restart_on_meta_1_needs_reidentification(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK) as srv:
        client = client_factory(srv.ports[0])
        res = client.drive(148, Controller(max_speed_kmh=60))  # countdown, then 100 steps
        assert res.last["distRaced"][0] > 10.0
        s, _ = client.sensors()  # the sensors after the 100th step
        assert s["curLapTime"][0] == pytest.approx(2.0)
        client.send(action_message(0, 0, 1, 0, meta=1))
        assert client.recv() == b"***restart***"
        client.send(action_message(1, 0, 1, 0))  # not identified: ignored
        assert client.recv(0.2) is None
        assert client.identify() == 1
        s, event = client.sensors()
        assert event == "" and s is not None
        # A fresh race, as TORCS starts one: the countdown, on the grid 100 m behind the line.
        assert s["distRaced"] == [0.0] and s["speedX"] == [0.0] and s["curLapTime"] == [-0.982]
        length = Track.load(TRACK).length
        assert s["distFromStart"][0] == pytest.approx(length - GRID_M, abs=1e-3)
        assert s["trackPos"] == [0.0] and s["gear"] == [0.0]
        stats = srv.stats
        assert stats["restarts"] == 1 and stats["per_car"][0]["identifications"] == 2
        assert stats["ignored"] == 1
        assert srv.steps == 100


def test_several_cars_on_several_ports_with_their_own_angles(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK, cars=2) as srv:
        assert len(set(srv.ports)) == 2
        a, b = client_factory(srv.ports[0]), client_factory(srv.ports[1])
        results = {}

        def run(name: str, client: ReferenceClient, angles: str) -> None:
            results[name] = client.drive(200, angles=angles)

        threads = [
            threading.Thread(target=run, args=("a", a, DEFAULT_ANGLES), daemon=True),
            threading.Thread(target=run, args=("b", b, ANGLES), daemon=True),
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(20.0)
        assert not any(t.is_alive() for t in threads)
        ra, rb = results["a"], results["b"]
        assert ra.steps == rb.steps == 200
        assert {ra.last["racePos"][0], rb.last["racePos"][0]} == {1.0, 2.0}
        assert ra.opponents_min_m < 50 and rb.opponents_min_m < 50
        assert wait_for(lambda: srv.steps == 200 - (COUNTDOWN_STEPS - 1))
        # Each car's rangefinders follow its own client's angles.
        track = Track.load(TRACK)
        ref = {}
        for name, angles in (("a", None), ("b", GYM_TORCS_TRACK_ANGLES_DEG)):
            cfg = WorldConfig() if angles is None else WorldConfig(track_angles_deg=angles)
            w = World(track, 1, 2, cfg)
            w.place(np.arange(2), np.array([-100.0, -110.0]), np.array([0.0, 3.75]), np.zeros(2))
            ref[name] = w.sensors[:, SLICES["track"]]
        np.testing.assert_allclose(ra.first["track"], ref["a"][0], rtol=1e-6)
        np.testing.assert_allclose(rb.first["track"], ref["b"][1], rtol=1e-6)
        assert not np.allclose(ref["a"][1], ref["b"][1])


def test_timeout_mode_reuses_last_controls_and_counts(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK, timeout_ms=10) as srv:
        client = client_factory(srv.ports[0])
        client.identify()
        speed = 0.0
        for _ in range(50):
            s, _ = client.sensors()
            speed = s["speedX"][0]
            client.send(action_message(1.0, 0.0, 1, 0.0))
        steps_before = srv.steps
        time.sleep(0.4)  # the client goes silent
        stats = srv.stats
        assert stats["timeouts"] >= 10
        assert srv.steps - steps_before >= 10  # the race went on without the client
        assert srv.world.actions[0, car_model.A_ACCEL] == 1.0  # last controls kept
        assert srv.world.state[0, car_model.VX] * 3.6 > speed + 5.0
        srv.stop()
        assert drain_until(client, b"***shutdown***")


def test_server_sends_shutdown_on_stop(client_factory) -> None:  # noqa: ANN001
    srv = SCRServer(ServerConfig(port=0, track=TRACK)).start()
    try:
        client = client_factory(srv.ports[0])
        client.identify()
        for _ in range(10):
            s, _ = client.sensors()
            client.send(action_message(0.5, 0, 1, 0))
        assert s is not None
    finally:
        srv.stop()
    assert not srv.running
    assert drain_until(client, b"***shutdown***", max_msgs=5)


def test_garbage_and_oversized_datagrams_do_not_crash(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK) as srv:
        port = srv.ports[0]
        client = client_factory(port)
        client.identify()
        s, _ = client.sensors()
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            rng = np.random.default_rng(0)
            for msg in (b"x" * 2000, rng.bytes(300), b"(accel abc)", b"", b"(((", b"(accel 1)"):
                stranger.sendto(msg, ("127.0.0.1", port))
        finally:
            stranger.close()
        for msg in (b"y" * 1500, b"\xff\xfe\x00garbage", b"(bogus 1)(accel zz)", b")("):
            client.send(msg)
        assert client.recv(0.2) is None  # no reply was accepted, no step taken
        client.send(action_message(1.0, 0.0, 1, 0.0))
        s, event = client.sensors()
        assert event == "" and s["curLapTime"][0] == pytest.approx(-0.962)  # the countdown's 2nd
        assert wait_for(lambda: srv.stats["datagrams"] >= 11)
        stats = srv.stats
        assert stats["oversized"] == 2
        assert stats["rejected"] == 3
        assert stats["ignored"] == 5
        assert srv.running and srv.steps == 0


def test_config_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="cars must be in 1..10"):
        ServerConfig(cars=11)
    with pytest.raises(ValueError, match="fixed track"):
        ServerConfig(track="random")
    with pytest.raises(ValueError, match="timeout_ms"):
        ServerConfig(timeout_ms=0)
    with SCRServer(port=0, track=TRACK) as srv, pytest.raises(OSError, match="cannot bind UDP"):
        SCRServer(port=srv.ports[0], track=TRACK)


# --- as TORCS does it -------------------------------------------------------------------------


def _raw(client: ReferenceClient) -> bytes:
    data = client.recv()
    assert data is not None and data.startswith(b"("), data
    return data


def test_the_race_starts_with_torcs_countdown_on_the_grid(client_factory) -> None:  # noqa: ANN001
    """49 messages of countdown (curLapTime -0.982 .. -0.022 s, gear 0, the car held at rest
    whatever the replies say), 100 m behind the line; the first lap runs from the grid."""
    length = Track.load(TRACK).length
    with SCRServer(port=0, track=TRACK) as srv:
        client = client_factory(srv.ports[0])
        client.identify()
        grid = None
        for k in range(COUNTDOWN_STEPS):
            raw = _raw(client)
            assert f"(curLapTime {-0.982 + 0.02 * k:.3f})".encode() in raw, (k, raw[:60])
            assert b"(gear 0)" in raw and b"(distRaced 0)" in raw and b"(speedX 0)" in raw
            assert b"(lastLapTime 0)" in raw
            s = parse(raw)
            assert s["distFromStart"][0] == pytest.approx(length - GRID_M, abs=1e-3)
            grid = grid or s
            assert s == grid | {"curLapTime": s["curLapTime"]}  # nothing moves
            client.send(action_message(1.0, 0.0, 1, 0.5, focus=0.0))  # ignored ...
        s = parse(_raw(client))
        assert srv.steps == 1  # ... but the last countdown reply drives step 1
        assert s["curLapTime"] == [0.02] and s["gear"] == [1.0] and s["speedX"][0] > 0
        assert srv.world.actions[0, car_model.A_ACCEL] == 1.0
        # Drive to the line: distRaced is 100 m there, and curLapTime does not restart.
        ctl = Controller()
        prev = s
        for _ in range(2000):
            a = ctl.act(prev)
            client.send(action_message(*a))
            s = parse(_raw(client))
            if s["distFromStart"][0] < prev["distFromStart"][0] - length / 2:
                break
            prev = s
        else:
            raise AssertionError("the car never reached the line")
        assert s["distRaced"][0] == pytest.approx(GRID_M + s["distFromStart"][0], abs=1e-3)
        assert s["curLapTime"][0] == pytest.approx(prev["curLapTime"][0] + 0.02)
        assert s["lastLapTime"] == [0.0]


def test_grid_and_countdown_can_be_switched_off(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK, countdown_steps=0, grid_m=0.0) as srv:
        client = client_factory(srv.ports[0])
        client.identify()
        s = parse(_raw(client))
        assert s["curLapTime"] == [0.0] and s["distFromStart"] == [0.0]
        client.send(action_message(1.0, 0.0, 1, 0.0))
        assert parse(_raw(client))["curLapTime"] == [0.02] and srv.steps == 1


def test_a_car_that_restarts_mid_race_counts_down_on_its_grid_slot(client_factory) -> None:  # noqa: ANN001
    """Two cars: car 1 restarts while car 0 drives on; car 1 stands on its slot for its 49
    countdown messages, then drives."""
    length = Track.load(TRACK).length
    with SCRServer(port=0, track=TRACK, cars=2) as srv:
        a, b = client_factory(srv.ports[0]), client_factory(srv.ports[1])
        a.identify()
        b.identify()
        for _ in range(COUNTDOWN_STEPS + 20):
            for c in (a, b):
                parse(_raw(c))
                c.send(action_message(1.0, 0.0, 1, 0.0))
        parse(_raw(a))
        parse(_raw(b))
        b.send(action_message(0, 0, 1, 0, meta=1))
        assert b.recv() == b"***restart***"
        b.identify()
        a.send(action_message(1.0, 0.0, 1, 0.0))
        seen = []
        focus_readings = 0
        for _ in range(COUNTDOWN_STEPS):
            sb = parse(_raw(b))
            b.send(action_message(1.0, 0.0, 1, 0.0))  # car 1 waits, car 0 steps on
            sa = parse(_raw(a))
            a.send(action_message(1.0, 0.0, 1, 0.0))
            seen.append((sa["distRaced"][0], sb["curLapTime"][0], sb["distFromStart"][0]))
            focus_readings += sa["focus"][0] != -1.0
        sb = parse(_raw(b))
        b.send(action_message(1.0, 0.0, 1, 0.0))
        focus_readings += parse(_raw(a))["focus"][0] != -1.0  # the 50th step
        # Car 0 asks for focus 0 all along: one reading a second (50 steps), even though car 1
        # is put back on its slot after every step.
        assert focus_readings == 1
        assert [t for _, t, _ in seen] == pytest.approx([-0.982 + 0.02 * k for k in range(49)])
        slot = length - GRID_M - 10.0
        assert all(d == pytest.approx(slot, abs=1e-3) for _, _, d in seen)
        assert seen[-1][0] > seen[0][0] + 5.0  # car 0 drove on meanwhile
        assert sb["curLapTime"] == [0.02] and sb["speedX"][0] > 0


def test_focus_with_five_values_is_focus_at_the_first(client_factory) -> None:  # noqa: ANN001
    """snakeoil3's ``(focus -90 -45 0 45 90)``: the focus rays centre on -90 degrees (where the
    first track rangefinder of the default angles points) and the group is not malformed."""
    snakeoil = b"(accel 0)(brake 1)(gear 1)(steer 0)(clutch 0)(focus -90 -45 0 45 90)(meta 0)"
    with SCRServer(port=0, track=TRACK, countdown_steps=0) as srv:
        client = client_factory(srv.ports[0])
        client.identify(DEFAULT_ANGLES)
        s = parse(_raw(client))
        assert s["focus"] == [-1.0] * 5  # none asked for yet
        client.send(snakeoil)
        s = parse(_raw(client))
        assert srv.world.focus_request_deg[0] == -90.0
        assert s["focus"][2] == pytest.approx(s["track"][0], rel=1e-6)
        assert all(v > 0 for v in s["focus"])
        for _ in range(3):
            client.send(snakeoil)
            s = parse(_raw(client))
        assert s["focus"] == [-1.0] * 5  # the 1 s cool-down
        assert srv.counters["malformed_groups"] == 0 and srv.counters["rejected"] == 0


def test_meta_restarts_only_when_it_is_1(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK, countdown_steps=0) as srv:
        client = client_factory(srv.ports[0])
        client.identify()
        parse(_raw(client))
        for meta in (0.5, 0.7, 0.999, 2.0, 1.001):
            client.send(action_message(0, 1, 1, 0, meta=meta))
            assert parse(_raw(client))["curLapTime"][0] > 0  # sensors, not ***restart***
        client.send(b"(accel 0)(brake 1)(gear 1)(steer 0)(meta 1)")
        assert client.recv() == b"***restart***"
        assert srv.stats["restarts"] == 1 and srv.steps == 5


def test_another_address_can_neither_identify_nor_drive_mid_race(client_factory) -> None:  # noqa: ANN001
    """As TORCS: identification is before the race. A second client's init and actions are
    ignored (no answer, no takeover, no control); after the first client's restart the car
    is free again."""
    lines: list[str] = []
    with SCRServer(port=0, track=TRACK, countdown_steps=0, log=lines.append) as srv:
        port = srv.ports[0]
        first, second = client_factory(port), client_factory(port, timeout_s=0.5)
        first.identify()
        parse(_raw(first))
        with pytest.raises(TimeoutError):
            second.identify()  # retried for 0.5 s: never ***identified***
        for _ in range(5):
            second.send(action_message(1.0, 0.0, 1, 1.0))
        assert second.recv(0.2) is None
        for _ in range(10):  # the first client still drives: it brakes, the car stands
            first.send(action_message(0.0, 1.0, 1, 0.0))
            s = parse(_raw(first))
        assert abs(s["speedX"][0]) < 0.5 and srv.world.actions[0, car_model.A_STEER] == 0.0
        assert srv.stats["per_car"][0]["identifications"] == 1
        assert srv.stats["ignored"] == 6 and srv.steps == 10
        assert len(lines) == 1 and "ignoring datagrams from 127.0.0.1:" in lines[0]  # once
        first.send(action_message(0, 0, 1, 0, meta=1))
        assert first.recv() == b"***restart***"
        assert second.identify() == 1  # identification is open again
        assert parse(_raw(second))["curLapTime"] == [0.0]
        first.send(codec.format_init())
        assert first.recv(0.2) is None  # the car is the second client's now


def test_a_stalled_client_is_reported_rate_limited(client_factory, capsys) -> None:  # noqa: ANN001
    """A client that stops answering, or sends only rejected datagrams: the default (lockstep)
    server says so, at most once per stall_warn_s, and goes on waiting and counting."""
    lines: list[str] = []
    with SCRServer(port=0, track=TRACK, stall_warn_s=0.3, log=lines.append) as srv:
        client = client_factory(srv.ports[0])
        t0 = time.monotonic()
        client.identify()
        parse(_raw(client))
        sent = 0
        while time.monotonic() < t0 + 1.6:
            client.send(b"(bogus 1)")
            sent += 1
            time.sleep(0.05)
        assert wait_for(lambda: srv.stats["rejected"] == sent)
        assert 3 <= len(lines) <= (time.monotonic() - t0) / 0.3 + 1, lines
        assert all("car 0" in line and "no usable reply" in line for line in lines)
        assert "datagram(s) without an action group rejected" in lines[-1]
        assert "race waits for it" in lines[0]
        assert srv.stats["stall_warnings"] == len(lines) and srv.steps == 0
        client.send(action_message(0, 1, 1, 0))  # answering again: the race goes on
        assert parse(_raw(client))["curLapTime"] == [-0.962]
    # The default goes to stderr; so does waiting for a second car's client.
    with SCRServer(port=0, track=TRACK, cars=2, stall_warn_s=0.2) as srv:
        client = client_factory(srv.ports[0])
        client.identify()
        assert wait_for(lambda: "to identify" in capsys.readouterr().err, 2.0)


def test_a_car_at_rest_reports_no_tiny_magnitudes(client_factory) -> None:  # noqa: ANN001
    """Braked to rest, the simulator's speeds decay towards 0 (7.39e-176 km/h, ...): the
    messages say 0 instead."""
    with SCRServer(port=0, track=TRACK, countdown_steps=0) as srv:
        client = client_factory(srv.ports[0])
        client.identify()
        parse(_raw(client))
        for _ in range(30):
            client.send(action_message(1.0, 0.0, 1, 0.0))
            _raw(client)
        tiny = 0
        for _ in range(400):
            client.send(action_message(0.0, 1.0, 1, 0.0))
            values = [v for vals in parse(_raw(client)).values() for v in vals]
            tiny += sum(1 for v in values if v != 0 and abs(v) < codec.SENSOR_ZERO_BELOW)
        row = srv.world.sensors[0]
        assert np.any((row != 0) & (np.abs(row) < codec.SENSOR_ZERO_BELOW))  # the raw state
        assert tiny == 0


def test_grid_options_are_checked() -> None:
    with pytest.raises(ValueError, match="grid_m must be >= 0"):
        ServerConfig(grid_m=-1.0)
    with pytest.raises(ValueError, match="countdown_steps must be >= 0"):
        ServerConfig(countdown_steps=-1)
    with pytest.raises(ValueError, match="stall_warn_s"):
        ServerConfig(stall_warn_s=0.0)
    with pytest.raises(ValueError, match="grid .* does not fit on track oval"):
        SCRServer(port=0, track=TRACK, grid_m=5000.0)
