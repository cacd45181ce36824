"""Nothing kerb starts outlives it: SIGKILL ``kerb torcs run`` or ``kerb serve`` at a random
moment and, within 5 s, no process of theirs is left.

``kerb torcs run`` starts TORCS's launcher script (in a new session, ``pgid == sid == its
pid``), which runs torcs-bin as its child; both are tied to kerb's life (the launcher by
``kerb.procs.die_with_parent`` between fork and exec, torcs-bin by the kerb_scr bridge, which
``KERB_SCR_DIE_WITH_PARENT=1`` asks to). ``kerb serve`` is a single process: once killed, its
UDP port is free again. The TORCS test is skipped, with the reason, where TORCS or the bridge
is not installed; the ``kerb serve`` one always runs. The kill moments come from a seeded
generator (one seed per case) so that a failure can be replayed.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from torcs_scr_client import SCRClient, action_message, parse

from kerb.torcs import bridge

SURVIVAL_S = 5.0
"""How long after the kill every process of the tree must be gone."""
START_S = 20.0
"""How long kerb has to bring TORCS (or its server) up."""


def _stat(pid: int) -> tuple[str, int, int, int, int] | None:
    """(state, ppid, pgid, sid, start time) of a live process (zombies count as dead)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rfind(")") + 2 :].split()
    if fields[0] in ("Z", "X"):
        return None
    return fields[0], int(fields[1]), int(fields[2]), int(fields[3]), int(fields[19])


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


def _all_pids() -> list[int]:
    return [int(e.name) for e in Path("/proc").iterdir() if e.name.isdigit()]


def _tree(root: int) -> dict[int, int]:
    """Live descendants of ``root`` (root included): pid -> start time (against pid reuse)."""
    stats = {pid: st for pid in _all_pids() if (st := _stat(pid)) is not None}
    out: dict[int, int] = {}
    if root in stats:
        out[root] = stats[root][4]
    grew = True
    while grew:
        grew = False
        for pid, st in stats.items():
            if pid not in out and st[1] in out:
                out[pid] = st[4]
                grew = True
    return out


def _survivors(known: dict[int, int], sessions: set[int]) -> list[str]:
    """Processes of ``known`` still alive (same start time), and any in one of ``sessions``."""
    left = []
    for pid in _all_pids():
        st = _stat(pid)
        if st is None:
            continue
        if known.get(pid) == st[4] or st[3] in sessions or st[2] in sessions:
            left.append(f"{pid} ({_comm(pid)}, state {st[0]}, ppid {st[1]}, sid {st[3]})")
    return left


def _wait_gone(known: dict[int, int], sessions: set[int], timeout_s: float) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while True:
        left = _survivors(known, sessions)
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.05)


def _wait_for(what: str, cond: Callable[[], bool], proc: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + START_S
    while not cond():
        if proc.poll() is not None:
            pytest.fail(f"kerb exited ({proc.returncode}) before {what}:\n{log.read_text()}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} after {START_S:g} s:\n{log.read_text()}")
        time.sleep(0.01)


def _kerb(args: list[str], log: Path) -> subprocess.Popen:
    # Output to a file: a pipe nobody reads after the kill must not block anything.
    with open(log, "wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "kerb.apps.cli", *args],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )


def _torcs_bin(tree: dict[int, int]) -> int | None:
    return next((pid for pid in tree if _comm(pid) == "torcs-bin"), None)


def _workdir(launcher: int) -> Path | None:
    """HeadlessRace's work folder (HOME is its home/): kerb, killed, leaves it behind."""
    try:
        environ = Path(f"/proc/{launcher}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    home = next((e[5:].decode() for e in environ if e.startswith(b"HOME=")), None)
    if home is None or Path(home).name != "home":
        return None
    workdir = Path(home).parent
    return workdir if workdir.name.startswith("kerb-torcs-") else None


@pytest.mark.usefixtures("torcs_install", "no_leftover_torcs")
@pytest.mark.parametrize(
    ("seed", "window_s", "driving"),
    [(0, 0.0, False), (1, 1.5, False), (2, 1.5, False), (3, 1.5, True)],
)
def test_sigkill_of_kerb_torcs_run_leaves_no_torcs(
    seed: int, window_s: float, driving: bool, port_base: int, tmp_path: Path
) -> None:
    """SIGKILL ``kerb torcs run`` up to ``window_s`` after torcs-bin appears (0: at once, often
    before torcs-bin has loaded the bridge; with a client driving or not): the launcher and
    torcs-bin are gone within 5 s."""
    rng = random.Random(seed)
    log = tmp_path / "kerb.log"
    args = ["torcs", "run", "--track", "g-track-1", "--port", str(port_base), "--laps", "5"]
    # The safety net (TORCS quits after this long without a datagram) is far beyond the check.
    args += ["--idle-exit", "60"]
    proc = _kerb(args, log)
    known: dict[int, int] = {}
    sessions: set[int] = set()
    workdirs: list[Path] = []
    try:
        poll = 0.0 if window_s == 0 else 0.01
        deadline = time.monotonic() + START_S
        while _torcs_bin(tree := _tree(proc.pid)) is None:
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"no torcs-bin under kerb (exit {proc.poll()}):\n{log.read_text()}")
            time.sleep(poll)
        known.update(tree)
        delay = rng.uniform(0.0, window_s)
        t_kill = time.monotonic() + delay
        launchers = [pid for pid in tree if pid != proc.pid and _stat(pid)[3] == pid]  # type: ignore[index]
        assert launchers, f"no session leader (TORCS's launcher) under kerb: {tree}"
        sessions.update(launchers)
        workdirs += [w for pid in launchers if (w := _workdir(pid)) is not None]
        if driving:
            _wait_for("the kerb torcs run banner", lambda: "runs g-track-1" in log.read_text(),
                      proc, log)  # fmt: skip
            with SCRClient(port_base, timeout_s=2.0) as client:
                client.identify()
                while time.monotonic() < t_kill:
                    parse(client.recv())
                    client.send(action_message(accel=0.5, gear=1.0))
                known.update(_tree(proc.pid))
                proc.kill()
        else:
            while time.monotonic() < t_kill:
                known.update(_tree(proc.pid))  # whatever the launcher starts meanwhile
                time.sleep(0.01)
            proc.kill()
        proc.wait(timeout=5)
        left = _wait_gone(known, sessions, SURVIVAL_S)
        torcs_log = "".join(
            (w / "torcs.log").read_text(errors="replace")
            for w in workdirs
            if (w / "torcs.log").is_file()
        )
        phase = "race" if bridge._READY_LINE in torcs_log else "before the bridge listened"
        assert not left, (
            f"killed kerb {delay:.3f} s after torcs-bin appeared ({phase}); still alive "
            f"{SURVIVAL_S:g} s later: {left}"
        )
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        for pgid in sessions:  # clean up after a failure, so that other tests are not hit
            bridge._killpg(pgid, signal.SIGKILL)
        for pid, start in known.items():
            if (st := _stat(pid)) is not None and st[4] == start:
                bridge._kill(pid, signal.SIGKILL)
        for w in workdirs:
            shutil.rmtree(w, ignore_errors=True)


@pytest.mark.parametrize(("seed", "driving"), [(0, False), (1, True)])
def test_sigkill_of_kerb_serve_leaves_nothing(
    seed: int, driving: bool, port_base: int, tmp_path: Path
) -> None:
    """``kerb serve`` is one process: SIGKILLed 0..1 s after its banner (with a client or not),
    nothing of it is left within 5 s and its UDP port is free again."""
    rng = random.Random(seed)
    log = tmp_path / "kerb.log"
    proc = _kerb(["serve", "--port", str(port_base), "--track", "oval"], log)
    known: dict[int, int] = {}
    try:
        _wait_for("the kerb serve banner", lambda: "UDP 127.0.0.1" in log.read_text(), proc, log)
        tree = _tree(proc.pid)
        assert list(tree) == [proc.pid], f"kerb serve started children: {tree}"
        known.update(tree)
        delay = rng.uniform(0.0, 1.0)
        t_kill = time.monotonic() + delay
        if driving:
            with SCRClient(port_base, timeout_s=2.0) as client:
                client.identify()
                while time.monotonic() < t_kill:
                    parse(client.recv())
                    client.send(action_message(accel=0.5, gear=1.0))
                known.update(_tree(proc.pid))
                proc.kill()
        else:
            time.sleep(delay)
            known.update(_tree(proc.pid))
            proc.kill()
        proc.wait(timeout=5)
        left = _wait_gone(known, set(), SURVIVAL_S)
        assert not left, f"killed kerb serve after {delay:.3f} s; still alive: {left}"
        deadline = time.monotonic() + SURVIVAL_S
        while not bridge.port_free("127.0.0.1", port_base) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert bridge.port_free("127.0.0.1", port_base), f"UDP port {port_base} still bound"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
