"""Shared set-up of the real-TORCS tests: skips, free ports, no TORCS left behind."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator

import pytest

from kerb.torcs import bridge

os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "slow: real-TORCS loops of many cycles (deselect with -m 'not slow')"
    )


@pytest.fixture(scope="session")
def torcs_install() -> bridge.TorcsInstall:
    """The installed TORCS with the bridge; skips the test (with the reason) otherwise."""
    try:
        install = bridge.find_torcs()
    except bridge.TorcsError as err:
        pytest.skip(f"real TORCS not available: {err}")
    if not install.bridge_installed():
        pytest.skip(
            f"the kerb_scr bridge is not installed in TORCS ({install.module_path} missing): "
            "run `kerb torcs install` (.ci/run does)"
        )
    if "g-track-1" not in install.tracks():
        pytest.skip("TORCS track g-track-1 is not installed (apt-get install torcs-data)")
    return install


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


_next_port = [3301]


@pytest.fixture
def port_base() -> int:
    """A UDP port with the 10 following ones free (a fresh range for every test)."""
    for _ in range(200):
        base = _next_port[0]
        _next_port[0] += bridge.MAX_CARS
        if _next_port[0] > 3900:
            _next_port[0] = 3301
        if all(_udp_free(base + i) for i in range(bridge.MAX_CARS)):
            return base
    pytest.skip("no free range of UDP ports between 3301 and 3900")


@pytest.fixture
def no_leftover_torcs() -> Iterator[None]:
    """Fails a test that leaves a TORCS process (of its own) running."""
    before = {pid for pid, _ in bridge.torcs_processes()}
    yield
    left = [(pid, cmd) for pid, cmd in bridge.torcs_processes() if pid not in before]
    assert not left, f"TORCS processes left behind: {left}"
