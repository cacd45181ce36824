"""The ``kerb`` command line (docs/design.md lists the contracts of each subcommand)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

from kerb.apps.cli.output import print_json
from kerb.errors import ConfigError, KerbError
from kerb.fileio import atomic_write_text

# --- tracks -------------------------------------------------------------------------------


def cmd_tracks_list(args: argparse.Namespace) -> int:
    from kerb.sim import layouts, torcs_xml

    rows = []
    for name in layouts.builtin_names():
        tr = layouts.resolve_track(name)
        rows.append(
            {
                "name": name,
                "source": "builtin",
                "category": tr.category,
                "length_m": round(tr.length, 1),
                "width_m": tr.width,
                "description": layouts.describe(name),
            }
        )
    for name, category, path in torcs_xml.list_torcs_tracks():
        rows.append({"name": name, "source": "torcs-data", "category": category, "path": str(path)})
    if args.json:
        print_json({"tracks": rows})
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title="kerb tracks")
    for col in ("name", "source", "category", "length", "description / path"):
        table.add_column(col)
    for r in rows:
        length = f"{r['length_m']:.0f} m" if "length_m" in r else ""
        table.add_row(
            r["name"], r["source"], r["category"], length, r.get("description", r.get("path", ""))
        )
    Console().print(table)
    if not any(r["source"] == "torcs-data" for r in rows):
        print("No TORCS track data found (apt-get install torcs-data, or set KERB_TORCS_DATA).")
    return 0


def cmd_tracks_show(args: argparse.Namespace) -> int:
    from kerb.sim.track import Track
    from kerb.viz.track_plot import plot_track

    track = Track.load(args.name, seed=args.seed)
    plot_track(track, args.out)
    info = {
        "name": track.name,
        "length_m": round(track.length, 2),
        "width_m": track.width,
        "segments": len(track.segments),
        "closure_gap_m": round(track.closure_gap, 4),
        "out": str(args.out),
    }
    if args.json:
        print_json(info)
    else:
        print(f"{track.name}: {track.length:.1f} m, {len(track.segments)} segments -> {args.out}")
    return 0


# --- drive --------------------------------------------------------------------------------


def cmd_drive(args: argparse.Namespace) -> int:
    if args.expert is None:
        print(
            "kerb drive: name a demonstrator with --expert (pcontroller, speedprofile, "
            "racingline, traffic, follower, convoy); "
            "trained policies: kerb eval DIR",
            file=sys.stderr,
        )
        return 2
    from kerb.train.config import ConfigError, env_spec_kwargs
    from kerb.train.rollout import expert_drive

    env_spec_kwargs(args.env)
    if args.opponent_speed is not None and args.opponent_speed[0] > args.opponent_speed[1]:
        raise ConfigError(f"--opponent-speed LOW HIGH needs LOW <= HIGH, got {args.opponent_speed}")
    summary, _ = expert_drive(
        args.track,
        args.laps,
        args.speed_limit,
        args.render,
        args.seed,
        expert=args.expert,
        env_id=args.env,
        opponent_speed_kmh=tuple(args.opponent_speed) if args.opponent_speed else None,
        car=args.car,
    )
    if args.render:
        summary["render"] = str(args.render)
    if args.json:
        print_json(summary)
    else:
        lap_time = summary["lap_time_s"]
        print(
            f"{summary['track']}: {summary['laps']} lap(s), last lap {lap_time} s, "
            f"mean speed {summary['mean_speed_kmh']} km/h "
            + (
                f"(limit {summary['speed_limit_kmh']}), "
                if summary["speed_limit_kmh"] is not None
                else "(no limit), "
            )
            + f"mean |trackPos| {summary['mean_abs_track_pos']}, "
            f"off track: {summary['off_track']}, ended: {summary['end']} at {summary['end_at_m']} m"
        )
        if summary["overtakes"] or summary["collision_events"] or "Traffic" in args.env:
            print(
                f"contacts: {summary['collision_events']} "
                f"({summary['collision_events_per_km']} per km), "
                f"overtakes: {summary['overtakes']}, "
                f"positions gained: {summary['positions_gained']}, "
                f"time headway under 1 s: {summary['headway_below_1s_share']:.1%} of the steps"
            )
        if args.render:
            print(f"GIF: {args.render}")
    return 0


# --- bench --------------------------------------------------------------------------------


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from kerb.apps.bench import bench_sim

    result = bench_sim(seconds=args.seconds, num_envs=args.num_envs, track=args.track)
    if args.json:
        print_json(result)
    else:
        print(f"single env through gymnasium: {result['single_env_steps_per_s']:,.0f} steps/s")
        print(
            f"batched world, {result['num_envs']} cars, full SCR sensors: "
            f"{result['batched_car_steps_per_s']:,.0f} car-steps/s"
        )
    return 0


# --- demo ---------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace) -> int:
    from kerb.apps.demo import run_demo

    report = run_demo(args.out, steps=args.steps, seed=args.seed)
    if "interrupted" in report:
        print(f"Training stopped by {report['interrupted']}: run the demo again to resume it.")
        return 130 if report["interrupted"] == "SIGINT" else 143
    out = Path(args.out)
    for run in report["seeds"]:
        for track, ev in run["held_out"].items():
            print(
                f"seed {run['seed']}, held-out {track}: {ev['laps_mean']:.0f} laps, off-track "
                f"rate {ev['off_track_rate']:.0%}, mean speed {ev['mean_speed_kmh']:.1f} km/h"
            )
    print(f"Seeds driving:   {report['seeds_driving']} of {len(report['seeds'])}")
    print(f"Report:          {out / 'report.md'}")
    print(f"Learning curves: {report['learning_curve'] or 'none (no episode ended yet)'}")
    print(f"GIF of a lap:    {report['gif']}")
    print(f"Training run:    {out / 'run'}")
    return 0


# --- train / eval / render / plot ---------------------------------------------------------


def _fmt(x: object, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _print_irl(log: dict[str, Any]) -> None:
    print(
        f"IRL: {len(log['iterations'])} RL problem(s), margins "
        f"{', '.join(f'{m:.2f}' for m in log['margins'])}, converged: {log['converged']}"
    )
    weights = dict(zip(log["features"], log["learnt_weights"], strict=True))
    print("  learnt reward weights: " + ", ".join(f"{k} {v:+.3f}" for k, v in weights.items()))
    print(f"  closest to the expert: {log['closest_run_dir']} (kerb eval it)")


def _new_run(args: argparse.Namespace) -> Any:
    """The RunConfig of ``kerb train`` without ``--resume``: the tuned default of (algo, env)
    with the command line on top."""
    from kerb.apps import defaults
    from kerb.train.config import agent_config_class, env_spec_kwargs, make_run_config

    missing = [f"--{f}" for f in ("env", "out") if getattr(args, f) is None]
    if missing:
        raise ConfigError(f"kerb train needs {', '.join(missing)} (or --resume DIR)")
    env_spec_kwargs(args.env)  # an unknown env id is named before anything else
    algo = args.algo or defaults.recommended(args.env)
    agent_config_class(algo)  # and an unknown algorithm before its budget
    overrides = _override_texts(args)
    tuned = defaults.tuned(algo, args.env)
    if tuned is None and "steps" not in overrides:
        defaults.steps(algo, args.env)  # the error naming the tuned pairs
    base = tuned.base if tuned is not None else {}
    run = make_run_config(algo, args.env, overrides, base=base)
    source = "its tuned default" if tuned is not None else "no tuned default"
    print(f"kerb train: --algo {algo} on {args.env} ({source})", file=sys.stderr)
    return run


def _override_texts(args: argparse.Namespace) -> dict[str, str]:
    """The ``key=value`` overrides with ``--steps``, ``--seed``, ``--expert`` and ``--teacher``
    folded in (each may be given one way only); a teacher's directory is made absolute, so the
    run resumes from anywhere."""
    from kerb.typed_config import split_pairs

    texts = split_pairs(args.overrides)
    for flag in ("steps", "seed", "expert", "teacher"):
        value = getattr(args, flag)
        if value is None:
            continue
        if flag in texts:
            raise ConfigError(f"{flag} is given both as --{flag} and as {flag}=")
        texts[flag] = str(value)
    if texts.get("teacher"):
        texts["teacher"] = str(Path(texts["teacher"]).resolve())
    return texts


def _with_device(run: Any, device: str) -> Any:
    """``run`` with its agent's ``device`` replaced (a run trained on a GPU resumes on a CPU,
    and the other way round); ConfigError for an agent without one or a device not here."""
    from kerb.agents.common import resolve_device

    if not hasattr(run.agent, "device"):
        raise ConfigError(f"--algo {run.train.algo} has no device key")
    resolve_device(device)
    return dataclasses.replace(run, agent=dataclasses.replace(run.agent, device=device))


def cmd_train(args: argparse.Namespace) -> int:
    from kerb.train.config import with_steps
    from kerb.train.loop import train

    progress = not args.no_progress
    if args.resume is not None:
        from kerb.typed_config import split_pairs

        given = [
            f
            for f in ("algo", "env", "out", "seed", "expert", "teacher")
            if getattr(args, f) is not None
        ]
        device = split_pairs(args.overrides) if not given else {}
        if given or set(device) - {"device"}:
            extra = [f"--{f}" for f in given] + list(args.overrides)
            raise ConfigError(
                f"kerb train --resume takes only --steps and device= (got {' '.join(extra)}); "
                "the run's config.yaml holds the rest"
            )
        from kerb.train.config import read_run_config

        run = read_run_config(args.resume)
        if args.steps is not None:
            run = dataclasses.replace(run, train=with_steps(run.train, args.steps))
        if "device" in device:
            run = _with_device(run, device["device"])
        summary = train(run, None, args.resume, resume=True, progress=progress)
    else:
        summary = train(_new_run(args), None, args.out, progress=progress)
    if "iterations" in summary:
        if args.json:
            print_json(summary)
        else:
            _print_irl(summary)
        return 0
    if args.json:
        print_json(summary)
    else:
        what = "interrupted" if summary["interrupted"] else "trained"
        print(
            f"{what} {summary['algo']} on {summary['env_id']}: {summary['steps']:,} of "
            f"{summary['target_steps']:,} steps, {summary['episodes']} episodes, "
            f"{summary['wall_time_s']:.1f} s ({summary['steps_per_s']:,.0f} steps/s)"
        )
        print(f"mean return of the recent episodes: {_fmt(summary['mean_return_recent'])}")
        phases = summary.get("phases_s") or {}
        total = sum(phases.values())
        if total > 0:
            shares = ", ".join(f"{k} {v / total:.0%}" for k, v in phases.items())
            print(f"time per phase: {shares}")
        ev = summary["final_eval"]
        if ev:
            print(
                f"last evaluation: return {ev['mean_return']:.2f}, laps {ev['laps_mean']:.2f}, "
                f"off-track rate {ev['off_track_rate']:.2f}, "
                f"mean speed {ev['mean_speed_kmh']:.1f} km/h"
            )
        print(f"run directory: {summary['run_dir']} (checkpoint {summary['checkpoint']})")
        if summary["interrupted"]:
            print(f"resume with: kerb train --resume {summary['run_dir']}")
    if summary["interrupted"] == "SIGINT":
        return 130
    return 143 if summary["interrupted"] == "SIGTERM" else 0


def cmd_eval(args: argparse.Namespace) -> int:
    from kerb.train.evaluate import evaluate

    result = evaluate(
        args.run_dir,
        env_id=args.env,
        track=args.track,
        episodes=args.episodes,
        seed=args.seed,
        max_laps=args.max_laps,
        checkpoint=args.checkpoint,
    )
    name = f"{Path(result['track']).stem}-step_{result['checkpoint_step']:09d}.json"
    out = Path(args.run_dir) / "eval" / name
    result["out"] = str(out)
    atomic_write_text(out, json.dumps(result, indent=2, default=float))
    if args.json:
        print_json(result)
    else:
        many = "per_car" in result
        runs = f"{result['cars']} cars together" if many else f"{result['episodes']} episode(s)"
        print(
            f"{result['env_id']} on {result['track']}, checkpoint step "
            f"{result['checkpoint_step']:,}, {runs}:"
        )
        print(
            f"  mean return {result['mean_return']:.2f}, laps {result['laps_completed']}, "
            f"off-track rate {result['off_track_rate']:.2f}"
        )
        print(
            f"  mean |trackPos| {result['mean_abs_track_pos']:.3f}, "
            f"mean speed {result['mean_speed_kmh']:.1f} km/h, "
            f"steer jerk {result['steer_jerk']:.4f}, "
            f"mean |lateral accel| {result['lateral_accel_mean']:.2f} m/s^2"
        )
        ends = result.get("episode_ends") or []
        if ends:
            said = (f"{e['reason']} at {e['at_m']:.0f} m after {e['laps']} lap(s)" for e in ends)
            print("  ended: " + "; ".join(said))
        if many or result["collision_events"] or result["overtakes_per_lap"]:
            per_km = result["collision_events_per_km"]
            line = (
                f"  contacts {result['collision_events']} "
                f"({'-' if per_km is None else f'{per_km:.3f}'} per km over "
                f"{result['distance_km']:.2f} km)"
            )
            if not many:
                line += (
                    f", overtakes per lap {result['overtakes_per_lap'] or 0:.2f}, "
                    f"positions gained {result['positions_gained']}"
                )
            print(line)
        print(f"  written to {out}")
    return 0


def cmd_demos_record(args: argparse.Namespace) -> int:
    from kerb.agents.demos import record_expert
    from kerb.train.config import typed_env_kwargs
    from kerb.typed_config import split_pairs

    if not args.expert:
        raise ConfigError("kerb demos record: only --expert (the P-controller) can drive for now")
    env, notes = typed_env_kwargs(args.env, split_pairs(args.env_options))
    for note in notes:
        print(f"kerb: {note}", file=sys.stderr)
    data = record_expert(
        args.env, args.episodes, args.seed, env_kwargs=env, max_steps=args.max_steps,
        speed_limit_kmh=args.speed_limit,
    )  # fmt: skip
    path = data.save(args.out)
    result = {
        "out": str(path),
        "env_id": args.env,
        "episodes": data.num_episodes,
        "steps": data.num_steps,
        "obs_shape": list(data.obs_shape),
        "action_shape": list(data.action_shape),
        "mean_reward": float(data.rewards.mean()),
    }
    if args.json:
        print_json(result)
    else:
        print(
            f"recorded {data.num_episodes} episode(s), {data.num_steps:,} steps of the "
            f"P-controller on {args.env} -> {path}"
        )
    return 0


def cmd_profile(args: argparse.Namespace) -> int:
    from kerb.apps.profile import profile_run

    result = profile_run(args.run_dir, args.checkpoint)
    if args.json:
        print_json(result)
    else:
        kind = "recurrent" if result["recurrent"] else "feed-forward"
        print(f"{result['algo']} net={result['net']} ({kind}) on {result['env_id']}:")
        print(
            f"  {result['macs_per_decision']:,} multiply-accumulates per decision, "
            f"{result['params']:,} parameters"
        )
        print(
            f"  {result['latency_ms_cpu']:.3f} ms per decision on one CPU thread "
            f"(p90 {result['latency_ms_cpu_p90']:.3f} ms)"
        )
        if result.get("latency_ms_onnx") is not None:
            print(
                f"  {result['latency_ms_onnx']:.3f} ms in onnxruntime "
                f"(p90 {result['latency_ms_onnx_p90']:.3f} ms)"
            )
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from kerb.train.evaluate import render_episode

    result = render_episode(
        args.run_dir,
        args.out,
        track=args.track,
        checkpoint=args.checkpoint,
        seed=args.seed,
        max_laps=args.max_laps,
        attention=args.attention,
        window_s=None if args.window is None else tuple(args.window),
    )
    if args.json:
        print_json(result)
    else:
        print(
            f"{result['track']}: {result['steps']} steps, {result['laps']} lap(s), "
            f"return {result['return']:.2f}, off track: {result['off_track']} -> {args.out}"
        )
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from kerb.train.plot import plot_curves

    result = plot_curves(args.run_dirs, args.out, metric=args.metric, x=args.x)
    if args.json:
        print_json(result)
    else:
        groups = ", ".join(f"{g['label']} ({g['runs']})" for g in result["groups"])
        print(f"{args.metric} of {len(result['runs'])} run(s) [{groups}] -> {args.out}")
    return 0


# --- argument types -----------------------------------------------------------------------


def _positive_int(text: str) -> int:
    """An integer >= 1 (argparse reports anything else as a usage error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


# --- parser -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from kerb.sim.layouts import DEFAULT_TRACK

    parser = argparse.ArgumentParser(prog="kerb", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    tracks = sub.add_parser("tracks", help="list and draw tracks")
    tsub = tracks.add_subparsers(dest="tracks_command", required=True)
    tl = tsub.add_parser("list", help="built-in layouts and installed TORCS tracks")
    tl.add_argument("--json", action="store_true")
    tl.set_defaults(func=cmd_tracks_list)
    ts = tsub.add_parser("show", help="draw a track to a PNG")
    ts.add_argument("name", help="built-in name, 'random', TORCS track name or XML path")
    ts.add_argument("--out", type=Path, required=True)
    ts.add_argument("--seed", type=int, default=0, help="seed of a 'random' track")
    ts.add_argument("--json", action="store_true")
    ts.set_defaults(func=cmd_tracks_show)

    drv = sub.add_parser("drive", help="drive a demonstrator (P-controller, traffic driver)")
    drv.add_argument(
        "--expert",
        nargs="?",
        const="pcontroller",
        default=None,
        choices=(  # EXPERTS
            "pcontroller",
            "speedprofile",
            "racingline",
            "traffic",
            "follower",
            "convoy",
        ),  # fmt: skip
        help="the demonstrator: pcontroller (SCR sensors only, the default), speedprofile (a "
        "speed profile of the track near the grip limit, on the centre line), racingline (the "
        "same on a minimum-curvature line, with the car's grip and downforce), traffic "
        "(follows and overtakes, reads the simulator's state), follower (the same, kept in "
        "its lane) or convoy (the follower on the centre line)",
    )
    drv.add_argument("--env", default="kerb/LaneKeeping-v0", help="env id, e.g. kerb/Traffic-v0")
    drv.add_argument(
        "--opponent-speed",
        type=_positive_float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        default=None,
        help="range of the opponents' target speeds [km/h] (default 60-80%% of the limit)",
    )
    drv.add_argument("--track", default=DEFAULT_TRACK)
    drv.add_argument(
        "--car",
        default=None,
        help="the car model: kerb (its own, the default) or a TORCS car, e.g. car1-stock1 "
        "(the SCR car; read from the installed torcs-data) or a car XML path",
    )
    drv.add_argument("--laps", type=_positive_int, default=1)
    drv.add_argument(
        "--speed-limit",
        type=_positive_float,
        default=None,
        help="[km/h] (default 90; for speedprofile, racingline: none, the profile's top speed)",
    )
    drv.add_argument("--render", type=Path, default=None, help="write a GIF of the drive")
    drv.add_argument("--seed", type=int, default=0)
    drv.add_argument("--json", action="store_true")
    drv.set_defaults(func=cmd_drive)

    bench = sub.add_parser("bench", help="throughput benchmarks")
    bsub = bench.add_subparsers(dest="bench_command", required=True)
    bs = bsub.add_parser("sim", help="simulator steps per second")
    bs.add_argument("--seconds", type=_positive_float, default=3.0)
    bs.add_argument("--num-envs", type=_positive_int, default=4096)
    bs.add_argument("--track", default=DEFAULT_TRACK)
    bs.add_argument("--json", action="store_true")
    bs.set_defaults(func=cmd_bench_sim)

    trn = sub.add_parser("train", help="train an agent into a run directory")
    trn.add_argument("--algo", default=None, help="algorithm (kerb.agents.registry.ALGOS)")
    trn.add_argument("--env", default=None, help="env id, e.g. kerb/LaneKeeping-v0")
    trn.add_argument(
        "--steps", type=_positive_int, default=None, help="env steps (default: per algo)"
    )
    trn.add_argument("--seed", type=int, default=None)
    trn.add_argument("--out", type=Path, default=None, help="new run directory")
    trn.add_argument("--resume", type=Path, default=None, metavar="DIR", help="continue a run")
    trn.add_argument(
        "--expert",
        default=None,
        help="demonstrator of bc/dagger: pcontroller (the default), speedprofile, racingline, "
        "traffic, follower or convoy",
    )
    trn.add_argument(
        "--teacher",
        default=None,
        metavar="RUN_DIR",
        help="a trained kerb run (on a sensor env) that labels for bc/dagger instead",
    )
    trn.add_argument("--no-progress", action="store_true", help="no progress bar")
    trn.add_argument("--json", action="store_true")
    trn.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="train options (num_envs=8, eval_every=...), env.KEY=VALUE env options, and the "
        "agent's options (lr=1e-3, hidden=64,64)",
    )
    trn.set_defaults(func=cmd_train)

    ev = sub.add_parser("eval", help="evaluate a run's checkpoint from the start line")
    ev.add_argument("run_dir", type=Path)
    ev.add_argument("--track", default=None, help="default: the run's eval_track")
    ev.add_argument(
        "--episodes", type=_positive_int, default=None, help="default: the run's eval_episodes"
    )
    ev.add_argument("--env", default=None, help="env id (default: the run's)")
    ev.add_argument(
        "--checkpoint",
        default="auto",
        help="auto (best if the run kept one, else latest), latest, best, a step or step_XXXXXXXXX",
    )
    ev.add_argument("--max-laps", type=_positive_int, default=3)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=cmd_eval)

    demos = sub.add_parser("demos", help="demonstration datasets")
    demos_sub = demos.add_subparsers(dest="demos_cmd", required=True)
    rec = demos_sub.add_parser("record", help="record the P-controller's driving")
    rec.add_argument("--expert", action="store_true", help="the P-controller drives")
    rec.add_argument("--env", default="kerb/LaneKeeping-v0")
    rec.add_argument("--episodes", type=_positive_int, default=5)
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--max-steps", type=_positive_int, default=None, help="per episode")
    rec.add_argument(
        "--speed-limit", type=_positive_float, default=None, help="km/h (default: the env's)"
    )
    rec.add_argument("--out", type=Path, required=True)
    rec.add_argument("--json", action="store_true")
    rec.add_argument("env_options", nargs="*", metavar="KEY=VALUE", help="env options (track=...)")
    rec.set_defaults(func=cmd_demos_record)

    prof = sub.add_parser("profile", help="compute cost of one decision of a run's policy")
    prof.add_argument("run_dir", type=Path)
    prof.add_argument("--checkpoint", default="auto")
    prof.add_argument("--json", action="store_true")
    prof.set_defaults(func=cmd_profile)

    rnd = sub.add_parser("render", help="a GIF of one deterministic episode of a run")
    rnd.add_argument("run_dir", type=Path)
    rnd.add_argument("--out", type=Path, required=True)
    rnd.add_argument("--track", default=None, help="default: the run's eval_track")
    rnd.add_argument("--checkpoint", default="auto")
    rnd.add_argument("--max-laps", type=_positive_int, default=1)
    rnd.add_argument(
        "--attention", action="store_true", help="show the soft attention or glimpse locations"
    )
    rnd.add_argument(
        "--window",
        type=float,
        nargs=2,
        metavar=("START", "END"),
        default=None,
        help="keep only this part of the drive in the GIF [s of simulated time]",
    )
    rnd.add_argument("--seed", type=int, default=0)
    rnd.add_argument("--json", action="store_true")
    rnd.set_defaults(func=cmd_render)

    plt = sub.add_parser("plot", help="learning curves of runs to a PNG")
    plt.add_argument("run_dirs", type=Path, nargs="+", metavar="DIR")
    plt.add_argument("--out", type=Path, required=True)
    plt.add_argument("--metric", default="charts/episode_return")
    plt.add_argument("--x", default="step", choices=("step", "wall_time_s"))
    plt.add_argument("--json", action="store_true")
    plt.set_defaults(func=cmd_plot)

    demo = sub.add_parser("demo", help="the main job: see README")
    demo.add_argument("--out", default="runs/demo")
    demo.add_argument(
        "--steps", type=_positive_int, default=None, help="training budget [env steps]"
    )
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=cmd_demo)

    from kerb.apps.cli.export import add_export_parser
    from kerb.apps.cli.reproduce import add_reproduce_parser
    from kerb.apps.cli.serve import add_serve_parser
    from kerb.apps.cli.torcs import add_torcs_parser
    from kerb.apps.cli.tune import add_tune_parser

    add_export_parser(sub)
    add_reproduce_parser(sub)
    add_serve_parser(sub)
    add_torcs_parser(sub)
    add_tune_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # key=value overrides may follow options too (kerb train ... lr=1e-3 --steps N gamma=0.99)
    if extra and isinstance(getattr(args, "overrides", None), list):
        stray = [t for t in extra if t.startswith("-") or "=" not in t]
        if not stray:
            args.overrides = [*args.overrides, *extra]
            extra = []
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args.func(args) or 0)
    except KerbError as err:
        print(f"kerb: error: {err}", file=sys.stderr)
        return 2
