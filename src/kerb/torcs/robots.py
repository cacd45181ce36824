"""TORCS's own robots (berniw, bt, inferno, ...) in headless races, timed by TORCS itself.

* :func:`installed_robots` reads every robot's definition (``drivers/M/M.xml`` of the TORCS
  data: each index's driver name and car).
* :func:`resolve_robot` turns ``berniw`` (the first berniw driver in the car asked for) or
  ``berniw:2`` (index 2) into a :class:`Robot`, with an error listing what is installed.
* :func:`run_robot_race` runs a race of robots alone with ``torcs -r`` in a private ``HOME`` (no
  window, as fast as the CPU goes) and returns TORCS's result table: per car the position, laps,
  race time, best lap, top speed and damage from TORCS's results file, and for a car racing alone
  its lap times from the leader lines TORCS prints at every lap.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kerb.procs import die_with_parent
from kerb.torcs.bridge import (
    TorcsError,
    TorcsInstall,
    check_race_names,
    driver_sections,
    find_torcs,
    source_dir,
    track_category,
)

STOCK_CAR = "car1-stock1"
"""The car the SCR championship and kerb's bridge drive, which berniw and bt also drive."""
RACE_NAME = "Quick Race"
"""The race section of a robot race file (TORCS names the result table after it)."""
_LEADER_LINE = re.compile(r"Sim Time:\s*([0-9.]+)\s*\[s\],\s*Leader Laps:\s*(\d+)")


@dataclass(frozen=True)
class Robot:
    """One driver of a TORCS robot module: ``module`` and its ``idx``, name and car."""

    module: str
    idx: int
    name: str
    car: str

    @property
    def spec(self) -> str:
        """``module:idx``, what :func:`resolve_robot` reads back."""
        return f"{self.module}:{self.idx}"


def _sections(node: ET.Element) -> dict[str, ET.Element]:
    return {s.get("name", ""): s for s in node.findall("section")}


def _attr(node: ET.Element, name: str) -> str | None:
    for child in node:
        if child.tag in ("attstr", "attnum") and child.get("name") == name:
            return child.get("val")
    return None


def _parse(path: Path) -> ET.Element:
    """A TORCS params file's root (its DOCTYPE names a DTD that is never read)."""
    try:
        return ET.fromstring(path.read_bytes())
    except (OSError, ET.ParseError) as err:
        raise TorcsError(f"cannot read the TORCS file {path}: {err}") from None


def installed_robots(install: TorcsInstall | None = None) -> list[Robot]:
    """Every driver of every robot module whose definition and library are installed (kerb's
    own bridge and the human driver left out), by module then index."""
    install = install or find_torcs()
    out: list[Robot] = []
    for xml in sorted((install.data_dir / "drivers").glob("*/*.xml")):
        module = xml.parent.name
        if xml.stem != module or module in ("human", "kerb_scr"):
            continue
        if not (install.lib_dir / "drivers" / module / f"{module}.so").is_file():
            continue
        robots = _sections(_parse(xml)).get("Robots")
        index = _sections(robots).get("index") if robots is not None else None
        if index is None:
            continue
        for key, section in _sections(index).items():
            name, car = _attr(section, "name"), _attr(section, "car name")
            if key.isdigit() and name and car:
                out.append(Robot(module, int(key), name, car))
    return sorted(out, key=lambda r: (r.module, r.idx))


def resolve_robot(spec: str, robots: list[Robot], car: str | None = STOCK_CAR) -> Robot:
    """The robot of ``spec``: ``MODULE:IDX``, or ``MODULE`` for its first driver in ``car``
    (any car when ``car`` is None); ValueError naming what is installed."""
    module, _, idx = spec.strip().partition(":")
    mine = [r for r in robots if r.module == module]
    if not mine:
        names = ", ".join(sorted({r.module for r in robots})) or "none"
        raise ValueError(f"no TORCS robot {module!r} installed (robots: {names})")
    if idx:
        if not idx.isdigit():
            raise ValueError(f"bad robot {spec!r}: expected MODULE or MODULE:INDEX")
        found = [r for r in mine if r.idx == int(idx)]
        if not found:
            have = ", ".join(f"{r.idx} ({r.car})" for r in mine)
            raise ValueError(f"robot {module} has no driver {idx} (indices: {have})")
        return found[0]
    fitting = [r for r in mine if car is None or r.car == car]
    if not fitting:
        cars = ", ".join(sorted({r.car for r in mine}))
        raise ValueError(f"robot {module} drives no {car} (its cars: {cars}); name an index")
    return fitting[0]


def write_robot_race_xml(
    path: Path, track: str, category: str, laps: int, robots: list[Robot]
) -> Path:
    """A race file of ``robots`` alone on ``track`` for ``laps`` laps, from a standing start in
    the order given (``torcs/robot_race.xml.in``)."""
    if laps < 1:
        raise ValueError(f"laps must be >= 1, got {laps}")
    if not 1 <= len(robots) <= 10:
        raise ValueError(f"a race takes 1 to 10 robots, got {len(robots)}")
    check_race_names(track, category)
    drivers = driver_sections([(r.module, r.idx) for r in robots])
    fields = {
        "@TRACK@": track,
        "@CATEGORY@": category,
        "@LAPS@": str(laps),
        "@RACE@": RACE_NAME,
        "@DRIVER_LIST@": drivers,
        "@FOCUSED_MODULE@": robots[0].module,
        "@FOCUSED_IDX@": str(robots[0].idx),
    }
    text = (source_dir() / "robot_race.xml.in").read_text()
    for key, value in fields.items():
        text = text.replace(key, value)
    path.write_text(text)
    return path


def leader_lap_times(log: str) -> list[float]:
    """Lap times [s] from TORCS's ``Sim Time: T [s], Leader Laps: N`` lines (one per lap the
    leader completes): the differences of the times at which the lap count rose."""
    ends: dict[int, float] = {}
    for match in _LEADER_LINE.finditer(log):
        ends.setdefault(int(match.group(2)), float(match.group(1)))
    times, last = [], 0.0
    for lap in sorted(ends):
        if lap >= 1:
            times.append(round(ends[lap] - last, 3))
            last = ends[lap]
    return times


def parse_results(path: Path) -> list[dict[str, Any]]:
    """TORCS's result table of a race (``results-*.xml``): one entry per car in finishing order
    with ``driver``, ``module``, ``idx``, ``car``, ``position``, ``laps``, ``time_s``,
    ``best_lap_s`` (None where TORCS kept none: it writes 0, as for bt after laps with damage),
    ``top_speed_kmh`` and ``damage``."""
    ranks = [s for s in _parse(path).iter("section") if s.get("name") == "Rank"]
    if not ranks:
        raise TorcsError(f"{path} holds no result table (no Rank section)")
    out = []
    for key, car in sorted(_sections(ranks[0]).items(), key=lambda kv: int(kv[0])):

        def num(name: str, car: ET.Element = car) -> float:
            value = _attr(car, name)
            return float(value) if value is not None else float("nan")

        out.append(
            {
                "driver": _attr(car, "name"),
                "module": _attr(car, "module"),
                "idx": int(num("idx")),
                "car": _attr(car, "car"),
                "position": int(key),
                "laps": int(num("laps")),
                "time_s": num("time"),
                "best_lap_s": num("best lap time") if num("best lap time") > 0 else None,
                "top_speed_kmh": round(num("top speed") * 3.6, 2),
                "damage": int(num("dammages")),
            }
        )
    return out


def run_robot_race(
    track: str,
    robots: list[Robot],
    laps: int,
    *,
    install: TorcsInstall | None = None,
    timeout_s: float = 600.0,
) -> list[dict[str, Any]]:
    """Race ``robots`` alone on ``track`` for ``laps`` laps in headless TORCS; the result
    table of :func:`parse_results`, with ``lap_times_s`` for a robot racing alone (None in a
    race of several: TORCS prints only the leader's laps). TorcsError when TORCS fails, runs
    past ``timeout_s`` (its process group is killed) or writes no results."""
    install = install or find_torcs()
    category = track_category(track, install)
    with tempfile.TemporaryDirectory(prefix="kerb-robots-") as tmp:
        work = Path(tmp)
        home = work / "home"
        home.mkdir()
        race = write_robot_race_xml(work / "race.xml", track, category, laps, robots)
        parent = os.getpid()
        proc = subprocess.Popen(
            [str(install.launcher), "-r", str(race)],
            cwd=work,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "HOME": str(home)},
            start_new_session=True,
            preexec_fn=lambda: die_with_parent(parent),
        )
        try:
            log, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise TorcsError(f"TORCS ran past {timeout_s:g} s on {track}") from None
        files = sorted((home / ".torcs" / "results").rglob("results-*.xml"))
        if proc.returncode != 0 or not files:
            tail = "\n".join(log.splitlines()[-15:])
            raise TorcsError(
                f"TORCS ({proc.returncode}) wrote no race results on {track}; its output "
                f"ends:\n{tail}"
            )
        table = parse_results(files[-1])
    alone = leader_lap_times(log) if len(robots) == 1 else None
    return [{**row, "lap_times_s": alone} for row in table]
