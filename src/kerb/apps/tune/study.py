"""``kerb tune``: search an agent's and its env's keys with Optuna, every trial a ``kerb
train`` run from the tuned default of (algo, env) judged on its validation track only.

Optuna (not Ray Tune) does the search: it is a library, not a service, so a search runs on
one machine with nothing started, its study lives in one SQLite file that a killed search
resumes from, and its ask-and-tell interface lets the trials' rungs run anywhere (worker
processes here, Ray tasks on a cluster with ``--ray``). The sampler is TPE, seeded; bad trials
are stopped early by the median rule (a trial whose score at a rung is below the median of the
earlier trials at that rung stops there).

A trial trains ``seeds`` runs of one configuration in rungs: to each multiple of the run's
``eval_every`` (its validation evaluations), then to the budget. Its score at a rung is its
worst seed's best validation score so far (:func:`kerb.apps.tune.rungs.validation_score`).

Layout of the output directory::

    DIR/tune.json          what is searched (algo, env, budget, seeds, space, rungs)
    DIR/study.db           Optuna's study (SQLite)
    DIR/trials/trialNNNN/seed<k>/run/   the kerb run directory of one seed of one trial
    DIR/trials/trialNNNN/seed<k>/rung<STEP>.json   one finished rung
    DIR/trials.json        every trial: its point, its scores per rung, its state
    DIR/best.yaml          the best configuration, as an entry of the tuned defaults
    DIR/search.json        the record of the search: trials, budget, scores, provenance
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from kerb.apps.tune.rungs import RungTask, train_rung
from kerb.apps.tune.space import Param, sample, space
from kerb.apps.tune.write_default import dump_entry
from kerb.errors import ConfigError, KerbError
from kerb.fileio import atomic_write_text

TUNE_FILE = "tune.json"
STUDY_FILE = "study.db"
TRIALS_FILE = "trials.json"
BEST_FILE = "best.yaml"
SEARCH_FILE = "search.json"
ERROR_FILE = "error.txt"
TRIAL_SEED_BASE = 100
"""Trials train seeds 100, 101, ...: never the seeds 0-4 that a before/after comparison judges."""
STUDY_NAME = "kerb-tune"


class TuneError(KerbError, ValueError):
    """A tune directory that does not fit the search asked for."""


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """What one search is (``tune.json``); a resumed search must ask for the same."""

    algo: str
    env_id: str
    budget: int
    """Env steps per seed of a trial."""
    seeds: tuple[int, ...]
    rungs: tuple[int, ...]
    """Steps at which a trial is scored and may be stopped (the last is the budget)."""
    fixed: tuple[tuple[str, str], ...]
    """Overrides every trial gets (``key=value`` texts, not searched)."""
    space: tuple[tuple[str, str, tuple[Any, ...]], ...]
    """(key, kind, values) of every searched key."""
    sampler_seed: int

    def to_plain(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def plan_rungs(budget: int, eval_every: int) -> tuple[int, ...]:
    """The rung steps of a trial: every multiple of ``eval_every`` below ``budget``, then it."""
    if eval_every <= 0:
        raise ConfigError(
            "kerb tune scores trials by their validation evaluations: the run needs "
            "eval_every > 0 (set it with eval_every=N)"
        )
    return (*range(eval_every, budget, eval_every), budget)


def _tuned_base(algo: str, env_id: str) -> dict[str, Any]:
    from kerb.apps import defaults

    tuned = defaults.tuned(algo, env_id)
    return tuned.base if tuned is not None else {}


def baseline_point(params: tuple[Param, ...], run: Any) -> dict[str, Any]:
    """The point of the space that ``run`` (a RunConfig) is: each searched key's value in it,
    as Optuna parameters; ConfigError when one is not a point of the space."""
    from kerb.envs.core import TaskConfig

    env_defaults = {f.name: f.default for f in dataclasses.fields(TaskConfig)}
    point = {}
    for p in params:
        if p.key.startswith("env."):
            name = p.key[len("env.") :]
            value = run.train.env_options.get(name, env_defaults.get(name))
        elif hasattr(run.train, p.key):
            value = getattr(run.train, p.key)
        else:
            value = functools.reduce(getattr, p.key.split("."), run.agent)
        point[p.key] = p.optuna_value(value)
    return point


def _check_validation_only(run: Any) -> None:
    from kerb.apps.protocol import held_out_tracks

    if run.train.eval_track in held_out_tracks():
        raise ConfigError(
            f"kerb tune judges trials on a validation track, and eval_track "
            f"{run.train.eval_track!r} is a held-out one: set eval_track=training"
        )


def _make_spec(
    algo: str, env_id: str, budget: int | None, seeds: int, fixed: dict[str, str],
    sampler_seed: int,
) -> tuple[TuneSpec, dict[str, Any], Any]:  # fmt: skip
    """The search's spec, the tuned base and the default run with the fixed overrides."""
    from kerb.train.config import env_spec_kwargs, make_run_config

    env_spec_kwargs(env_id)  # an unknown env id is named first
    params = space(algo)
    base = _tuned_base(algo, env_id)
    if budget is None:
        if "steps" not in base:
            raise ConfigError(f"no tuned default for --algo {algo} on {env_id}: pass --budget N")
        budget = int(base["steps"])
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    for key in ("seed", "steps"):
        if key in fixed:
            raise ConfigError(f"kerb tune sets {key} itself (--seeds, --budget): drop {key}=")
    searched = {p.key for p in params} & set(fixed)
    if searched:
        raise ConfigError(f"{', '.join(sorted(searched))} is searched: it cannot also be fixed")
    run = make_run_config(algo, env_id, {**fixed, "steps": str(budget)}, base=base)
    _check_validation_only(run)
    spec = TuneSpec(
        algo=algo,
        env_id=env_id,
        budget=budget,
        seeds=tuple(range(TRIAL_SEED_BASE, TRIAL_SEED_BASE + seeds)),
        rungs=plan_rungs(budget, run.train.eval_every),
        fixed=tuple(sorted(fixed.items())),
        space=tuple((p.key, p.kind, p.values) for p in params),
        sampler_seed=sampler_seed,
    )
    return spec, base, run


def _check_resume(out: Path, spec: TuneSpec) -> None:
    path = out / TUNE_FILE
    plain = spec.to_plain()
    if out.exists() and not out.is_dir():
        raise TuneError(f"--out {out} is a file, not a search directory")
    if path.exists():
        try:
            saved = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise TuneError(f"{path} is unreadable ({err}): use a new --out") from None
        diffs = sorted(k for k in plain if saved.get(k) != plain[k])
        if diffs:
            raise TuneError(
                f"{out} holds another search ({', '.join(diffs)} differ): use a new --out, or "
                "the same options to resume it"
            )
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(plain, indent=2))


@dataclasses.dataclass
class _Live:
    """A trial in progress."""

    trial: Any
    overrides: dict[str, str]
    directory: Path
    rung: int = 0
    best: dict[int, float] = dataclasses.field(default_factory=dict)
    """Best validation score so far per seed."""
    waiting: set[int] = dataclasses.field(default_factory=set)
    """Seeds whose current rung is still running."""


def _open_study(out: Path, seed: int, n_trials: int) -> Any:
    """The study in ``out`` (created or loaded). The sampler's seed is ``seed`` plus the trials
    already there, so a resumed search draws new points, the same ones for the same history."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = f"sqlite:///{(out / STUDY_FILE).resolve()}"
    try:
        before = len(optuna.load_study(study_name=STUDY_NAME, storage=storage).trials)
    except KeyError:
        before = 0
    startup = min(10, max(3, n_trials // 3))
    sampler = optuna.samplers.TPESampler(seed=seed + before, n_startup_trials=startup)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=0)
    return optuna.create_study(
        study_name=STUDY_NAME,
        storage=storage,
        direction="maximize",
        sampler=sampler,
        pruner=pruner,
        load_if_exists=True,
    )


def _recover(study: Any, log: Callable[[str], None]) -> None:
    """Trials left running by a killed search are closed as killed and queued again with the
    same point and directory (their runs resume from their checkpoints)."""
    from optuna.trial import TrialState

    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        study._storage.set_trial_user_attr(t._trial_id, "killed", True)
        study.tell(t.number, state=TrialState.FAIL)
        attrs = {"dir": t.user_attrs.get("dir", _trial_dir_name(t.number))}
        study.enqueue_trial(t.params, user_attrs=attrs)
        log(f"  trial {t.number} was running when the search stopped: it resumes")


def _trial_dir_name(number: int) -> str:
    return f"trial{number:04d}"


def _counted(study: Any) -> int:
    """Trials that count towards ``--trials``: all but the killed ones and the queued ones."""
    from optuna.trial import TrialState

    return sum(
        1
        for t in study.get_trials(deepcopy=False)
        if t.state != TrialState.WAITING and not t.user_attrs.get("killed")
    )


def tune(
    algo: str,
    env_id: str,
    out: str | Path,
    *,
    trials: int,
    budget: int | None = None,
    seeds: int = 1,
    fixed: dict[str, str] | None = None,
    workers: int = 1,
    ray_address: str | None = None,
    cpus_per_trial: float = 1.0,
    sampler_seed: int = 0,
    write_default: bool = False,
    command: list[str] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run (or resume) a search of ``trials`` trials into ``out``; the search record.

    The first trial of a new search is the tuned default itself (with ``fixed``). With
    ``write_default`` the best configuration becomes the tuned default of (algo, env), with
    ``search`` naming this search's record.
    """
    from kerb.apps.provenance import provenance

    if trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {trials}")
    out = Path(out)
    fixed = dict(fixed or {})
    spec, base, default_run = _make_spec(algo, env_id, budget, seeds, fixed, sampler_seed)
    params = space(algo)
    _check_resume(out, spec)
    import optuna

    prov = provenance()
    prov["versions"]["optuna"] = optuna.__version__
    session: dict[str, Any] = {"provenance": prov, "command": command, "rungs": 0,
                               "previous": _previous_sessions(out)}  # fmt: skip
    study = _open_study(out, sampler_seed, trials)
    _recover(study, log)
    if not study.get_trials(deepcopy=False):
        study.enqueue_trial(baseline_point(params, default_run), user_attrs={"baseline": True})
    log(
        f"kerb tune: --algo {algo} on {env_id}, {trials} trials of {spec.budget} steps x "
        f"{len(spec.seeds)} seed(s), rungs at {list(spec.rungs)} ({_counted(study)} started)"
    )
    session["t0"] = time.perf_counter()
    with _pool(ray_address, workers, cpus_per_trial, log) as pool:
        live: dict[int, _Live] = {}
        queue: list[tuple[int, int]] = []

        def submit(number: int, seed: int) -> None:
            trial = live[number]
            task = RungTask(
                algo, env_id, base, {**fixed, **trial.overrides}, seed,
                spec.rungs[trial.rung], str((trial.directory / f"seed{seed}").resolve()),
            )  # fmt: skip
            trial.waiting.add(seed)
            pool.submit((number, seed), task)

        def start_trial() -> None:
            trial = study.ask()
            overrides = sample(params, trial)
            name = trial.user_attrs.get("dir") or _trial_dir_name(trial.number)
            trial.set_user_attr("dir", name)
            trial.set_user_attr("overrides", overrides)
            live[trial.number] = _Live(trial, overrides, out / "trials" / name)
            log(f"  trial {trial.number}: {_show(overrides)}")
            queue.extend((trial.number, s) for s in spec.seeds)

        in_flight = 0
        while True:
            while in_flight < pool.slots:
                if not queue and _counted(study) < trials:
                    start_trial()
                if not queue:
                    break
                submit(*queue.pop(0))
                in_flight += 1
            if in_flight == 0:
                break
            (number, seed), result, err = pool.next_done()
            in_flight -= 1
            trial = live.get(number)
            if trial is None:
                continue  # a seed of a trial that failed meanwhile
            trial.waiting.discard(seed)
            if err is not None:
                _fail(study, trial, seed, err, log)
                live.pop(number)
                queue[:] = [q for q in queue if q[0] != number]
            else:
                trial.best[seed] = max(trial.best.get(seed, -1.0), float(result["score"]))
                if trial.waiting or any(q[0] == number for q in queue):
                    continue
                following = _rung_done(study, spec, trial, log)
                if following:
                    queue.extend(following)
                else:
                    live.pop(number)
            session["rungs"] += 1
            _write_outputs(out, spec, study, base, session)
    record = _write_outputs(out, spec, study, base, session)
    if write_default:
        from kerb.apps.tune.write_default import write_tuned_default

        path = write_tuned_default(algo, env_id, record["best"]["entry"], out / SEARCH_FILE)
        log(f"  wrote the tuned default of ({algo}, {env_id}) into {path}")
    _log_table(record, log)
    return record


def _rung_done(study: Any, spec: TuneSpec, trial: _Live, log: Callable[[str], None]) -> list:
    """Report a trial's finished rung; the tasks of its next rung (none when it ends)."""
    from optuna.trial import TrialState

    step = spec.rungs[trial.rung]
    score = min(trial.best[s] for s in spec.seeds)
    trial.trial.report(score, step)
    last = trial.rung == len(spec.rungs) - 1
    if last:
        study.tell(trial.trial, score)
        log(f"  trial {trial.trial.number}: {score:.1f} at {step} steps (done)")
        return []
    if trial.trial.should_prune():
        study.tell(trial.trial, state=TrialState.PRUNED)
        log(f"  trial {trial.trial.number}: {score:.1f} at {step} steps: stopped early")
        return []
    log(f"  trial {trial.trial.number}: {score:.1f} at {step} steps")
    trial.rung += 1
    return [(trial.trial.number, s) for s in spec.seeds]


def _fail(study: Any, trial: _Live, seed: int, err: BaseException, log: Callable) -> None:
    from optuna.trial import TrialState

    text = "".join(traceback.format_exception(err))
    directory = trial.directory / f"seed{seed}"
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_text(directory / ERROR_FILE, text)
    trial.trial.set_user_attr("error", f"{type(err).__name__}: {err}"[:500])
    study.tell(trial.trial, state=TrialState.FAIL)
    log(f"  trial {trial.trial.number} FAILED (seed {seed}): {type(err).__name__}: {err}")


@contextlib.contextmanager
def _pool(ray_address: str | None, workers: int, cpus: float, log: Callable) -> Iterator[Any]:
    """The pool of the search: local processes, or Ray tasks on ``ray_address``."""
    from kerb.apps.tune.pools import LocalPool, RayPool

    if ray_address is None:
        if workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {workers}")
        pool: Any = LocalPool(train_rung, workers)
        try:
            yield pool
        finally:
            pool.close()
        return
    from kerb.apps.experiments.ray_cluster import joined
    from kerb.procs import descendants_guarded

    # A local cluster's agents outlive a killed driver: the guard ends them too.
    with descendants_guarded(), joined(ray_address, log) as ray:
        pool = RayPool(ray, train_rung, cpus)
        log(f"  Ray: {pool.slots} rung(s) at once ({cpus} CPU each)")
        try:
            yield pool
        finally:
            pool.close()


def _show(overrides: dict[str, str]) -> str:
    return " ".join(f"{k}={v}" for k, v in overrides.items())


def _trial_rows(study: Any, out: Path) -> list[dict[str, Any]]:
    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state.name == "WAITING":
            continue
        name = t.user_attrs.get("dir", _trial_dir_name(t.number))
        seeds = {}
        for seed_dir in sorted((out / "trials" / name).glob("seed*")):
            rungs = sorted(seed_dir.glob("rung*.json"), key=lambda p: int(p.stem[4:]))
            seeds[seed_dir.name] = [json.loads(p.read_text()) for p in rungs]
        rows.append(
            {
                "number": t.number,
                "state": "KILLED" if t.user_attrs.get("killed") else t.state.name,
                "baseline": bool(t.user_attrs.get("baseline")),
                "overrides": t.user_attrs.get("overrides", {}),
                "score": t.value,
                "scores_by_step": {str(k): v for k, v in sorted(t.intermediate_values.items())},
                "dir": f"trials/{name}",
                "error": t.user_attrs.get("error"),
                "train_wall_time_s": round(
                    sum(r[-1]["train_wall_time_s"] for r in seeds.values() if r), 1
                ),
                "rungs": seeds,
            }
        )
    return rows


def best_entry(base: dict[str, Any], spec: TuneSpec, overrides: dict[str, str]) -> dict[str, Any]:
    """The tuned-default entry of a configuration: the base's sections with the fixed and
    searched overrides typed into them, at the search's budget."""
    from kerb.train.config import make_run_config, split_overrides
    from kerb.typed_config import to_plain

    texts = {**dict(spec.fixed), **overrides}
    run = make_run_config(spec.algo, spec.env_id, {**texts, "steps": str(spec.budget)}, base=base)
    train_t, env_t, agent_t = split_overrides(texts)
    train = {**dict(base.get("train") or {})}
    train.update({k: to_plain(getattr(run.train, k)) for k in train_t})
    env = {**dict(base.get("env") or {})}
    env.update({k: to_plain(run.train.env_options[k]) for k in env_t})
    agent = {**dict(base.get("agent") or {})}
    agent.update({k: to_plain(functools.reduce(getattr, k.split("."), run.agent)) for k in agent_t})
    return {"steps": spec.budget, "train": train, "env": env, "agent": agent}


def _write_outputs(
    out: Path, spec: TuneSpec, study: Any, base: dict[str, Any], session: dict[str, Any]
) -> dict[str, Any]:
    """Rewrite trials.json, best.yaml and search.json from the study; the search record.
    Its ``sessions`` are the runs of ``kerb tune`` that trained rungs, each with its
    provenance and wall time (a resume that trains nothing adds none)."""
    rows = _trial_rows(study, out)
    atomic_write_text(out / TRIALS_FILE, json.dumps(rows, indent=2))
    done = [r for r in rows if r["state"] == "COMPLETE"]
    best = max(done, key=lambda r: r["score"], default=None)
    baseline = next((r for r in rows if r["baseline"]), None)
    record: dict[str, Any] = {
        "search": "kerb tune",
        **spec.to_plain(),
        "objective": "worst seed's best validation score: laps/max_laps x mean speed [km/h], "
        "a speed over the limit counted as far below it",
        "trials": [{k: v for k, v in r.items() if k != "rungs"} for r in rows],
        "baseline_score": baseline["score"] if baseline else None,
        "best": None,
        "train_wall_time_s": round(sum(r["train_wall_time_s"] for r in rows), 1),
    }
    sessions = list(session["previous"])
    from kerb.apps.provenance import load_1min

    session["provenance"]["machine"]["load_1min_end"] = load_1min()
    now = {
        **{k: v for k, v in session["provenance"].items() if not k.startswith("_")},
        "command": session["command"] or session["provenance"].get("command"),
        "wall_time_s": round(time.perf_counter() - session["t0"], 1),
        "rungs": session["rungs"],
    }
    if session["rungs"] or not sessions:
        sessions.append(now)
    record["sessions"] = sessions
    record["wall_time_s"] = round(sum(s["wall_time_s"] for s in sessions), 1)
    record["provenance"] = sessions[-1]
    if best is not None:
        entry = best_entry(base, spec, best["overrides"])
        record["best"] = {"number": best["number"], "score": best["score"],
                          "overrides": best["overrides"], "entry": entry}  # fmt: skip
        text = (
            f"# The best of {len(rows)} trials of `kerb tune --algo {spec.algo} --env "
            f"{spec.env_id}` (trial {best['number']}, score {best['score']}),\n"
            f"# as an entry of kerb/apps/defaults/{spec.env_id.removeprefix('kerb/')}.yaml\n"
        )
        atomic_write_text(out / BEST_FILE, text + dump_entry(spec.algo, entry))
    atomic_write_text(out / SEARCH_FILE, json.dumps(record, indent=2))
    return record


def _previous_sessions(out: Path) -> list[dict[str, Any]]:
    """The sessions an earlier ``search.json`` in ``out`` recorded (none for a new search)."""
    path = out / SEARCH_FILE
    if not path.exists():
        return []
    try:
        saved = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise TuneError(f"{path} is unreadable ({err}): use a new --out") from None
    return [s for s in saved.get("sessions", []) if s.get("rungs")]


def _log_table(record: dict[str, Any], log: Callable[[str], None]) -> None:
    log(f"  {'trial':>5}  {'state':<8} {'score':>7}  point")
    for row in record["trials"]:
        score = "" if row["score"] is None else f"{row['score']:.1f}"
        mark = " (the default)" if row["baseline"] else ""
        log(f"  {row['number']:>5}  {row['state']:<8} {score:>7}  {_show(row['overrides'])}{mark}")
    best = record["best"]
    if best is None:
        log("  no trial finished")
    else:
        default = record["baseline_score"]
        log(f"  best: trial {best['number']}, {best['score']:.1f} (the default: {default})")
