"""The bridge's Python helpers and C++ unit tests, without running TORCS."""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from kerb.apps.cli.torcs import add_torcs_parser
from kerb.sim import torcs_xml
from kerb.torcs import bridge


def _parse_race(path: Path) -> ET.Element:
    text = re.sub(r"<!DOCTYPE[^>]*>", "", path.read_text())
    return ET.fromstring(text)


def _section(root: ET.Element, *names: str) -> ET.Element:
    node = root
    for name in names:
        found = [s for s in node.findall("section") if s.get("name") == name]
        assert found, f"no section {'/'.join(names)}"
        node = found[0]
    return node


def _val(section: ET.Element, tag: str, name: str) -> str:
    for el in section.findall(tag):
        if el.get("name") == name:
            return el.get("val", "")
    raise AssertionError(f"no {tag} {name}")


def test_race_xml_holds_track_laps_drivers_and_races(tmp_path: Path) -> None:
    path = bridge.write_race_xml(
        tmp_path / "race.xml", "g-track-1", "road", laps=3, cars=2, races=4
    )
    root = _parse_race(path)
    track = _section(root, "Tracks", "1")
    assert _val(track, "attstr", "name") == "g-track-1"
    assert _val(track, "attstr", "category") == "road"
    races = _section(root, "Races").findall("section")
    assert len(races) == 4
    assert all(_val(r, "attstr", "name") == "Practice" for r in races)
    practice = _section(root, "Practice")
    assert _val(practice, "attnum", "laps") == "3"
    assert _val(practice, "attstr", "display mode") == "results only"
    drivers = _section(root, "Drivers").findall("section")
    assert [(_val(d, "attstr", "module"), _val(d, "attnum", "idx")) for d in drivers] == [
        ("kerb_scr", "0"),
        ("kerb_scr", "1"),
    ]
    assert re.search(r"@[A-Z_]+@", path.read_text()) is None  # every field filled in


@pytest.mark.parametrize(
    "kwargs",
    [{"laps": 0}, {"cars": 0}, {"cars": 11}, {"races": 0}, {"track": "a<b"}, {"category": ""}],
)
def test_race_xml_rejects_bad_values(tmp_path: Path, kwargs: dict) -> None:
    args = {"track": "g-track-1", "category": "road"} | kwargs
    with pytest.raises(ValueError):
        bridge.write_race_xml(tmp_path / "race.xml", **args)


def _fake_install(tmp_path: Path) -> bridge.TorcsInstall:
    lib = tmp_path / "lib"
    data = tmp_path / "data"
    (lib / "drivers").mkdir(parents=True)
    for cat, name in (("road", "g-track-1"), ("oval", "michigan"), ("dirt", "dirt-1")):
        d = data / "tracks" / cat / name
        d.mkdir(parents=True)
        (d / f"{name}.xml").write_text("<params/>")
    (data / "cars").mkdir()
    launcher = tmp_path / "torcs"
    launcher.write_text("#!/bin/sh\nexit 1\n")
    launcher.chmod(0o755)
    return bridge.TorcsInstall(launcher, lib, data)


def test_track_categories_come_from_the_installed_data(tmp_path: Path) -> None:
    install = _fake_install(tmp_path)
    assert install.tracks() == {"dirt-1": "dirt", "g-track-1": "road", "michigan": "oval"}
    assert bridge.track_category("michigan", install) == "oval"
    with pytest.raises(bridge.TorcsError, match="not installed"):
        bridge.track_category("no-such-track", install)


def test_missing_torcs_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(bridge, "_LAUNCHERS", ())
    monkeypatch.setattr(bridge, "_LIB_DIRS", ())
    monkeypatch.setattr(bridge, "_DATA_DIRS", ())
    monkeypatch.setattr(bridge, "_globbed", lambda pattern: [])
    monkeypatch.setattr(bridge.shutil, "which", lambda name: None)
    for var in ("KERB_TORCS_LAUNCHER", "KERB_TORCS_LIBDIR", "KERB_TORCS_DATADIR"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(bridge.TorcsError, match="apt-get install torcs"):
        bridge.find_torcs()


def test_env_overrides_find_an_installation(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    fake = _fake_install(tmp_path)
    (fake.lib_dir / "torcs-bin").write_text("")
    monkeypatch.setenv("KERB_TORCS_LAUNCHER", str(fake.launcher))
    monkeypatch.setenv("KERB_TORCS_LIBDIR", str(fake.lib_dir))
    monkeypatch.setenv("KERB_TORCS_DATADIR", str(fake.data_dir))
    assert bridge.find_torcs() == fake
    assert not fake.bridge_installed()


def test_torcs_root_hides_an_installation_or_finds_one_under_it(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """KERB_TORCS_ROOT=DIR: every search (launcher, libraries, data, headers, plib, the
    simulator's torcs-data tracks) looks only under DIR, as if it were /."""
    for var in (
        "KERB_TORCS_LAUNCHER", "KERB_TORCS_LIBDIR", "KERB_TORCS_DATADIR", "TORCS_INCLUDE",
        torcs_xml.TORCS_DATA_ENV,
    ):  # fmt: skip
        monkeypatch.delenv(var, raising=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.setenv(torcs_xml.TORCS_ROOT_ENV, str(empty))
    with pytest.raises(bridge.TorcsError, match=f"not found under KERB_TORCS_ROOT={empty}"):
        bridge.find_torcs()
    assert torcs_xml.torcs_data_dirs() == [] and torcs_xml.find_torcs_track("g-track-1") is None
    include = bridge.default_include_dir(bridge.source_dir())
    assert include == empty / "usr" / "local" / "include" / "torcs"
    assert not bridge.headers_present(include) and not bridge.plib_present()
    # A TORCS laid out under the root as Debian installs it.
    root = tmp_path / "root"
    launcher = root / "usr" / "games" / "torcs"
    lib = root / "usr" / "lib" / "x86_64-linux-gnu" / "torcs"
    data = root / "usr" / "share" / "games" / "torcs"
    launcher.parent.mkdir(parents=True)
    launcher.write_text("#!/bin/sh\nexit 1\n")
    launcher.chmod(0o755)
    lib.mkdir(parents=True)
    (lib / "torcs-bin").write_text("")
    xml = data / "tracks" / "road" / "g-track-1" / "g-track-1.xml"
    xml.parent.mkdir(parents=True)
    xml.write_text("<params/>")
    (data / "cars").mkdir()
    monkeypatch.setenv(torcs_xml.TORCS_ROOT_ENV, str(root))
    assert bridge.find_torcs() == bridge.TorcsInstall(launcher, lib, data)
    assert torcs_xml.torcs_data_dirs() == [data]
    assert torcs_xml.find_torcs_track("g-track-1") == xml
    # Explicit locations still apply.
    monkeypatch.setenv(torcs_xml.TORCS_DATA_ENV, str(tmp_path / "nowhere"))
    assert torcs_xml.torcs_data_dirs() == []
    monkeypatch.setenv("KERB_TORCS_LAUNCHER", str(empty))  # not an executable
    assert bridge.find_torcs().launcher == launcher


def test_a_race_without_the_bridge_says_how_to_install_it(tmp_path: Path) -> None:
    race = bridge.HeadlessRace("g-track-1", install=_fake_install(tmp_path))
    with pytest.raises(bridge.TorcsError, match="kerb torcs install"):
        race.start()
    assert race.proc is None


def test_bad_port_is_refused() -> None:
    with pytest.raises(ValueError, match="port"):
        bridge.HeadlessRace(port=65530)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kerb")
    add_torcs_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def test_torcs_subcommands_parse() -> None:
    args = _parser().parse_args(["torcs", "run", "--track", "g-track-1", "--port", "3005"])
    assert (args.track, args.port, args.laps, args.cars, args.timeout_ms) == (
        "g-track-1",
        3005,
        1,
        1,
        None,
    )
    assert args.func.__name__ == "cmd_torcs_run"
    args = _parser().parse_args(["torcs", "install", "--no-fetch"])
    assert args.no_fetch and args.func.__name__ == "cmd_torcs_install"


def test_torcs_status_json(capsys: pytest.CaptureFixture[str]) -> None:
    args = _parser().parse_args(["torcs", "status", "--json"])
    assert args.func(args) == 0
    info = json.loads(capsys.readouterr().out)
    assert {"torcs_installed", "bridge_installed", "headers"} <= set(info)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--laps", "0"], "laps must be >= 1"),
        (["--cars", "11"], "cars must be in 1..10"),
        (["--restarts", "-1"], "races (restarts + 1) must be >= 1"),
        (["--port", "65530"], "port must be in"),
        (["--idle-exit", "-1"], "idle_exit_s must be >= 0"),
    ],
)
@pytest.mark.parametrize("torcs_visible", [True, False])
def test_torcs_run_reports_errors(
    argv: list[str],
    message: str,
    torcs_visible: bool,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
) -> None:
    """Argument errors come first, one line each, whether TORCS is installed or not."""
    if not torcs_visible:
        monkeypatch.setenv(torcs_xml.TORCS_ROOT_ENV, str(tmp_path))
    args = _parser().parse_args(["torcs", "run", *argv])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert message in err and "not installed" not in err
    assert len(err.strip().splitlines()) == 1


def test_cpp_unit_tests(tmp_path: Path) -> None:
    """torcs/tests/test_scr.cpp: the codec and the ray casting on synthetic segments."""
    src = bridge.source_dir()
    include = bridge.default_include_dir(src)
    if not bridge.headers_present(include):
        pytest.skip(f"TORCS robot API headers not in {include} (torcs/get-headers.sh fetches them)")
    if shutil.which("g++") is None or shutil.which("make") is None:
        pytest.skip("g++ or make missing")
    proc = subprocess.run(
        ["make", "-s", "-C", str(src), "check", f"BUILD={tmp_path}", f"TORCS_INCLUDE={include}"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert re.search(r"\d+ passed, 0 failed", proc.stdout), proc.stdout
