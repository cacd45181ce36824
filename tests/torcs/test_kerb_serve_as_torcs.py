"""``kerb serve`` starts a race as real TORCS does, through the real-TORCS tests' own client.

The same client (``torcs_scr_client``, written from the protocol facts) and the same checks run
against kerb's SCR server (always: on g-track-1 when torcs-data is installed, else on the
built-in oval) and against Debian's TORCS 1.3.7 through the kerb_scr bridge (skipped, with the
reason, where it is not installed): the countdown, the grid, the first crossing of the line and
a restart.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from torcs_scr_client import RESTART, SCRClient, action_message, drive, parse

from kerb.scr.server import COUNTDOWN_STEPS, GRID_M, SCRServer
from kerb.sim import torcs_xml
from kerb.sim.track import Track
from kerb.torcs import bridge

G_TRACK_1_M = 2057.56
"""g-track-1's length as TORCS reports it [m]."""


@contextmanager
def _server(kind: str, request: pytest.FixtureRequest) -> Iterator[tuple[int, float]]:
    """(UDP port, track length [m]) of a fresh server of ``kind``."""
    if kind == "kerb serve":
        track = "g-track-1" if torcs_xml.find_torcs_track("g-track-1") else "oval"
        with SCRServer(port=0, track=track) as srv:
            yield srv.ports[0], float(Track.load(track).length)
        return
    request.getfixturevalue("torcs_install")
    request.getfixturevalue("no_leftover_torcs")
    port = request.getfixturevalue("port_base")
    with bridge.HeadlessRace("g-track-1", port=port, idle_exit_s=30.0):
        yield port, G_TRACK_1_M


@pytest.mark.parametrize("kind", ["kerb serve", "real TORCS"])
def test_a_race_starts_with_the_countdown_on_the_grid(
    kind: str, request: pytest.FixtureRequest
) -> None:
    with _server(kind, request) as (port, length), SCRClient(port) as client:
        for race in range(2):  # the second after a restart
            client.identify()
            rows = []
            for _ in range(COUNTDOWN_STEPS + 1):
                rows.append(parse(client.recv()))
                client.send(action_message(accel=1.0, gear=1.0, steer=0.3))  # held regardless
            countdown, first = rows[:COUNTDOWN_STEPS], rows[COUNTDOWN_STEPS]
            times = [s["curLapTime"][0] for s in countdown]
            assert times == pytest.approx([-0.982 + 0.02 * k for k in range(49)], abs=1e-9)
            assert 0.0 < first["curLapTime"][0] <= 0.02  # TORCS 0.018, kerb 0.02
            for s in countdown:
                assert s["gear"] == [0.0] and s["lastLapTime"] == [0.0]
                assert s["distRaced"] == [0.0]
                assert s["distFromStart"][0] == pytest.approx(length - GRID_M, abs=0.01)
                assert abs(s["speedX"][0]) < 0.1
            # Drive on to the line: 100 m of distRaced there, and curLapTime runs on.
            seen: list[dict[str, list[float]]] = []

            def crossed(step: int, s: dict[str, list[float]], seen=seen) -> bool:
                seen.append(s)
                return len(seen) > 1 and s["distFromStart"][0] < seen[-2]["distFromStart"][0] - 100

            res = drive(client, 3000, stop=crossed)
            assert res.ended_by.startswith(RESTART), res.ended_by
            prev, at_line = seen[-2], seen[-1]
            grid_s = length - GRID_M
            assert prev["distRaced"][0] == pytest.approx(prev["distFromStart"][0] - grid_s, abs=0.5)
            assert at_line["distRaced"][0] == pytest.approx(
                GRID_M + at_line["distFromStart"][0], abs=0.5
            )
            assert at_line["curLapTime"][0] == pytest.approx(prev["curLapTime"][0] + 0.02, abs=1e-6)
            assert at_line["lastLapTime"] == [0.0], race
