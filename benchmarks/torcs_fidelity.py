"""Real TORCS vs kerb's simulator: sim fidelity, SCR throughput and sim-to-TORCS transfer.

Needs Debian's TORCS 1.3.7 with kerb's bridge (``kerb torcs status`` says "bridge: installed").
Every TORCS runs headless in its own process group (:class:`kerb.torcs.bridge.HeadlessRace`),
is killed on the way out (also on SIGTERM / Ctrl-C) and quits by itself after 30 s without a
client datagram; the script records the torcs processes left at the end (there should be none).
In TORCS the car starts on the grid 100 m before the line (on g-track-1: inside the last left
curve), held in neutral for 0.98 s; the benchmark waits for the start there (no throttle, full
brake while ``curLapTime`` < 0, :func:`hold_until_start`).

1. **Sim fidelity.** kerb's P-controller expert (``PController``, limit ``--speed-limit``, 90
   km/h by default, rangefinders at -90..90 every 10 degrees, kerb/TorcsSCR-v0's client-side rpm
   gearbox), or with ``--expert speedprofile`` the speed-profile driver near the grip limit
   (:mod:`kerb.agents.speed_profile`, no limit, the track's map from its TORCS XML), drives 2 laps
   of each track in real TORCS (``kerb/TorcsSCR-v0`` on the bridge) and in kerb's simulator (the
   set-up of ``kerb.train.rollout.expert_drive``: from the start line, at rest; expert_drive's own
   summary is kept as a cross-check), there with kerb's own car or, with ``--car car1-stock1``,
   TORCS's car mapped by :mod:`kerb.sim.torcs_car`. Lap 1 starts differently in the two, so the
   comparison is lap 2, the flying lap: lap time, time-mean speedX, mean and max abs(trackPos), with
   the relative lap-time difference (TORCS - kerb) / TORCS. Both are cut into laps the same way,
   from the sensor rows after every step (a lap ends where ``curLapTime`` drops; its time is the
   next row's ``lastLapTime``; its length the ``distRaced`` difference). The two flying laps are
   also compared sensor by sensor at the same ``distFromStart``.
2. **SCR throughput.** Env steps/s of ``kerb/TorcsSCR-v0`` (``gymnasium.make``) driven by the
   expert on g-track-1 for ``--throughput-steps`` steps after 200 warm-up steps, against (a)
   kerb's own SCR server (``kerb serve`` in a subprocess, lockstep) and (b) real TORCS through
   the bridge (lockstep); for scale, the embedded ``kerb/LaneKeeping-v0`` driven the same way
   and ``kerb.apps.bench.bench_single_env`` (fixed random actions). "env steps/s" counts the time
   inside ``env.step`` only; "loop steps/s" includes the expert's ``act``.
3. **Transfer.** A policy trained only in kerb's simulator (``--run-dir``, checkpoint
   ``--checkpoint``) drives ``--transfer-laps`` laps of g-track-1 in real TORCS through
   ``kerb/TorcsSCR-v0`` with the run's client-side options (observation preset, pedal, speed
   limit, reward weights; the sim-only track / new_track_every dropped; off the road ends the
   episode, as in training), next to the same policy in kerb's simulator
   (``kerb.train.evaluate.evaluate`` on g-track-1 from the start line). Diagnostics: the run
   without the start hold (gears sent and reported around the start), per-gear rpm and
   wheel-speed ratios, the two cars' parameters (kerb's ``CarParams``, the bridge's TORCS car
   read from the installed torcs-data), a full-throttle start in both, and an ablation: the
   policy in TORCS with wheelSpinVel and/or rpm replaced by what kerb's car would show at the
   same speed and gear.

Run (about 2 minutes on 2 busy cores)::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/torcs_fidelity.py --run-dir DIR
    # --tracks g-track-1,aalborg,e-track-2 --laps 2 --checkpoint best
    # --transfer-laps 3 --throughput-steps 6000 --port 3601 --no-ablations
    # --parts fidelity,throughput,transfer

Writes ``benchmarks/results/torcs_fidelity.json`` (``--out``, ``--name``) and prints tables.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import kerb  # noqa: E402, F401  (registers the env ids)
from kerb.agents.experts import PController, PControllerConfig  # noqa: E402
from kerb.envs.driving_env import DrivingEnv  # noqa: E402
from kerb.envs.scr_env import CLIENT_OPTIONS  # noqa: E402
from kerb.fileio import atomic_write_text  # noqa: E402
from kerb.sim.layouts import resolve_track  # noqa: E402
from kerb.sim.scr_fields import COL, SLICES  # noqa: E402
from kerb.torcs import bridge  # noqa: E402
from kerb.train.torcs_race import held_at_start, scr_env  # noqa: E402

SPEED_LIMIT_KMH = 90.0
EXPERT = "pcontroller"
"""The fidelity part's controller (``--expert``): the P-controller at ``--speed-limit``, or the
speed-profile driver (:mod:`kerb.agents.speed_profile`, near the grip limit; no limit), or its
sibling on a racing line (``racingline``, :mod:`kerb.agents.racing_line`, planned for
car1-stock1, the car the bridge drives; no limit)."""
CAR = "kerb"
"""kerb's side of the fidelity part (``--car``): its own car, or a TORCS car (``car1-stock1``,
the car the bridge drives in TORCS) mapped by :mod:`kerb.sim.torcs_car`."""
DEFAULT_TRACKS = ("g-track-1", "aalborg", "e-track-2")
IDLE_EXIT_S = 30.0
"""TORCS quits by itself this long after the last client datagram (against orphans)."""
SCR_ENV_ID = "kerb/TorcsSCR-v0"


class Terminated(Exception):
    """SIGTERM arrived: unwind so that every TORCS and server gets killed."""


def _on_sigterm(signum: int, frame: Any) -> None:  # noqa: ARG001
    raise Terminated(f"signal {signum}")


# --- helpers ---------------------------------------------------------------------------------


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(float(x), nd)


def lap_table(rows: np.ndarray) -> dict[str, Any]:
    """Laps from sensor rows (T, 79), one after every step. Rows before the race start
    (``curLapTime`` < 0: TORCS's 0.98 s on the grid) are left out."""
    cur = rows[:, COL["curLapTime"]]
    started = np.flatnonzero(cur >= 0.0)
    if started.size == 0:
        return {"laps": [], "pre_start_steps": int(len(rows))}
    first = int(started[0])
    ends = [int(i) + 1 for i in np.flatnonzero(cur[1:] < cur[:-1] - 1.0) if i + 1 > first]
    bounds = [first, *ends]
    laps = []
    for a, b in zip(bounds, bounds[1:], strict=False):
        seg = rows[a:b]
        pos = np.abs(seg[:, COL["trackPos"]])
        laps.append(
            {
                "lap_time_s": _r(rows[b, COL["lastLapTime"]]),
                "length_m": _r(rows[b, COL["distRaced"]] - rows[a, COL["distRaced"]], 1),
                "mean_speed_kmh": _r(seg[:, COL["speedX"]].mean(), 2),
                "max_speed_kmh": _r(seg[:, COL["speedX"]].max(), 2),
                "mean_abs_track_pos": _r(pos.mean(), 4),
                "max_abs_track_pos": _r(pos.max(), 4),
                "off_track_steps": int((pos > 1.0).sum()),
                "steps": int(b - a),
            }
        )
    return {"laps": laps, "pre_start_steps": first}


def _free_port_base(start: int, n: int = bridge.MAX_CARS) -> int:
    for base in range(start, start + 400, n):
        if all(bridge.port_free(bridge.DEFAULT_HOST, base + i) for i in range(n)):
            return base
    raise RuntimeError(f"no {n} free UDP ports from {start}")


def _race(track: str, laps: int, port: int) -> bridge.HeadlessRace:
    return bridge.HeadlessRace(
        track, laps=laps, port=_free_port_base(port), races=2, idle_exit_s=IDLE_EXIT_S
    )


def _expert() -> PController:
    return PController(PControllerConfig(speed_limit_kmh=SPEED_LIMIT_KMH))


def _fidelity_expert(track: str) -> Any:
    """The fidelity part's controller on ``track`` (:data:`EXPERT`)."""
    if EXPERT in ("speedprofile", "racingline"):
        from kerb.agents.speed_profile import map_driver
        from kerb.sim.torcs_car import resolve_car
        from kerb.sim.track import Track

        car = resolve_car("car1-stock1") if EXPERT == "racingline" else None
        return map_driver(EXPERT, Track.load(track), car)
    return _expert()


def _fidelity_limit() -> float | None:
    """The speed limit of the fidelity part's envs: none for the speed-profile driver."""
    return None if EXPERT in ("speedprofile", "racingline") else SPEED_LIMIT_KMH


hold_until_start = held_at_start
"""Wait for the race start (:func:`kerb.train.torcs_race.held_at_start`). Without it a
controller that asks for throttle on the grid revs the engine in neutral, and
kerb/TorcsSCR-v0's client-side gearbox (which shifts on the rpm sensor alone) upshifts to 3rd
before the start (see ``transfer.without_start_hold``)."""


def _run_episode(
    env: gym.Env,
    act: Callable[[np.ndarray, Any], np.ndarray],
    *,
    seed: int | None = 0,
    deadline_s: float,
    keep_first: int = 0,
) -> dict[str, Any]:
    """One episode; sensor rows after every step, timings, the end."""
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    first_obs = np.asarray(obs, dtype=np.float64).copy()
    first_row = base.scr_sensors().copy()
    rows, actions, gears_sent = [], [], []
    step_time = 0.0
    total = 0.0
    terminated = truncated = False
    t0 = time.perf_counter()
    stop_at = t0 + deadline_s
    timed_out = False
    while not (terminated or truncated):
        action = act(obs, base)
        s0 = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        s1 = time.perf_counter()
        step_time += s1 - s0
        total += reward
        rows.append(base.scr_sensors().copy())
        if keep_first and len(actions) < keep_first:
            actions.append(np.asarray(action, dtype=np.float64).copy())
            gears_sent.append(getattr(base, "_gear", None))
        if s1 > stop_at:
            timed_out = True
            break
    wall = time.perf_counter() - t0
    return {
        "rows": np.asarray(rows).reshape(-1, first_row.size),
        "first_obs": first_obs,
        "first_row": first_row,
        "actions": actions,
        "gears_sent": gears_sent,
        "info": info,
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "wall_timeout": timed_out,
        "return": total,
        "steps": len(rows),
        "wall_s": wall,
        "env_step_s": step_time,
    }


def _end_of(ep: dict[str, Any]) -> dict[str, Any]:
    info = ep["info"]
    return {
        "terminated": ep["terminated"],
        "truncated": ep["truncated"],
        "scr_event": info.get("scr_event"),
        "laps": info.get("laps"),
        "off_track": bool(info.get("off_track")),
        "track_pos": _r(info.get("track_pos"), 4),
        "speed_kmh": _r(info.get("speed_kmh"), 2),
        "dist_from_start_m": _r(info.get("dist_from_start_m"), 1),
        "dist_raced_m": _r(info.get("dist_raced_m"), 1),
        "cur_lap_time_s": _r(info.get("cur_lap_time_s")),
        "steps": ep["steps"],
        "wall_timeout": ep["wall_timeout"],
    }


# --- 1. fidelity -----------------------------------------------------------------------------


def expert_in_kerb(track: str, laps: int) -> dict[str, Any]:
    """The expert from the start line in kerb's simulator, as ``kerb.train.rollout.expert_drive``
    (same env, same controller), plus that function's own summary as a cross-check."""
    from kerb.train.rollout import expert_drive

    summary, _ = expert_drive(track, laps, _fidelity_limit(), None, expert=EXPERT, car=CAR)
    env = DrivingEnv(
        track=track,
        start="start_line",
        max_laps=laps,
        max_steps=max(15000, int(laps * 400 * 50)),
        speed_limit_kmh=_fidelity_limit(),
        car=CAR,
    )
    expert = _fidelity_expert(track)
    try:
        ep = _run_episode(env, lambda _o, e: expert.act(e.scr_sensors()), deadline_s=300.0)
    finally:
        env.close()
    table = lap_table(ep["rows"])
    return {
        "laps": table["laps"],
        "end": _end_of(ep),
        "expert_drive_summary": {
            k: summary[k]
            for k in (
                "laps",
                "lap_times_s",
                "off_track_steps",
                "mean_speed_kmh",
                "mean_abs_track_pos",
            )
        },
        "wall_s": _r(ep["wall_s"], 2),
        "_rows": ep["rows"],
    }


def expert_in_torcs(track: str, laps: int, port: int) -> dict[str, Any]:
    """The expert through ``kerb/TorcsSCR-v0`` on real TORCS (race of laps + 1 laps, so that
    the env's ``max_laps`` ends the episode rather than TORCS's end of race)."""
    expert = _fidelity_expert(track)
    with _race(track, laps + 1, port) as race:
        env = scr_env(
            race.ports[0], max_laps=laps, max_steps=60000, speed_limit_kmh=_fidelity_limit()
        )
        try:
            ep = _run_episode(
                env, hold_until_start(lambda _o, e: expert.act(e.scr_sensors())), deadline_s=240.0
            )
        finally:
            env.close()
        log_tail = race.log_text().strip().splitlines()[-5:]
    table = lap_table(ep["rows"])
    return {
        "laps": table["laps"],
        "pre_start_steps": table["pre_start_steps"],
        "end": _end_of(ep),
        "grid_dist_from_start_m": _r(ep["first_row"][COL["distFromStart"]], 1),
        "env_steps_per_s": _r(ep["steps"] / ep["env_step_s"], 0) if ep["env_step_s"] else None,
        "wall_s": _r(ep["wall_s"], 2),
        "torcs_log_tail": log_tail,
        "_rows": ep["rows"],
    }


def lap_rows(rows: np.ndarray, lap: int) -> np.ndarray:
    """The rows of lap ``lap`` (1-based), cut as :func:`lap_table` does."""
    cur = rows[:, COL["curLapTime"]]
    started = np.flatnonzero(cur >= 0.0)
    if started.size == 0:
        return rows[:0]
    first = int(started[0])
    ends = [int(i) + 1 for i in np.flatnonzero(cur[1:] < cur[:-1] - 1.0) if i + 1 > first]
    bounds = [first, *ends]
    if len(bounds) <= lap:
        return rows[:0]
    return rows[bounds[lap - 1] : bounds[lap]]


def sensor_agreement(torcs_rows: np.ndarray, kerb_rows: np.ndarray, lap: int) -> dict[str, Any]:
    """The two flying laps compared at the same distFromStart (kerb's sensors interpolated onto
    TORCS's positions): median, 95th percentile and root mean square of TORCS - kerb per sensor
    (the speed trace's RMS difference among them), and the TORCS / kerb ratio of wheelSpinVel
    and rpm (same speed, different car)."""
    t, k = lap_rows(torcs_rows, lap), lap_rows(kerb_rows, lap)
    if len(t) < 10 or len(k) < 10:
        return {"error": "lap missing"}
    td, kd = t[:, COL["distFromStart"]], k[:, COL["distFromStart"]]
    order = np.argsort(kd)
    kd = kd[order]
    k = k[order]
    inside = (td >= kd[0]) & (td <= kd[-1])
    t, td = t[inside], td[inside]

    def at(col: int) -> np.ndarray:
        return np.interp(td, kd, k[:, col])

    out: dict[str, Any] = {"lap": lap, "points": int(len(td))}
    for name, unit in (("speedX", "km/h"), ("trackPos", ""), ("angle", "rad")):
        d = np.abs(t[:, COL[name]] - at(COL[name]))
        out[name] = {
            "median_abs_diff": _r(np.median(d), 4),
            "p95_abs_diff": _r(np.percentile(d, 95), 4),
            "rms_diff": _r(float(np.sqrt(np.mean(d * d))), 4),
            "unit": unit,
        }
    sl = SLICES["track"]
    tr = t[:, sl]
    kr = np.stack([at(c) for c in range(sl.start, sl.stop)], axis=1)
    ok = (tr > 0) & (kr > 0) & ~((tr >= 199.99) & (kr >= 199.99))
    d = np.abs(tr - kr)[ok]
    rel = (np.abs(tr - kr) / np.maximum(kr, 1.0))[ok]
    out["track_rays"] = {
        "median_abs_diff_m": _r(np.median(d), 3),
        "p95_abs_diff_m": _r(np.percentile(d, 95), 3),
        "median_rel_diff": _r(np.median(rel), 4),
    }
    w = SLICES["wheelSpinVel"]
    tw, kw = t[:, w].mean(axis=1), np.mean([at(c) for c in range(w.start, w.stop)], axis=0)
    moving = kw > 5.0
    out["wheelSpinVel_ratio_torcs_over_kerb"] = _r(np.median(tw[moving] / kw[moving]), 4)
    krpm = at(COL["rpm"])
    out["rpm_ratio_torcs_over_kerb"] = _r(np.median(t[:, COL["rpm"]] / np.maximum(krpm, 1.0)), 4)
    return out


def fidelity(tracks: list[str], laps: int, port: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    install = bridge.find_torcs()
    for track in tracks:
        res: dict[str, Any] = {"track_length_m": None}
        t0 = time.perf_counter()
        try:
            res["track_length_m"] = _r(resolve_track(track).length, 2)
            res["torcs_category"] = bridge.track_category(track, install)
        except Exception as err:  # noqa: BLE001
            res["error"] = f"{type(err).__name__}: {err}"
            out[track] = res
            continue
        for side, fn in (
            ("kerb", lambda t=track: expert_in_kerb(t, laps)),
            ("torcs", lambda t=track: expert_in_torcs(t, laps, port)),
        ):
            try:
                res[side] = fn()
            except Terminated:
                raise
            except Exception as err:  # noqa: BLE001
                res[side] = {
                    "error": f"{type(err).__name__}: {err}",
                    "trace": traceback.format_exc()[-1500:],
                }
        res["flying_lap"] = _compare_lap(res, laps)
        k_rows = res.get("kerb", {}).pop("_rows", None)
        t_rows = res.get("torcs", {}).pop("_rows", None)
        if k_rows is not None and t_rows is not None:
            try:
                res["sensors_at_same_distance"] = sensor_agreement(t_rows, k_rows, laps)
            except Exception as err:  # noqa: BLE001
                res["sensors_at_same_distance"] = {"error": f"{type(err).__name__}: {err}"}
        res["wall_s"] = _r(time.perf_counter() - t0, 1)
        out[track] = res
        print(f"fidelity {track}: {json.dumps(res['flying_lap'])}", flush=True)
    return out


def _compare_lap(res: dict[str, Any], lap: int) -> dict[str, Any] | None:
    k, t = res.get("kerb", {}), res.get("torcs", {})
    if len(k.get("laps", [])) < lap or len(t.get("laps", [])) < lap:
        return {
            "error": f"lap {lap} missing (kerb {len(k.get('laps', []))}, TORCS "
            f"{len(t.get('laps', []))} laps)"
        }
    kl, tl = k["laps"][lap - 1], t["laps"][lap - 1]
    out: dict[str, Any] = {"lap": lap}
    for key in (
        "lap_time_s",
        "mean_speed_kmh",
        "mean_abs_track_pos",
        "max_abs_track_pos",
        "off_track_steps",
        "length_m",
    ):
        out[key] = {"torcs": tl[key], "kerb": kl[key]}
    out["lap_time_rel_diff"] = _r((tl["lap_time_s"] - kl["lap_time_s"]) / tl["lap_time_s"], 4)
    out["within_10pct"] = abs(out["lap_time_rel_diff"]) <= 0.10
    return out


# --- 2. throughput ---------------------------------------------------------------------------


def _expert_steps(env: gym.Env, steps: int, warmup: int = 200) -> dict[str, Any]:
    """Expert-driven steps of ``env``: env.step time only and the whole loop."""
    base = env.unwrapped
    expert = _expert()
    env.reset(seed=0)
    step_s = 0.0
    done = 0
    resets = 0
    t0 = None
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
            step_s = 0.0
        a = expert.act(base.scr_sensors())
        s0 = time.perf_counter()
        _, _, term, trunc, info = env.step(a)
        step_s += time.perf_counter() - s0
        done += i >= warmup
        if term or trunc:
            if info.get("scr_event") == "shutdown":
                raise RuntimeError(f"the server shut the race down after {i + 1} steps")
            env.reset()
            resets += 1
    loop = time.perf_counter() - t0
    return {
        "steps": done,
        "env_steps_per_s": round(done / step_s),
        "loop_steps_per_s": round(done / loop),
        "resets": resets,
    }


def _kerb_exe() -> str:
    exe = Path(sys.executable).parent / "kerb"
    return str(exe) if exe.is_file() else "kerb"


@contextlib.contextmanager
def _kerb_serve(track: str, port: int):  # noqa: ANN202
    proc = subprocess.Popen(
        [_kerb_exe(), "serve", "--track", track, "--port", str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env=dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1"),
    )
    try:
        yield proc
    finally:
        for sig in (signal.SIGINT, signal.SIGKILL):
            if proc.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
        with contextlib.suppress(Exception):
            proc.communicate(timeout=5)


def throughput(steps: int, port: int, seconds: float) -> dict[str, Any]:
    from kerb.apps.bench import bench_single_env

    track = "g-track-1"
    out: dict[str, Any] = {"track": track, "controller": f"PController, {SPEED_LIMIT_KMH:g} km/h"}
    cases: list[tuple[str, Callable[[], dict[str, Any]]]] = []

    def embedded() -> dict[str, Any]:
        env = gym.make(
            "kerb/LaneKeeping-v0",
            track=track,
            start="start_line",
            max_laps=None,
            max_steps=10**9,
            speed_limit_kmh=SPEED_LIMIT_KMH,
            disable_env_checker=True,
        )
        try:
            return _expert_steps(env, steps)
        finally:
            env.close()

    def kerb_server() -> dict[str, Any]:
        p = _free_port_base(port)
        with _kerb_serve(track, p):
            env = scr_env(p, max_laps=None, max_steps=10**9, speed_limit_kmh=SPEED_LIMIT_KMH)
            try:
                return {**_expert_steps(env, steps), "server": "kerb serve (subprocess)"}
            finally:
                env.close()

    def real_torcs() -> dict[str, Any]:
        with _race(track, 20, port) as race:
            env = scr_env(
                race.ports[0], max_laps=None, max_steps=10**9, speed_limit_kmh=SPEED_LIMIT_KMH
            )
            try:
                return {**_expert_steps(env, steps), "server": "TORCS 1.3.7 + kerb_scr bridge"}
            finally:
                env.close()

    cases = [
        ("embedded_LaneKeeping-v0", embedded),
        ("TorcsSCR-v0_on_kerb_serve", kerb_server),
        ("TorcsSCR-v0_on_real_torcs", real_torcs),
    ]
    for name, fn in cases:
        try:
            out[name] = fn()
        except Terminated:
            raise
        except Exception as err:  # noqa: BLE001
            out[name] = {"error": f"{type(err).__name__}: {err}"}
        print(f"throughput {name}: {json.dumps(out[name])}", flush=True)
    try:
        ref = bench_single_env(seconds, track, "kerb/LaneKeeping-v0")
        out["embedded_reference_bench_single_env"] = {
            "steps_per_s": round(ref["single_env_steps_per_s"]),
            "controller": "fixed random actions (kerb.apps.bench.bench_single_env)",
            "seconds": seconds,
        }
    except Exception as err:  # noqa: BLE001
        out["embedded_reference_bench_single_env"] = {"error": f"{type(err).__name__}: {err}"}
    return out


# --- 3. transfer -----------------------------------------------------------------------------


def _policy(agent: Any) -> Callable[[np.ndarray, Any], np.ndarray]:
    def act(obs: np.ndarray, _base: Any) -> np.ndarray:
        return agent.act(np.asarray(obs, dtype=np.float32)[None], explore=False)[0]

    return act


def transfer(
    run_dir: Path, checkpoint: str, laps: int, port: int, ablations: bool = True
) -> dict[str, Any]:
    from kerb.train.evaluate import EVAL_STEPS_PER_LAP, evaluate, load_agent, make_eval_env

    track = "g-track-1"
    agent, cfg = load_agent(run_dir, checkpoint)
    train_options = cfg.env_options
    scr_options = {k: v for k, v in train_options.items() if k in CLIENT_OPTIONS}
    dropped = sorted(k for k in train_options if k not in CLIENT_OPTIONS)
    scr_options.update(max_laps=laps, max_steps=max(15000, laps * EVAL_STEPS_PER_LAP))
    out: dict[str, Any] = {
        "run_dir": str(run_dir),
        "checkpoint": checkpoint,
        "algo": cfg.algo,
        "train_env_options": train_options,
        "torcs_env_options": scr_options,
        "dropped_sim_only_options": dropped,
        "track": track,
        "laps_asked": laps,
    }

    # kerb's simulator: kerb.train.evaluate.evaluate (the start line, the run's env options)
    t0 = time.perf_counter()
    try:
        ev = evaluate(run_dir, track=track, episodes=1, max_laps=laps, checkpoint=checkpoint)
        ep = ev["per_episode"][0]
        out["kerb"] = {
            "checkpoint_step": ev.get("checkpoint_step"),
            "laps_completed": ep["laps"],
            "lap_times_s": ep["lap_times_s"],
            "off_track": ep["off_track"],
            "mean_speed_kmh": _r(ep["mean_speed_kmh"], 2),
            "max_speed_kmh": _r(ep["max_speed_kmh"], 2),
            "mean_abs_track_pos": _r(ep["mean_abs_track_pos"], 4),
            "steer_jerk": _r(ep["steer_jerk"], 5),
            "return": _r(ep["return"], 2),
            "terminated": ep["terminated"],
            "truncated": ep["truncated"],
            "steps": ep["steps"],
            "wall_s": _r(time.perf_counter() - t0, 2),
        }
    except Terminated:
        raise
    except Exception as err:  # noqa: BLE001
        out["kerb"] = {"error": f"{type(err).__name__}: {err}"}

    # the same episode again, keeping the sensor rows (gear / rpm / wheel-speed ratios)
    kerb_rows = None
    with contextlib.suppress(Exception):
        kenv = make_eval_env(
            cfg.env_id, env_kwargs=train_options, track=track, max_laps=laps, agent=agent
        )
        try:
            kep = _run_episode(kenv, _policy(agent), deadline_s=120.0)
        finally:
            kenv.close()
        kerb_rows = kep["rows"]
        out["kerb"]["rerun_with_rows"] = _episode_summary(kep)

    def torcs_episode(act: Callable[[np.ndarray, Any], np.ndarray], keep: int = 0) -> tuple:
        with _race(track, laps + 1, port) as race:
            env = scr_env(race.ports[0], **scr_options)
            try:
                shape = tuple(env.observation_space.shape)
                if shape != tuple(getattr(agent, "obs_shape", shape)):
                    raise ValueError(
                        f"observation shapes differ: TORCS env {shape}, policy "
                        f"{getattr(agent, 'obs_shape', None)}"
                    )
                start = getattr(agent, "start_episodes", None)
                if start is not None:
                    start(np.ones(1, dtype=np.bool_))
                ep = _run_episode(env, act, deadline_s=300.0, keep_first=keep)
                keys = env.unwrapped.obs_spec.keys
            finally:
                env.close()
            tail = race.log_text().strip().splitlines()[-5:]
        return ep, keys, tail

    # real TORCS, the policy as trained; the benchmark waits for the race start (no throttle,
    # full brake while curLapTime < 0), see hold_until_start
    t0 = time.perf_counter()
    try:
        ep, obs_keys, log_tail = torcs_episode(hold_until_start(_policy(agent)), keep=120)
        table = lap_table(ep["rows"])
        out["torcs"] = {
            **_episode_summary(ep),
            "start": "held until the race start (benchmark-side)",
            "laps": table["laps"],
            "end": _end_of(ep),
            "pre_start_steps": table["pre_start_steps"],
            "wall_s": _r(time.perf_counter() - t0, 2),
            "torcs_log_tail": log_tail,
        }
        diag = _diagnose(ep, obs_keys)
        diag["measured_ratios"] = {
            "torcs": measured_ratios(ep["rows"]),
            "kerb": measured_ratios(kerb_rows) if kerb_rows is not None else None,
        }
        out["torcs_diagnostics"] = diag
    except Terminated:
        raise
    except Exception as err:  # noqa: BLE001
        out["torcs"] = {
            "error": f"{type(err).__name__}: {err}",
            "trace": traceback.format_exc()[-1500:],
        }

    # the same without waiting for the start: the policy's throttle on the grid (neutral)
    try:
        rep, _, _ = torcs_episode(_policy(agent), keep=120)
        out["without_start_hold"] = {**_episode_summary(rep), **_start_evidence(rep)}
    except Terminated:
        raise
    except Exception as err:  # noqa: BLE001
        out["without_start_hold"] = {"error": f"{type(err).__name__}: {err}"}
    print(f"transfer without start hold: {json.dumps(out['without_start_hold'])[:400]}", flush=True)

    # why the speeds differ: car parameters, open-loop acceleration, sensor ablations
    with contextlib.suppress(Exception):
        out["car_params"] = {
            "kerb": kerb_car_params(),
            "torcs": torcs_car_params(bridge.find_torcs()),
        }
    if ablations:
        try:
            out["full_throttle_from_rest"] = full_throttle(port)
        except Terminated:
            raise
        except Exception as err:  # noqa: BLE001
            out["full_throttle_from_rest"] = {"error": f"{type(err).__name__}: {err}"}
        abl: dict[str, Any] = {
            "what": "the policy in real TORCS with these sensors replaced by what kerb's car "
            "shows at the same speedX and gear (kerb's tyre radius and gearing, no slip)"
        }
        for which in (("wheelSpinVel",), ("rpm",), ("wheelSpinVel", "rpm")):
            name = "+".join(which)
            try:
                aep, _, _ = torcs_episode(hold_until_start(_mapped_policy(agent, which)))
                abl[name] = _episode_summary(aep)
            except Terminated:
                raise
            except Exception as err:  # noqa: BLE001
                abl[name] = {"error": f"{type(err).__name__}: {err}"}
            print(f"transfer ablation {name}: {json.dumps(abl[name])}", flush=True)
        out["torcs_sensor_ablation"] = abl
    return out


def torcs_car_params(install: bridge.TorcsInstall) -> dict[str, Any]:
    """The bridge's car (from its robot definition) and that car's TORCS parameters, read from
    the installed torcs-data (nothing is copied)."""
    import xml.etree.ElementTree as ET

    def section(root: ET.Element, path: str) -> ET.Element | None:
        node: ET.Element | None = root
        for name in path.split("/"):
            if node is None:
                return None
            node = next((c for c in node.findall("section") if c.get("name") == name), None)
        return node

    def num(root: ET.Element, path: str, attr: str) -> float | None:
        sec = section(root, path)
        if sec is None:
            return None
        for a in sec.findall("attnum"):
            if a.get("name") == attr:
                return float(a.get("val"))
        return None

    robot = ET.parse(install.robot_xml_path).getroot()
    car = None
    sec = section(robot, "Robots/index/0")
    if sec is not None:
        car = next(
            (a.get("val") for a in sec.findall("attstr") if a.get("name") == "car name"), None
        )
    car = car or "car1-stock1"
    path = install.data_dir / "cars" / car / f"{car}.xml"
    root = ET.parse(path).getroot()
    rim_in = num(root, "Rear Right Wheel", "rim diameter")
    width_mm = num(root, "Rear Right Wheel", "tire width")
    ratio = num(root, "Rear Right Wheel", "tire height-width ratio")
    radius = None
    if rim_in and width_mm and ratio:
        radius = rim_in * 0.0254 / 2 + width_mm / 1000 * ratio
    torque = []
    curve = section(root, "Engine/data points")
    if curve is not None:
        for pt in curve.findall("section"):
            vals = {a.get("name"): float(a.get("val")) for a in pt.findall("attnum")}
            if "rpm" in vals and "Tq" in vals:
                torque.append((vals["rpm"], vals["Tq"]))
    return {
        "car": car,
        "file": str(path),
        "mass_kg": num(root, "Car", "mass"),
        "initial_fuel_l": num(root, "Car", "initial fuel"),
        "tyre_radius_m": _r(radius, 4),
        "gear_ratios": [num(root, f"Gearbox/gears/{g}", "ratio") for g in range(1, 7)],
        "final_drive": num(root, "Rear Differential", "ratio"),
        "rev_limiter_rpm": num(root, "Engine", "revs limiter"),
        "tickover_rpm": num(root, "Engine", "tickover"),
        "peak_torque_nm": max((t for _, t in torque), default=None),
        "drag_area_m2": _r(
            (num(root, "Aerodynamics", "Cx") or 0) * (num(root, "Aerodynamics", "front area") or 0),
            3,
        ),
    }


def kerb_car_params() -> dict[str, Any]:
    from kerb.sim.car import CarParams

    p = CarParams()
    return {
        "mass_kg": p.mass_kg,
        "tyre_radius_m": p.tyre_radius_m,
        "gear_ratios": list(p.gear_ratios),
        "final_drive": p.final_drive,
        "redline_rpm": p.redline_rpm,
        "idle_rpm": p.idle_rpm,
        "peak_torque_nm": max(p.torque_curve_nm),
        "drag_area_m2": p.drag_area_m2,
        "driveline_efficiency": p.driveline_efficiency,
        "upshift_rpm": p.upshift_rpm,
        "downshift_rpm": p.downshift_rpm,
    }


def measured_ratios(rows: np.ndarray) -> dict[str, Any]:
    """Per gear: median rpm per km/h of speedX, and rear / front wheelSpinVel per km/h (the
    tyre radius: 1 / (3.6 x value))."""
    v = rows[:, COL["speedX"]]
    g = np.rint(rows[:, COL["gear"]]).astype(int)
    rpm = rows[:, COL["rpm"]]
    w = rows[:, SLICES["wheelSpinVel"]]
    out: dict[str, Any] = {}
    moving = v > 20.0
    if moving.any():
        front = np.median(w[moving, :2].mean(axis=1) / v[moving])
        out["front_wheelSpinVel_per_kmh"] = _r(front, 4)
        out["implied_tyre_radius_m"] = _r(1.0 / (3.6 * front), 4)
    for gear in range(1, 7):
        m = moving & (g == gear)
        if m.sum() >= 20:
            out[f"gear_{gear}"] = {
                "steps": int(m.sum()),
                "rpm_per_kmh": _r(np.median(rpm[m] / v[m]), 2),
                "speed_kmh_range": [_r(v[m].min(), 1), _r(v[m].max(), 1)],
            }
    return out


def kerb_equivalent_row(row: np.ndarray, which: tuple[str, ...]) -> np.ndarray:
    """The sensor row with wheelSpinVel and/or rpm replaced by what kerb's car would show at
    the same speedX and gear (no slip): the ablation of the sensor mismatch."""
    from kerb.sim.car import CarParams

    p = CarParams()
    out = row.copy()
    w = max(out[COL["speedX"]], 0.0) / 3.6 / p.tyre_radius_m
    if "wheelSpinVel" in which:
        out[SLICES["wheelSpinVel"]] = w
    if "rpm" in which:
        g = int(round(out[COL["gear"]]))
        if 1 <= g <= len(p.gear_ratios):
            rpm = w * p.gear_ratios[g - 1] * p.final_drive * 60.0 / (2.0 * np.pi)
            out[COL["rpm"]] = float(np.clip(rpm, p.idle_rpm, p.redline_rpm))
    return out


def _mapped_policy(agent: Any, which: tuple[str, ...]) -> Callable[[np.ndarray, Any], np.ndarray]:
    def act(obs: np.ndarray, base: Any) -> np.ndarray:
        if which:
            row = kerb_equivalent_row(base.scr_sensors(), which)
            spec = base.obs_spec
            obs = spec.build(row[None], np.zeros((1, spec.size), dtype=np.float32))[0]
        return agent.act(np.asarray(obs, dtype=np.float32)[None], explore=False)[0]

    return act


def _episode_summary(ep: dict[str, Any]) -> dict[str, Any]:
    rows = ep["rows"]
    raced = rows[rows[:, COL["curLapTime"]] >= 0]
    pos = np.abs(raced[:, COL["trackPos"]])
    table = lap_table(rows)
    return {
        "laps_completed": int(ep["info"].get("laps", 0)),
        "lap_times_s": [lap["lap_time_s"] for lap in table["laps"]],
        "off_track": bool((pos > 1.0).any()),
        "mean_speed_kmh": _r(raced[:, COL["speedX"]].mean(), 2) if len(raced) else None,
        "max_speed_kmh": _r(raced[:, COL["speedX"]].max(), 2) if len(raced) else None,
        "mean_abs_track_pos": _r(pos.mean(), 4) if len(raced) else None,
        "return": _r(ep["return"], 2),
        "terminated": ep["terminated"],
        "truncated": ep["truncated"],
    }


def full_throttle(port: int, seconds: float = 8.0) -> dict[str, Any]:
    """Open loop: full throttle from rest (the expert steers) on g-track-1's first straight,
    kerb from the start line, TORCS from the grid after the start: speed every 2 s and the
    0-100 km/h time. The closed-loop expert hides this difference; a policy does not."""
    track = "g-track-1"
    expert = _expert()

    def act(_obs: np.ndarray, base: Any) -> np.ndarray:
        steer = expert.act(base.scr_sensors())[0]
        return np.array([steer, 1.0], dtype=np.float32)

    def trace(rows: np.ndarray) -> dict[str, Any]:
        t = rows[:, COL["curLapTime"]]
        v = rows[:, COL["speedX"]]
        ok = t >= 0
        t, v = t[ok], v[ok]
        hit = np.flatnonzero(v >= 100.0)
        return {
            "speed_kmh_at_s": {
                f"{s:g}": _r(np.interp(s, t, v), 1) for s in (2, 4, 6, 8) if s <= t[-1]
            },
            "time_to_100_kmh_s": _r(t[hit[0]], 2) if hit.size else None,
            "max_gear": int(rows[:, COL["gear"]].max()),
        }

    steps = int(seconds / 0.02) + 60
    out: dict[str, Any] = {"track": track, "seconds": seconds}
    env = DrivingEnv(
        track=track,
        start="start_line",
        pedal=True,
        max_laps=None,
        max_steps=steps,
        speed_limit_kmh=SPEED_LIMIT_KMH,
    )
    try:
        out["kerb"] = trace(_run_episode(env, act, deadline_s=60.0)["rows"])
    finally:
        env.close()
    with _race(track, 1, port) as race:
        env = scr_env(
            race.ports[0],
            pedal=True,
            max_laps=None,
            max_steps=steps,
            speed_limit_kmh=SPEED_LIMIT_KMH,
        )
        try:
            out["torcs"] = trace(_run_episode(env, hold_until_start(act), deadline_s=60.0)["rows"])
        finally:
            env.close()
    return out


def _start_evidence(ep: dict[str, Any]) -> dict[str, Any]:
    """Gear reported by TORCS, gear the env sent and rpm around the start (curLapTime 0)."""
    rows, acts, sent = ep["rows"], ep["actions"], ep["gears_sent"]
    cur = rows[:, COL["curLapTime"]]
    first = int(np.argmax(cur >= 0.0)) if (cur >= 0.0).any() else len(rows)
    picks = sorted(
        {0, 10, 20, 30, 40, max(first - 1, 0), first, first + 10, first + 25, first + 50}
    )
    trace = []
    for i in picks:
        if i < len(rows) and i < len(acts):
            r = rows[i]
            trace.append(
                {
                    "step": i + 1,
                    "curLapTime": _r(r[COL["curLapTime"]]),
                    "action": [_r(v, 3) for v in acts[i]],
                    "gear_sent_by_env": sent[i],
                    "gear_reported": int(r[COL["gear"]]),
                    "rpm": _r(r[COL["rpm"]], 0),
                    "speedX": _r(r[COL["speedX"]], 2),
                }
            )
    lap1 = lap_rows(rows, 1)
    if len(lap1) == 0:  # the episode ended inside lap 1
        lap1 = rows[first:]
    t, v = lap1[:, COL["curLapTime"]], lap1[:, COL["speedX"]]
    return {
        "gear_reported_at_start": int(rows[first, COL["gear"]]) if first < len(rows) else None,
        "speed_kmh_2s_after_start": _r(np.interp(2.0, t, v), 1) if len(t) else None,
        "start_trace": trace,
    }


def _diagnose(ep: dict[str, Any], obs_keys: tuple[str, ...]) -> dict[str, Any]:
    rows = ep["rows"]
    out: dict[str, Any] = {"obs_keys": list(obs_keys), **_start_evidence(ep)}
    tail = []
    for i in range(max(0, len(rows) - 100), len(rows), 20):
        r = rows[i]
        tail.append(
            {
                "step": i + 1,
                "curLapTime": _r(r[COL["curLapTime"]]),
                "distFromStart": _r(r[COL["distFromStart"]], 1),
                "gear": int(r[COL["gear"]]),
                "speedX": _r(r[COL["speedX"]], 2),
                "trackPos": _r(r[COL["trackPos"]], 4),
            }
        )
    out["last_steps"] = tail
    return out


# --- main ------------------------------------------------------------------------------------


def _print_tables(result: dict[str, Any]) -> None:
    fid = result.get("fidelity", {})
    if fid:
        print("\nflying lap (lap 2), expert, TORCS vs kerb")
        print(
            f"{'track':<12}{'lap s T/k':>18}{'rel':>8}{'km/h T/k':>16}{'|pos| T/k':>16}"
            f"{'RMS dv km/h':>13}"
        )
        for track, res in fid.items():
            c = res.get("flying_lap") or {}
            if "lap_time_s" not in c:
                print(f"{track:<12} {c.get('error') or res.get('error')}")
                continue
            lt, sp, tp = c["lap_time_s"], c["mean_speed_kmh"], c["mean_abs_track_pos"]
            rms = (res.get("sensors_at_same_distance") or {}).get("speedX", {}).get("rms_diff")
            print(
                f"{track:<12}{lt['torcs']:>9.2f}/{lt['kerb']:<8.2f}{c['lap_time_rel_diff']:>+8.1%}"
                f"{sp['torcs']:>8.1f}/{sp['kerb']:<7.1f}{tp['torcs']:>8.3f}/{tp['kerb']:<7.3f}"
                f"{rms if rms is not None else float('nan'):>13.2f}"
            )
    thr = result.get("throughput", {})
    if thr:
        print("\nthroughput (g-track-1, expert)")
        for k, v in thr.items():
            if isinstance(v, dict):
                print(f"  {k:<40} {json.dumps(v)}")
    tr = result.get("transfer", {})
    if tr:
        keys = (
            "laps_completed",
            "lap_times_s",
            "off_track",
            "mean_speed_kmh",
            "max_speed_kmh",
            "mean_abs_track_pos",
            "return",
        )
        print("\ntransfer (policy trained in kerb only; g-track-1)")
        rows = [
            ("kerb sim", tr.get("kerb", {})),
            ("TORCS", tr.get("torcs", {})),
            ("TORCS, no start hold", tr.get("without_start_hold", {})),
        ]
        for name, which in (tr.get("torcs_sensor_ablation") or {}).items():
            if isinstance(which, dict):
                rows.append((f"TORCS, kerb-equivalent {name}", which))
        for name, v in rows:
            if "error" in v:
                print(f"  {name:<42} ERROR {v['error']}")
            else:
                print(f"  {name:<42} " + json.dumps({k: v.get(k) for k in keys}))


def main() -> None:
    global SPEED_LIMIT_KMH, EXPERT, CAR
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tracks", default=",".join(DEFAULT_TRACKS))
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="the kerb train run directory of the transfer part (needed with it)",
    )
    parser.add_argument("--checkpoint", default="best")
    parser.add_argument("--transfer-laps", type=int, default=3)
    parser.add_argument("--throughput-steps", type=int, default=6000)
    parser.add_argument("--reference-seconds", type=float, default=2.0)
    parser.add_argument("--port", type=int, default=3601, help="first UDP port to try")
    parser.add_argument("--parts", default="fidelity,throughput,transfer")
    parser.add_argument(
        "--no-ablations", action="store_true", help="skip the transfer diagnostics runs"
    )
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", default="torcs_fidelity.json")
    parser.add_argument(
        "--speed-limit", type=float, default=SPEED_LIMIT_KMH, help="the expert's limit [km/h]"
    )
    parser.add_argument(
        "--expert",
        choices=("pcontroller", "speedprofile", "racingline"),
        default=EXPERT,
        help="the fidelity part's controller (speedprofile, racingline: no limit, "
        "--speed-limit unused)",
    )
    parser.add_argument(
        "--car",
        default=CAR,
        help="kerb's car in the fidelity part: kerb (its own) or a TORCS car name or XML path "
        "(car1-stock1: the bridge's car, from the installed torcs-data)",
    )
    args = parser.parse_args()
    SPEED_LIMIT_KMH = float(args.speed_limit)
    EXPERT = args.expert
    CAR = args.car
    signal.signal(signal.SIGTERM, _on_sigterm)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    if "transfer" in parts and args.run_dir is None:
        parser.error("the transfer part needs --run-dir DIR (a `kerb train` run directory)")

    install = bridge.find_torcs()
    if not install.bridge_installed():
        raise SystemExit(
            f"the kerb_scr bridge is not installed ({install.module_path}): kerb torcs install"
        )
    commit = None
    with contextlib.suppress(Exception):
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                cwd=Path(__file__).parent,
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
            or None
        )
    result: dict[str, Any] = {
        "meta": {
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "host": socket.gethostname(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_at_start": [round(x, 2) for x in os.getloadavg()],
            "commit": commit,
            "torcs": str(install.launcher),
            "speed_limit_kmh": _fidelity_limit(),
            "expert": EXPERT,
            "kerb_car": CAR,
            "args": {k: str(v) for k, v in vars(args).items()},
        }
    }
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    try:
        if "fidelity" in parts:
            t0 = time.perf_counter()
            tracks = [t.strip() for t in args.tracks.split(",") if t.strip()]
            result["fidelity"] = fidelity(tracks, args.laps, args.port)
            timings["fidelity"] = round(time.perf_counter() - t0, 1)
        if "throughput" in parts:
            t0 = time.perf_counter()
            result["throughput"] = throughput(
                args.throughput_steps, args.port, args.reference_seconds
            )
            timings["throughput"] = round(time.perf_counter() - t0, 1)
        if "transfer" in parts:
            t0 = time.perf_counter()
            result["transfer"] = transfer(
                args.run_dir, args.checkpoint, args.transfer_laps, args.port, not args.no_ablations
            )
            timings["transfer"] = round(time.perf_counter() - t0, 1)
    finally:
        timings["total"] = round(time.perf_counter() - t_all, 1)
        result["meta"]["wall_s"] = timings
        result["meta"]["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]
        left = bridge.torcs_processes()
        result["meta"]["torcs_processes_left"] = [f"{p} {c}" for p, c in left]
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out / args.name, json.dumps(result, indent=2, default=str))
    _print_tables(result)
    print(
        f"\nwrote {args.out / args.name} in {timings['total']:.0f} s; torcs left: {left or 'none'}"
    )


if __name__ == "__main__":
    main()
