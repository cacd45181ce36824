"""kerb's SCR server driven by the independent reference client over UDP loopback."""

import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from scr_reference_client import ANGLES, Controller, ReferenceClient, action_message

from kerb.scr.server import SCRServer, ServerConfig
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
        assert srv.total_steps == res.steps
        assert srv.stats["per_car"][0]["replies"] == res.steps
        rate = res.steps / res.wall_s
        print(f"\nreference client over UDP loopback (server in a thread): {rate:.0f} steps/s")
    assert not srv.running


def test_restart_on_meta_1_needs_reidentification(client_factory) -> None:  # noqa: ANN001
    with SCRServer(port=0, track=TRACK) as srv:
        client = client_factory(srv.ports[0])
        res = client.drive(100, Controller(max_speed_kmh=60))
        assert res.last["distRaced"][0] > 10.0
        s, _ = client.sensors()  # the sensors after the 100th step
        client.send(action_message(0, 0, 1, 0, meta=1))
        assert client.recv() == b"***restart***"
        client.send(action_message(1, 0, 1, 0))  # not identified: ignored
        assert client.recv(0.2) is None
        assert client.identify() == 1
        s, event = client.sensors()
        assert event == "" and s is not None
        assert s["distRaced"] == [0.0] and s["speedX"] == [0.0] and s["curLapTime"] == [0.0]
        assert s["distFromStart"] == [0.0] and s["trackPos"] == [0.0]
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
        assert wait_for(lambda: srv.steps == 200)
        # Each car's rangefinders follow its own client's angles.
        track = Track.load(TRACK)
        ref = {}
        for name, angles in (("a", None), ("b", GYM_TORCS_TRACK_ANGLES_DEG)):
            cfg = WorldConfig() if angles is None else WorldConfig(track_angles_deg=angles)
            w = World(track, 1, 2, cfg)
            w.place(np.arange(2), np.array([0.0, -10.0]), np.array([0.0, 3.75]), np.zeros(2))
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
        assert event == "" and s["curLapTime"][0] == pytest.approx(0.02)
        assert wait_for(lambda: srv.stats["datagrams"] >= 11)
        stats = srv.stats
        assert stats["oversized"] == 2
        assert stats["rejected"] == 3
        assert stats["ignored"] == 5
        assert srv.running and srv.steps == 1


def test_config_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="cars must be in 1..10"):
        ServerConfig(cars=11)
    with pytest.raises(ValueError, match="fixed track"):
        ServerConfig(track="random")
    with pytest.raises(ValueError, match="timeout_ms"):
        ServerConfig(timeout_ms=0)
    with SCRServer(port=0, track=TRACK) as srv, pytest.raises(OSError, match="cannot bind UDP"):
        SCRServer(port=srv.ports[0], track=TRACK)
