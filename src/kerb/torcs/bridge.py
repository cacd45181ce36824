"""Real TORCS (Debian's torcs 1.3.7) with kerb's SCR bridge: find, build, install, run headless.

The bridge is the TORCS robot module ``kerb_scr`` (sources in the repository's ``torcs/``
folder, GPL-2.0-or-later): car ``i`` of a race listens on UDP ``127.0.0.1:port + i`` and speaks
the SCR protocol, so any SCR client (kerb's ``kerb/TorcsSCR-v0``, gym_torcs-style clients) drives
real TORCS. TORCS runs headless with ``torcs -r RACE.xml`` (command-line mode: no window, no
OpenGL, no keystrokes) and simulates as fast as the client answers.

* :func:`find_torcs` locates the installation (launcher, libraries, data) or raises
  :class:`TorcsError` with what to install. ``KERB_TORCS_ROOT=DIR`` makes every search (these
  and the robot API and plib headers) look only under DIR as if it were ``/``: an empty DIR
  hides an installed TORCS (``.ci/run`` runs the TORCS tests once more so, to check that they
  skip).
* :func:`install_bridge` fetches the robot API headers if needed (``torcs/get-headers.sh``),
  builds the module with ``make`` and installs it where TORCS looks for drivers.
* :func:`write_race_xml` writes a race file from ``torcs/race.xml.in``.
* :class:`HeadlessRace` starts TORCS with the bridge in its own process group and always kills
  that group on exit: ``with HeadlessRace("g-track-1") as race: ... race.ports``. TORCS also
  dies with the process that started it, whatever killed that (SIGKILL included; Linux).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from kerb.errors import KerbError
from kerb.procs import die_with_parent
from kerb.sim.torcs_xml import TORCS_ROOT_ENV

MODULE = "kerb_scr"
"""The robot module's name: ``drivers/kerb_scr/kerb_scr.so``."""
DEFAULT_PORT = 3001
"""UDP port of car 0 (car i listens on DEFAULT_PORT + i), as SCR's championship server."""
DEFAULT_HOST = "127.0.0.1"
MAX_CARS = 10
"""Cars one robot module can drive in a race (TORCS's limit of interfaces per module)."""
DEFAULT_RACES = 1000
"""Races a race file lists by default: the number of ``(meta 1)`` restarts one TORCS serves."""

_LAUNCHERS = ("/usr/games/torcs", "/usr/local/games/torcs", "/usr/bin/torcs")
_LIB_DIRS = ("/usr/lib/x86_64-linux-gnu/torcs", "/usr/lib/torcs", "/usr/local/lib/torcs")
_DATA_DIRS = ("/usr/share/games/torcs", "/usr/local/share/games/torcs", "/usr/share/torcs")
_SYSTEM_INCLUDE = "/usr/local/include/torcs"
"""Where the robot API headers go as root (shared by every checkout of the machine)."""
_PLIB_HEADER = "/usr/include/plib/sg.h"
_READY_LINE = "listening on UDP"
"""What the bridge prints once a car's socket is bound (its client's init then queues there)."""
CAR_LOG = "cars.jsonl"
"""The bridge's car log in a race's work folder (see :meth:`HeadlessRace.car_log`)."""


class TorcsError(KerbError, RuntimeError):
    """TORCS, the robot API headers or the bridge are missing, or TORCS did not start."""


@dataclass(frozen=True)
class TorcsInstall:
    """Where an installed TORCS keeps its parts."""

    launcher: Path
    """The ``torcs`` launcher script (Debian: /usr/games/torcs)."""
    lib_dir: Path
    """torcs-bin, lib/ (libtgf, librobottools, ...), drivers/ and modules/."""
    data_dir: Path
    """tracks/, cars/, config/ and the robots' definitions under drivers/."""

    @property
    def module_path(self) -> Path:
        """Where TORCS loads the bridge from."""
        return self.lib_dir / "drivers" / MODULE / f"{MODULE}.so"

    @property
    def robot_xml_path(self) -> Path:
        """The bridge's robot definition (names, car model of its 10 cars)."""
        return self.data_dir / "drivers" / MODULE / f"{MODULE}.xml"

    def bridge_installed(self) -> bool:
        return self.module_path.is_file() and self.robot_xml_path.is_file()

    def tracks(self) -> dict[str, str]:
        """Installed tracks: name -> category (the folder under tracks/: road, oval, dirt)."""
        out: dict[str, str] = {}
        root = self.data_dir / "tracks"
        if root.is_dir():
            for xml in sorted(root.glob("*/*/*.xml")):
                if xml.stem == xml.parent.name:
                    out.setdefault(xml.stem, xml.parent.parent.name)
        return out


def torcs_root() -> Path | None:
    """``$KERB_TORCS_ROOT``: the directory every TORCS search treats as ``/`` (None: unset)."""
    root = os.environ.get(TORCS_ROOT_ENV)
    return Path(root) if root else None


def rooted(path: str) -> str:
    """A standard location, under ``$KERB_TORCS_ROOT`` when that is set."""
    root = torcs_root()
    return str(root / path.lstrip("/")) if root is not None else path


def find_torcs() -> TorcsInstall:
    """The installed TORCS (``KERB_TORCS_LAUNCHER``, ``KERB_TORCS_LIBDIR``, ``KERB_TORCS_DATADIR``
    override the search; ``KERB_TORCS_ROOT`` moves the standard locations under it and skips
    ``$PATH``); raises :class:`TorcsError` naming what is missing."""
    on_path = shutil.which("torcs") if torcs_root() is None else None
    launcher = _first(
        [os.environ.get("KERB_TORCS_LAUNCHER"), on_path, *map(rooted, _LAUNCHERS)],
        lambda p: p.is_file() and os.access(p, os.X_OK),
    )
    lib_dir = _first(
        [
            os.environ.get("KERB_TORCS_LIBDIR"),
            *map(rooted, _LIB_DIRS),
            *_globbed(rooted("/usr/lib/*/torcs")),
        ],
        lambda p: (p / "torcs-bin").is_file(),
    )
    data_dir = _first(
        [os.environ.get("KERB_TORCS_DATADIR"), *map(rooted, _DATA_DIRS)],
        lambda p: (p / "tracks").is_dir() and (p / "cars").is_dir(),
    )
    missing = [
        what
        for what, found in (
            ("the torcs launcher", launcher),
            ("torcs-bin and its libraries", lib_dir),
            ("the TORCS data (tracks, cars)", data_dir),
        )
        if found is None
    ]
    if missing:
        root = torcs_root()
        where = f" under {TORCS_ROOT_ENV}={root}" if root is not None else ""
        raise TorcsError(
            f"TORCS is not installed (not found{where}: {', '.join(missing)}): "
            "apt-get install torcs (Debian's torcs 1.3.7 and torcs-data)"
        )
    assert launcher and lib_dir and data_dir
    return TorcsInstall(launcher, lib_dir, data_dir)


def _first(candidates: Sequence[str | None], ok) -> Path | None:  # noqa: ANN001
    for c in candidates:
        if c and ok(Path(c)):
            return Path(c)
    return None


def _globbed(pattern: str) -> list[str]:
    """Absolute paths matching an absolute glob pattern, sorted."""
    return sorted(str(p) for p in Path("/").glob(pattern.lstrip("/")))


def source_dir() -> Path:
    """The bridge's sources: ``KERB_TORCS_SRC`` or the ``torcs/`` folder of this checkout."""
    env = os.environ.get("KERB_TORCS_SRC")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[3] / "torcs")
    for c in candidates:
        if (c / "Makefile").is_file() and (c / "race.xml.in").is_file():
            return c
    raise TorcsError(
        "the bridge's sources (torcs/Makefile, torcs/race.xml.in) were not found: run from a kerb "
        "checkout or set KERB_TORCS_SRC to its torcs/ folder"
    )


def default_include_dir(src: Path) -> Path:
    """Where the robot API headers go: ``TORCS_INCLUDE``, else /usr/local/include/torcs as root
    (shared by every checkout of the machine) or under ``KERB_TORCS_ROOT`` when that is set,
    else ``torcs/build/include``."""
    env = os.environ.get("TORCS_INCLUDE")
    if env:
        return Path(env)
    if os.geteuid() == 0 or torcs_root() is not None:
        return Path(rooted(_SYSTEM_INCLUDE))
    return src / "build" / "include"


def plib_present() -> bool:
    """True when plib's ``sg.h`` (which TORCS's ``car.h`` includes) is installed."""
    return Path(rooted(_PLIB_HEADER)).is_file()


def headers_present(include_dir: Path) -> bool:
    return (
        all(
            (include_dir / name).is_file()
            for name in (
                "car.h",
                "robot.h",
                "track.h",
                "raceman.h",
                "robottools.h",
                "tgf.h",
                "osspec.h",
            )
        )
        and (include_dir / "tmath" / "linalg_t.h").is_file()
    )


def _run(cmd: Sequence[str], cwd: Path, timeout_s: float, what: str) -> str:
    try:
        proc = subprocess.run(
            list(cmd),
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except FileNotFoundError as err:
        raise TorcsError(f"{what}: {err.filename} not found") from err
    except subprocess.TimeoutExpired as err:
        raise TorcsError(f"{what}: timed out after {timeout_s:.0f} s") from err
    out = (proc.stdout or "") + (proc.stderr or "")
    if proc.returncode != 0:
        tail = "\n".join(out.strip().splitlines()[-15:])
        raise TorcsError(f"{what} failed (exit {proc.returncode}):\n{tail}")
    return out


def install_bridge(
    src: Path | None = None,
    include_dir: Path | None = None,
    fetch_headers: bool = True,
    timeout_s: float = 1800.0,
) -> TorcsInstall:
    """Build ``kerb_scr.so`` and install it (and its robot definition) into the TORCS found by
    :func:`find_torcs`. Fetches the headers with ``get-headers.sh`` when they are missing and
    ``fetch_headers``; raises :class:`TorcsError` with the reason otherwise."""
    install = find_torcs()
    src = src or source_dir()
    include_dir = include_dir or default_include_dir(src)
    for tool in ("make", "g++"):
        if shutil.which(tool) is None:
            raise TorcsError(f"{tool} not found: apt-get install build-essential")
    if not plib_present():
        raise TorcsError(
            "the plib headers (car.h needs <plib/sg.h>) are missing: apt-get install libplib-dev"
        )
    if not headers_present(include_dir):
        if not fetch_headers:
            raise TorcsError(
                f"the TORCS robot API headers are not in {include_dir}: run "
                f"{src / 'get-headers.sh'} {include_dir} (it downloads Debian's torcs source "
                "package)"
            )
        _run(
            ["bash", str(src / "get-headers.sh"), str(include_dir)],
            src,
            timeout_s,
            "get-headers.sh",
        )
    make_vars = [
        f"TORCS_INCLUDE={include_dir}",
        f"TORCS_LIBDIR={install.lib_dir}",
        f"TORCS_DATADIR={install.data_dir}",
    ]
    _run(["make", "-C", str(src), "all", *make_vars], src, timeout_s, "make")
    _run(["make", "-C", str(src), "install", *make_vars], src, timeout_s, "make install")
    if not install.bridge_installed():
        raise TorcsError(f"make install ran but {install.module_path} is missing")
    return install


def track_category(track: str, install: TorcsInstall | None = None) -> str:
    """The category (road, oval, dirt) of an installed TORCS track, as its race file needs."""
    install = install or find_torcs()
    tracks = install.tracks()
    if track not in tracks:
        names = ", ".join(sorted(tracks)) or "none"
        raise TorcsError(f"TORCS track {track!r} is not installed (installed: {names})")
    return tracks[track]


def check_race_names(track: str, category: str) -> None:
    """ValueError unless ``track`` and ``category`` can go into a race file as they are."""
    for name, value in (("track", track), ("category", category)):
        if not value or any(c in value for c in '<>&"/'):
            raise ValueError(f"bad {name} {value!r}")


def driver_sections(grid: Sequence[tuple[str, int]]) -> str:
    """The race file's driver sections of (robot module, index) pairs, in grid order."""
    return "\n".join(
        f'    <section name="{k + 1}"><attnum name="idx" val="{idx}"/>'
        f'<attstr name="module" val="{module}"/></section>'
        for k, (module, idx) in enumerate(grid)
    )


def write_race_xml(
    path: Path,
    track: str,
    category: str,
    laps: int = 1,
    cars: int = 1,
    races: int = DEFAULT_RACES,
    template: Path | None = None,
    robots: Sequence[tuple[str, int]] = (),
) -> Path:
    """Write a race file: ``cars`` kerb_scr cars (indices 0..cars-1) on ``track`` for ``laps``
    laps, the practice race listed ``races`` times (one per restart); ``robots`` (TORCS robot
    module, index) start in front of them, in that order."""
    if not 1 <= cars <= MAX_CARS:
        raise ValueError(f"cars must be in 1..{MAX_CARS}, got {cars}")
    if cars + len(robots) > MAX_CARS:
        raise ValueError(f"at most {MAX_CARS} cars in all, got {cars} + {len(robots)} robots")
    for module, idx in robots:
        if not module.replace("_", "").isalnum() or idx < 0:
            raise ValueError(f"bad robot {module!r} index {idx}")
    if laps < 1:
        raise ValueError(f"laps must be >= 1, got {laps}")
    if races < 1:
        raise ValueError(f"races must be >= 1, got {races}")
    check_race_names(track, category)
    text = (template or source_dir() / "race.xml.in").read_text()
    race_list = "\n".join(
        f'    <section name="{i}"><attstr name="name" val="Practice"/></section>'
        for i in range(1, races + 1)
    )
    grid = [*robots, *((MODULE, i) for i in range(cars))]
    driver_list = driver_sections(grid)
    fields = {
        "@TRACK@": track,
        "@CATEGORY@": category,
        "@LAPS@": str(laps),
        "@RACES@": str(races),
        "@RACE_LIST@": race_list,
        "@DRIVER_LIST@": driver_list,
        "@GRID_ROWS@": "1" if len(grid) == 1 else "2",
        "@GRID_DISTANCE@": "100",
    }
    for key, value in fields.items():
        text = text.replace(key, value)
    path = Path(path)
    path.write_text(text)
    return path


def port_free(host: str, port: int) -> bool:
    """True when nothing is bound to UDP host:port."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


class HeadlessRace:
    """TORCS running one race file headless with the bridge, in its own process group.

    ``start()`` (or entering the ``with`` block) writes the race file into a fresh work folder
    (which also holds TORCS's ``HOME/.torcs``), launches ``torcs -r race.xml`` and returns once
    every car's socket is bound (a client's init queues there: the bridge reads it when the
    race starts; with several cars it identifies car 0's client first, then car 1's, ...).
    ``stop()`` (or leaving the block, also on errors and Ctrl-C) kills the whole process
    group: SIGTERM, then SIGKILL after ``stop_timeout_s``.

    When the starting process dies without ``stop()`` (SIGKILL, a crash), TORCS dies with it
    (Linux): the launcher asks for SIGKILL on its parent's death between fork and exec
    (:func:`kerb.procs.die_with_parent`) and the bridge, told so by
    ``KERB_SCR_DIE_WITH_PARENT=1``, asks the same for torcs-bin when TORCS loads it (and quits
    at once if the launcher is already gone). Linux sends that signal when the *thread* that
    started the child ends, so this holds for races started from the main thread (as kerb's
    commands do); one started from another thread is not tied to its starter's life (it still
    has ``stop()`` and ``idle_exit_s``).

    ``timeout_ms``: how long the bridge waits for each answer (None: for every answer, SCR's
    lockstep; a number: TORCS's behaviour, the previous actions stay in force).
    ``idle_exit_s``: TORCS quits by itself after that long without a client datagram (0: never),
    a safety net against orphans. ``races``: the restarts one TORCS serves (see race.xml.in).
    """

    def __init__(
        self,
        track: str = "g-track-1",
        laps: int = 1,
        port: int = DEFAULT_PORT,
        cars: int = 1,
        host: str = DEFAULT_HOST,
        timeout_ms: int | None = None,
        races: int = DEFAULT_RACES,
        idle_exit_s: float = 0.0,
        client_id: str = "SCR",
        start_timeout_s: float = 30.0,
        stop_timeout_s: float = 5.0,
        workdir: Path | None = None,
        install: TorcsInstall | None = None,
        env: Mapping[str, str] | None = None,
        verbose: bool = False,
        robots: Sequence[tuple[str, int]] = (),
    ) -> None:
        # Argument errors first, before anything looks for TORCS (start() does that).
        if not 1 <= port <= 65535 - MAX_CARS:
            raise ValueError(f"port must be in 1..{65535 - MAX_CARS}, got {port}")
        if laps < 1:
            raise ValueError(f"laps must be >= 1, got {laps}")
        if not 1 <= cars <= MAX_CARS:
            raise ValueError(f"cars must be in 1..{MAX_CARS}, got {cars}")
        if cars + len(robots) > MAX_CARS:
            raise ValueError(f"at most {MAX_CARS} cars in all, got {cars} + {len(robots)} robots")
        if races < 1:
            raise ValueError(f"races (restarts + 1) must be >= 1, got {races}")
        if timeout_ms is not None and timeout_ms < 0:
            raise ValueError(
                f"timeout_ms must be >= 0 or None (wait for every answer), got {timeout_ms}"
            )
        if not idle_exit_s >= 0:
            raise ValueError(f"idle_exit_s must be >= 0 s (0: never), got {idle_exit_s}")
        if not track or any(c in track for c in '<>&"/'):
            raise ValueError(f"bad track name {track!r}")
        self.track = track
        self.laps = laps
        self.port = port
        self.cars = cars
        self.host = host
        self.timeout_ms = timeout_ms
        self.races = races
        self.idle_exit_s = idle_exit_s
        self.client_id = client_id
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.install = install
        self.verbose = verbose
        self.robots = tuple((str(m), int(i)) for m, i in robots)
        self._extra_env = dict(env or {})
        self._workdir_arg = workdir
        self.workdir: Path | None = None
        self._own_workdir = False
        self.proc: subprocess.Popen[bytes] | None = None
        self._log = None

    @property
    def ports(self) -> list[int]:
        """UDP ports of the cars, car i on port + i."""
        return [self.port + i for i in range(self.cars)]

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    @property
    def log_path(self) -> Path | None:
        return self.workdir / "torcs.log" if self.workdir else None

    def log_text(self) -> str:
        """TORCS's output so far (stdout and stderr)."""
        path = self.log_path
        if path is None or not path.is_file():
            return ""
        return path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> HeadlessRace:
        install = self.install or find_torcs()
        self.install = install
        if not install.bridge_installed():
            raise TorcsError(
                f"the kerb_scr bridge is not installed in TORCS ({install.module_path} missing): "
                "run `kerb torcs install`"
            )
        category = track_category(self.track, install)
        busy = [p for p in self.ports if not port_free(self.host, p)]
        if busy:
            raise TorcsError(
                f"UDP port(s) {busy} on {self.host} are in use (another TORCS or server?)"
            )
        if self._workdir_arg is None:
            _remove_stale_workdirs()
            self.workdir = Path(tempfile.mkdtemp(prefix=f"{_WORKDIR_PREFIX}{os.getpid()}-"))
            self._own_workdir = True
        else:
            self.workdir = Path(self._workdir_arg)
            self.workdir.mkdir(parents=True, exist_ok=True)
        home = self.workdir / "home"
        home.mkdir(exist_ok=True)
        (self.workdir / CAR_LOG).unlink(missing_ok=True)  # a reused work folder: this race's only
        race_xml = write_race_xml(
            self.workdir / "race.xml", self.track, category, self.laps, self.cars, self.races,
            robots=self.robots,
        )  # fmt: skip
        env = dict(os.environ)
        env.update(
            {
                "HOME": str(home),
                "KERB_SCR_HOST": self.host,
                "KERB_SCR_PORT": str(self.port),
                "KERB_SCR_ID": self.client_id,
                "KERB_SCR_TIMEOUT_MS": str(-1 if self.timeout_ms is None else int(self.timeout_ms)),
                "KERB_SCR_RACES": str(self.races),
                "KERB_SCR_IDLE_EXIT_S": f"{self.idle_exit_s:g}",
                "KERB_SCR_VERBOSE": "1" if self.verbose else "0",
                "KERB_SCR_DIE_WITH_PARENT": "1",
                "KERB_SCR_CARLOG": str(self.workdir / CAR_LOG),
            }
        )
        env.update(self._extra_env)
        # Linux signals a child when the thread that forked it ends: only the main thread's
        # children can be tied to the process's life without dying with a worker thread.
        parent = os.getpid()
        tie = threading.current_thread() is threading.main_thread()
        self._log = open(self.workdir / "torcs.log", "wb")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(
            [str(install.launcher), "-r", str(race_xml)],
            cwd=self.workdir,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=(lambda: die_with_parent(parent)) if tie else None,
        )
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def car_log(self) -> list[dict[str, Any]]:
        """The bridge's car log so far (``KERB_SCR_CARLOG``): one record per lap any car of the
        race completed (``event`` ``lap``) and one per car at a race's end (``end``), with
        ``race``, ``time_s``, ``car``, ``driver``, ``module``, ``laps`` (done), ``last_lap_s``,
        ``best_lap_s``, ``damage``, ``position`` and ``off_track_s``."""
        path = None if self.workdir is None else self.workdir / CAR_LOG
        if path is None or not path.is_file():
            return []
        out = []
        for line in path.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            text = self.log_text()
            if text.count(_READY_LINE) >= self.cars:
                return
            if self.proc is not None and self.proc.poll() is not None:
                tail = "\n".join(text.strip().splitlines()[-15:])
                raise TorcsError(
                    f"TORCS exited (code {self.proc.returncode}) before the race:\n{tail}"
                )
            if time.monotonic() > deadline:
                tail = "\n".join(text.strip().splitlines()[-15:])
                raise TorcsError(
                    f"TORCS did not reach the race in {self.start_timeout_s:g} s:\n{tail}"
                )
            time.sleep(0.02)

    def group_pids(self) -> list[int]:
        """Processes of TORCS's process group (the launcher script and torcs-bin)."""
        if self.proc is None:
            return []
        return _group_members(self.proc.pid)

    def rss_kib(self) -> int:
        """Resident memory of TORCS's process group [KiB]."""
        total = 0
        for pid in self.group_pids():
            try:
                for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
            except (OSError, ValueError):
                continue
        return total

    def wait(self, timeout_s: float) -> int | None:
        """Wait up to timeout_s for TORCS to exit; its exit code, or None if still running."""
        if self.proc is None:
            return None
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self) -> None:
        """Kill TORCS's process group (SIGTERM, then SIGKILL) and remove the work folder."""
        proc = self.proc
        if proc is not None:
            pgid = proc.pid
            # First the launcher's children (torcs-bin): the launcher script then reaps them
            # and exits by itself, so no zombie is left to init. Then the whole group.
            for pid in _group_members(pgid):
                if pid != pgid:
                    _kill(pid, signal.SIGTERM)
            for sig in (signal.SIGTERM, signal.SIGKILL):
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=self.stop_timeout_s)
                deadline = time.monotonic() + self.stop_timeout_s
                while _group_members(pgid) and time.monotonic() < deadline:
                    time.sleep(0.01)
                if proc.poll() is not None and not _group_members(pgid):
                    break
                _killpg(pgid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=self.stop_timeout_s)
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._own_workdir and self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)
            self._own_workdir = False

    def __enter__(self) -> HeadlessRace:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


_WORKDIR_PREFIX = "kerb-torcs-"


def _remove_stale_workdirs() -> None:
    """Remove the work folders of kerb processes that died without removing theirs (SIGKILL):
    ``kerb-torcs-<pid>-*`` in the temporary directory whose pid is not running."""
    for path in Path(tempfile.gettempdir()).glob(f"{_WORKDIR_PREFIX}*-*"):
        owner = path.name[len(_WORKDIR_PREFIX) :].split("-", 1)[0]
        if not owner.isdigit() or not path.is_dir():
            continue
        try:
            os.kill(int(owner), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except PermissionError:
            continue  # another user's live process


def _kill(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.kill(pid, sig)


def _killpg(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


def _group_members(pgid: int) -> list[int]:
    """Live (non-zombie) processes whose process group is pgid."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # Fields after the command (which may hold spaces) start after the last ')'.
        fields = stat[stat.rfind(")") + 2 :].split()
        if len(fields) > 2 and fields[0] != "Z" and int(fields[2]) == pgid:
            out.append(int(entry.name))
    return out


def torcs_processes() -> list[tuple[int, str]]:
    """(pid, command line) of the machine's running torcs processes (as ``pgrep -a torcs``)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            comm = (entry / "comm").read_text().strip()
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        state = stat[stat.rfind(")") + 2 :].split()[:1]
        if "torcs" in comm and state != ["Z"]:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            out.append((int(entry.name), cmdline.strip()))
    return out
