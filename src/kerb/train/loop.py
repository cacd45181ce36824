"""The training loop shared by every algorithm: collect, observe, update, log, evaluate, save.

One vector step is ``obs -> agent.act(explore=True) -> venv.step -> agent.observe(obs, a, r,
true_next_obs, terminated, truncated) -> agent.update()``; ``step`` counts env transitions
summed over sub-environments. Logged keys: ``charts/episode_return``, ``charts/episode_length``,
``charts/laps`` (mean over the episodes that ended at a step), every ``log_every`` steps
``charts/steps_per_s``, ``charts/episodes``, ``charts/updates_per_s`` and the agent's update
metrics (``losses/*`` averaged over the window, other keys at their last value), and ``eval/*``
after each evaluation.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import signal
import sys
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kerb.agents.base import Agent
from kerb.agents.irl import IRLConfig
from kerb.errors import KerbError
from kerb.train.checkpoint import (
    STATE_FILE,
    CheckpointError,
    check_fits,
    load_checkpoint,
    resolve_checkpoint,
    restore_agent,
    restore_env,
    save_best,
    save_checkpoint,
    snapshot_env,
)
from kerb.train.config import (
    ConfigError,
    RunConfig,
    TrainConfig,
    action_tiling,
    agent_config_class,
    build_agent,
    make_agent_config,
    read_run_config,
    to_plain,
    write_run_config,
)
from kerb.train.evaluate import METRIC_KEYS, evaluate, make_eval_env
from kerb.train.evaluate_cars import is_many_car
from kerb.train.logger import Logger
from kerb.train.write_errors import concerns, dir_identity, run_dir_gone, write_failure

MEMBER_KEYS = ("laps_mean", "off_track_rate", "mean_speed_kmh")
"""Evaluation metrics logged per member of a population (``eval/member<k>/...``)."""

LOCK_FILE = ".lock"
RECENT_EPISODES = 100
_CHECK_EVERY = 32
"""Vector steps between checks of the wall clock (time-based checkpoints, progress bar)."""


@dataclass
class LoopState:
    """The loop's counters and running sums (saved in ``train_state.json``)."""

    step: int = 0
    episodes: int = 0
    wall_time_s: float = 0.0
    update_calls: int = 0
    ep_return: list[float] = field(default_factory=list)
    ep_length: list[int] = field(default_factory=list)
    recent_returns: list[float] = field(default_factory=list)
    loss_sums: dict[str, float] = field(default_factory=dict)
    loss_counts: dict[str, int] = field(default_factory=dict)
    last_values: dict[str, float] = field(default_factory=dict)
    last_eval: dict[str, float] | None = None
    last_eval_step: int = -1
    best_score: list[float] | None = None
    """(laps, return) of the best evaluation so far (with ``keep_best``)."""

    def to_plain(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_plain(cls, data: Mapping[str, Any]) -> LoopState:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


class _StopRequest:
    """Turns SIGINT/SIGTERM into a flag the loop checks (main thread only)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, _frame: object) -> None:
        self.signum = signum

    @contextlib.contextmanager
    def installed(self) -> Iterator[_StopRequest]:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        try:
            yield self
        finally:
            for sig, handler in self._previous.items():
                signal.signal(sig, handler)


@contextlib.contextmanager
def _run_lock(run_dir: Path) -> Iterator[None]:
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / LOCK_FILE, "a") as fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"another kerb train is running in {run_dir}") from None
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


class _Progress:
    """A rich progress bar with the live mean return and steps/s (no-op when disabled)."""

    def __init__(self, enabled: bool, total: int, start: int, description: str) -> None:
        self._bar = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[sps]:>7} steps/s"),
            TextColumn("return {task.fields[ret]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
        )
        self._task = self._bar.add_task(description, total=total, completed=start, sps="-",
                                        ret="-")  # fmt: skip
        self._bar.start()

    def update(self, step: int, steps_per_s: float, mean_return: float | None) -> None:
        if self._bar is None:
            return
        ret = "-" if mean_return is None else f"{mean_return:.1f}"
        self._bar.update(self._task, completed=step, sps=f"{steps_per_s:,.0f}", ret=ret)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


AgentInit = Callable[[Agent], None]
"""Sets a fresh agent's weights before training (e.g. an actor from another run); a resumed
run then loads its own checkpoint over them."""


def _agent_config(cfg: TrainConfig, agent: Any, base: Any = None) -> tuple[Any, tuple[str, ...]]:
    """A typed agent config from a config instance, overrides (texts or values) or None;
    overrides apply over ``base`` (a saved config), else over the defaults with the run's seed
    and the env's observation layout."""
    algo = cfg.algo
    if agent is None or isinstance(agent, Mapping):
        if base is not None:
            config, notes = make_agent_config(algo, agent or {}, base=to_plain(base))
        else:
            config, notes = make_agent_config(algo, agent or {}, train=cfg)
        return config, tuple(notes)
    expected = agent_config_class(algo)
    if not isinstance(agent, expected):
        raise ConfigError(f"--algo {algo} takes a {expected.__name__}, got {type(agent).__name__}")
    return agent, ()


def _resolve_config(
    cfg: TrainConfig | RunConfig | None, agent: Any, out: Path, resume: bool
) -> tuple[RunConfig, bool]:
    """The run to train and whether it was read back from ``out``."""
    if isinstance(cfg, RunConfig):
        if agent is not None:
            raise ConfigError("train() takes the agent's config in the RunConfig or as agent=")
        cfg, agent, notes = cfg.train, cfg.agent, cfg.notes
    else:
        notes = ()
    if not resume:
        if cfg is None:
            raise ConfigError("train() needs a TrainConfig unless resume=True")
        if out.exists() and (not out.is_dir() or any(p.name != LOCK_FILE for p in out.iterdir())):
            raise ConfigError(
                f"{out} exists and is not empty; pick a new --out or resume it with "
                f"kerb train --resume {out}"
            )
        config, more = _agent_config(cfg, agent)
        return RunConfig(cfg, config, notes + more), False
    run = read_run_config(out)
    saved = run.train
    if cfg is not None:
        diffs = [
            f"{f.name} (saved {getattr(saved, f.name)!r}, given {getattr(cfg, f.name)!r})"
            for f in fields(TrainConfig)
            if f.name != "steps" and getattr(saved, f.name) != getattr(cfg, f.name)
        ]
        if diffs:
            raise ConfigError(f"resume of {out}: the config differs in {', '.join(diffs)}")
        saved = cfg
    saved_agent = run.agent
    if agent is not None:
        given, _ = _agent_config(saved, agent, base=run.agent)
        # The device may change (a run trained on a GPU resumes on a CPU): nothing else.
        if isinstance(getattr(given, "device", None), str):
            saved_agent = replace(run.agent, device=given.device)
        if given != saved_agent:
            raise ConfigError(
                f"resume of {out}: the agent config {to_plain(given)} differs from the saved "
                f"{to_plain(run.agent)}"
            )
    return RunConfig(saved, saved_agent, run.notes), True


def train(
    cfg: TrainConfig | RunConfig | None,
    agent: Any,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    *,
    init_agent: AgentInit | None = None,
) -> dict[str, Any]:
    """Train an agent into the run directory ``out_dir``; a summary dict.

    ``agent`` is the agent's config (an instance of the registry's class for ``cfg.algo``),
    its overrides as a mapping (texts or values), or None for its defaults; a
    :class:`RunConfig` as ``cfg`` carries its own. A new run needs ``cfg`` and an empty (or
    absent) ``out_dir``. With ``resume=True`` the run's ``config.yaml`` and latest checkpoint
    are read back (``cfg``, if given, may only change ``steps``) and training continues exactly
    where the checkpoint left it. SIGINT and SIGTERM save a checkpoint and return
    (``summary["interrupted"]`` names the signal). ``init_agent`` sets a fresh agent's weights.
    """
    out = Path(out_dir)
    run, resumed = _resolve_config(cfg, agent, out, resume)
    irl = isinstance(run.agent, IRLConfig)
    identity = None
    try:
        with _run_lock(out):
            identity = dir_identity(out)
            if irl:
                from kerb.train.irl_driver import irl_train

                return irl_train(run.train, run.agent, out, progress=progress)
            return _Trainer(run, resumed, out, progress, init_agent, identity).run()
    except KerbError:
        raise
    except OSError as err:
        if not concerns(err, out, identity):
            raise
        raise write_failure(
            err, out, last_checkpoint=_latest_or_none(out), identity=identity, resumable=not irl
        ) from None


def _latest_or_none(run_dir: Path) -> Path | None:
    """The checkpoint ``latest`` names, if it is there."""
    try:
        return resolve_checkpoint(run_dir, "latest")
    except CheckpointError:
        return None


class _Trainer:
    """One training session (a fresh run or a resumed one)."""

    def __init__(
        self,
        run: RunConfig,
        resumed: bool,
        out: Path,
        progress: bool,
        init_agent: AgentInit | None,
        identity: tuple[int, int] | None = None,
    ) -> None:
        import kerb
        from kerb.envs.actions import TiledVectorActions

        cfg = run.train
        self.cfg = cfg
        self.out = out
        self.identity = identity
        self.resumed = resumed
        for note in run.notes if not resumed else ():
            print(f"kerb train: {note}", file=sys.stderr)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        venv = kerb.make_vec(cfg.env_id, cfg.num_envs, **cfg.env_options)
        obs_space, action_space = venv.single_observation_space, venv.single_action_space
        self.agent: Agent = build_agent(cfg, run.agent, obs_space, action_space, cfg.num_envs)
        if init_agent is not None:
            init_agent(self.agent)
        if getattr(self.agent, "population", 1) > 1 and not cfg.eval_every and not resumed:
            print(
                "kerb train: a population without evaluations (eval_every=0) never chooses: "
                "member 0 stays the policy and no member copies another",
                file=sys.stderr,
            )
        self.eval_agent: Agent | None = None
        if cfg.eval_every:
            self.eval_agent = build_agent(cfg, run.agent, obs_space, action_space, cfg.num_envs)
        bind_expert = getattr(self.agent, "bind_expert", None)
        if bind_expert is not None:
            from kerb.agents.dagger import expert_source
            from kerb.train.teacher import teacher_source

            acfg = self.agent.config
            line = {
                k: v
                for k, v in (
                    ("grip_scale", getattr(acfg, "expert_grip_scale", 0.0)),
                    ("margin_m", getattr(acfg, "expert_margin_m", 0.0)),
                )
                if v
            }
            bind_expert(teacher_source(acfg.teacher, venv) if acfg.teacher else
                        expert_source(acfg.expert, venv, line))  # fmt: skip
        if self.agent.discrete:
            venv = TiledVectorActions(venv, action_tiling(self.agent))
        self.venv = venv
        self.obs, _ = venv.reset(seed=cfg.seed)
        self.agent.start_episodes(np.ones(cfg.num_envs, dtype=np.bool_))
        self.state = LoopState(ep_return=[0.0] * cfg.num_envs, ep_length=[0] * cfg.num_envs)
        self.env_restored = True
        self.last_checkpoint: Path | None = None
        if resumed:
            self._restore()
        write_run_config(out, run)
        self.logger = Logger(out, resume_step=self.state.step if resumed else None)
        self.progress = _Progress(
            progress and sys.stderr.isatty(),
            cfg.steps,
            self.state.step,
            f"{cfg.algo} {cfg.env_id}",
        )
        self.eval_env = None
        self.phases = [0.0, 0.0, 0.0, 0.0]
        """Seconds of this session in the agent's act, the env's step, observe and update."""

    # --- resume ---------------------------------------------------------------------------

    def _restore(self) -> None:
        cfg = self.cfg
        ckpt = load_checkpoint(self.out)
        check_fits(ckpt, cfg.algo, cfg.env_id)
        self.last_checkpoint = ckpt.path
        restore_agent(self.agent, ckpt)
        ckpt.restore_global_rng()
        ts = ckpt.train_state
        self.state = LoopState.from_plain(ts.get("loop", {}))
        self.state.step = ckpt.step
        if len(self.state.ep_return) != cfg.num_envs:
            raise CheckpointError(
                f"{ckpt.path / STATE_FILE}: saved for {len(self.state.ep_return)} envs, the run "
                f"has {cfg.num_envs}"
            )
        arrays = dict(ckpt.env_arrays or {})
        obs = arrays.pop("obs", None)
        problems = ["the checkpoint has no env state"]
        if obs is not None and ts.get("env") is not None:
            problems = restore_env(self.venv, arrays, ts["env"])
        if problems:
            warnings.warn(
                f"resume of {self.out}: the env state could not be restored "
                f"({'; '.join(problems[:3])}); the sub-environments start new episodes",
                RuntimeWarning,
                stacklevel=3,
            )
            self.env_restored = False
            self.state.ep_return = [0.0] * cfg.num_envs
            self.state.ep_length = [0] * cfg.num_envs
        else:
            self.obs = obs

    # --- the loop -------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Train to ``cfg.steps`` (or until a signal); the summary of :func:`train`."""
        cfg = self.cfg
        st = self.state
        start_step = st.step
        t0 = time.perf_counter()
        wall0 = st.wall_time_s
        interrupted: str | None = None
        stop = _StopRequest()
        env_phases_0 = dict(self._env_phases())
        failed = True
        try:
            with stop.installed():
                if not self.resumed and self.last_checkpoint is None:
                    # A step-0 checkpoint: a run killed before its first periodic checkpoint
                    # can still be resumed instead of leaving an unusable directory.
                    self._checkpoint(t0, wall0)
                out_of_time = bool(cfg.time_limit_s) and wall0 >= cfg.time_limit_s
                if st.step < cfg.steps and not out_of_time:
                    interrupted = self._loop(stop, t0, wall0)
            failed = False
        finally:
            self.progress.close()
            if failed:
                self.logger.abandon()  # a failed write: flushing again would fail again
            else:
                self.logger.close()
            self.venv.close()
            if self.eval_env is not None:
                self.eval_env.close()
        session_s = time.perf_counter() - t0
        phases_s = self._phase_seconds(session_s, env_phases_0)
        recent = st.recent_returns
        return {
            "run_dir": str(self.out),
            "algo": cfg.algo,
            "env_id": cfg.env_id,
            "steps": st.step,
            "target_steps": cfg.steps,
            "episodes": st.episodes,
            "wall_time_s": round(wall0 + session_s, 3),
            "steps_per_s": round((st.step - start_step) / max(session_s, 1e-9), 1),
            "mean_return_recent": float(np.mean(recent)) if recent else None,
            "final_eval": st.last_eval,
            "checkpoint": str(self.last_checkpoint) if self.last_checkpoint else None,
            "resumed_from": start_step if self.resumed else None,
            "env_restored": self.env_restored if self.resumed else None,
            "interrupted": interrupted,
            "phases_s": phases_s,
        }

    def _env_phases(self) -> dict[str, float]:
        """The env's own time split (``sim``, ``observation``) so far, where it keeps one."""
        base = getattr(self.venv, "unwrapped", self.venv)
        return dict(getattr(base, "phase_s", {}))

    def _phase_seconds(self, session_s: float, env_0: dict[str, float]) -> dict[str, float]:
        """This session's wall time by phase [s]: the env's ``sim`` and ``observation`` (where it
        splits its step), the rest of the env step (``env_other``), the agent's ``inference``
        (act), ``observe`` and ``update``, and everything else (``other``: logging,
        evaluation, checkpoints)."""
        inference, env, observe, update = self.phases
        env_now = self._env_phases()
        split = {k: env_now[k] - env_0.get(k, 0.0) for k in env_now}
        out = {**split, "env_other": env - sum(split.values()), "inference": inference,
               "observe": observe, "update": update}  # fmt: skip
        out["other"] = session_s - sum(out.values())
        return {k: round(v, 3) for k, v in out.items()}

    def _loop(self, stop: _StopRequest, t0: float, wall0: float) -> str | None:
        """Run vector steps until the budget is spent or a signal arrives; the signal's name."""
        cfg = self.cfg
        st = self.state
        act, observe, update, venv_step = (
            self.agent.act, self.agent.observe, self.agent.update, self.venv.step
        )  # fmt: skip
        n = cfg.num_envs
        ep_return = np.asarray(st.ep_return, dtype=np.float64)
        ep_length = np.asarray(st.ep_length, dtype=np.int64)
        recent = deque(st.recent_returns, maxlen=RECENT_EPISODES)
        obs = self.obs
        step = start_step = st.step
        next_log = _next_multiple(step, cfg.log_every)
        next_eval = _next_multiple(step, cfg.eval_every) if cfg.eval_every else math.inf
        next_ckpt = _next_multiple(step, cfg.checkpoint_every) if cfg.checkpoint_every else math.inf
        next_event = min(next_log, next_eval, next_ckpt, cfg.steps)
        last_ckpt_t = time.perf_counter()
        window_t, window_step, window_updates = last_ckpt_t, step, self._update_count()
        logger = self.logger
        loss_sums, loss_counts, last_values = st.loss_sums, st.loss_counts, st.last_values
        tick = 0
        clock = time.perf_counter
        phases = self.phases
        while True:
            c0 = clock()
            actions = act(obs, explore=True)
            c1 = clock()
            next_obs, rewards, terminated, truncated, info = venv_step(actions)
            c2 = clock()
            ended = info.get("_final_obs")
            if ended is None:
                observe(obs, actions, rewards, next_obs, terminated, truncated)
            else:
                true_next = next_obs.copy()
                true_next[ended] = info["final_obs"][ended]
                observe(obs, actions, rewards, true_next, terminated, truncated)
            c3 = clock()
            metrics = update()
            c4 = clock()
            phases[0] += c1 - c0
            phases[1] += c2 - c1
            phases[2] += c3 - c2
            phases[3] += c4 - c3
            if metrics:
                st.update_calls += 1
                for key, value in metrics.items():
                    if key.startswith("losses/"):
                        loss_sums[key] = loss_sums.get(key, 0.0) + float(value)
                        loss_counts[key] = loss_counts.get(key, 0) + 1
                    else:
                        last_values[key] = float(value)
            ep_return += rewards
            ep_length += 1
            step += n
            obs = next_obs
            if ended is not None:
                returns = ep_return[ended]
                logger.log(
                    step,
                    {
                        "charts/episode_return": float(returns.mean()),
                        "charts/episode_length": float(ep_length[ended].mean()),
                        "charts/laps": float(np.mean(info["final_info"]["laps"][ended])),
                    },
                    wall0 + time.perf_counter() - t0,
                )
                recent.extend(returns.tolist())
                st.episodes += int(returns.size)
                ep_return[ended] = 0.0
                ep_length[ended] = 0
            tick += 1
            if step < next_event and tick % _CHECK_EVERY and stop.signum is None:
                continue
            now = time.perf_counter()
            out_of_time = bool(cfg.time_limit_s) and wall0 + now - t0 >= cfg.time_limit_s
            done = step >= cfg.steps or out_of_time
            if step >= next_log or done:
                updates = self._update_count()
                dt = max(now - window_t, 1e-9)
                row = {
                    "charts/steps_per_s": (step - window_step) / dt,
                    "charts/episodes": float(st.episodes),
                    **{k: loss_sums[k] / loss_counts[k] for k in loss_sums},
                    **last_values,
                }
                row["charts/updates_per_s"] = (updates - window_updates) / dt
                self._check_run_dir()
                logger.log(step, row, wall0 + now - t0)
                loss_sums.clear()
                loss_counts.clear()
                window_t, window_step, window_updates = now, step, updates
                next_log = _next_multiple(step, cfg.log_every)
            by_time = bool(cfg.checkpoint_every_s) and now - last_ckpt_t >= cfg.checkpoint_every_s
            final_eval = done and cfg.eval_every and st.last_eval_step != step
            save = step >= next_ckpt or by_time or done or stop.signum is not None
            if step >= next_eval or final_eval or save:
                st.step = step
                st.ep_return, st.ep_length = ep_return.tolist(), ep_length.tolist()
                st.recent_returns = list(recent)
                self.obs = obs
            if step >= next_eval or final_eval:
                window_t += self._evaluate(t0, wall0)
                next_eval = _next_multiple(step, cfg.eval_every)
            if save:
                window_t += self._checkpoint(t0, wall0)
                last_ckpt_t = time.perf_counter()
                if cfg.checkpoint_every:
                    next_ckpt = _next_multiple(step, cfg.checkpoint_every)
            next_event = min(next_log, next_eval, next_ckpt, cfg.steps)
            mean = float(np.mean(recent)) if recent else None
            self.progress.update(step, (step - start_step) / max(now - t0, 1e-9), mean)
            if stop.signum is not None:
                return signal.Signals(stop.signum).name
            if done:
                return None

    def _update_count(self) -> float:
        """The agent's reported gradient-update count (``charts/updates``), else the number of
        update() calls that returned metrics."""
        reported = self.state.last_values.get("charts/updates")
        return reported if reported is not None else float(self.state.update_calls)

    # --- evaluation and checkpoints -------------------------------------------------------

    def _evaluate(self, t0: float, wall0: float) -> float:
        """Evaluate a copy of the agent (so evaluation leaves the training agent's generators
        alone) on ``eval_track``; seconds spent. A population (``population`` K > 1) has each
        member evaluated, the best made its policy and the lower-scored ones copy it
        (``exploit``); the logged and kept evaluation is the best member's."""
        start = time.perf_counter()
        cfg = self.cfg
        assert self.eval_agent is not None
        self.eval_agent.load_state_dict(self.agent.state_dict())
        if self.eval_env is None and not is_many_car(cfg.env_id, cfg.env_options):
            self.eval_env = make_eval_env(
                cfg.env_id,
                env_kwargs=cfg.env_options,
                track=cfg.eval_track,
                max_laps=cfg.eval_max_laps,
                agent=self.eval_agent,
            )
        size = int(getattr(self.agent, "population", 1))
        members = []
        for k in range(size):
            if size > 1:
                self.eval_agent.select_member(k)  # type: ignore[attr-defined]
            result = evaluate(
                self.eval_agent,
                cfg.env_id,
                cfg.eval_track,
                cfg.eval_episodes,
                seed=cfg.seed,
                max_laps=cfg.eval_max_laps,
                env=self.eval_env,
                env_kwargs=cfg.env_options,
            )
            members.append({key: float(result[key]) for key in METRIC_KEYS})
        logged: dict[str, float] = {}
        best = 0
        if size > 1:
            best = self.agent.exploit([self._score(m) for m in members])  # type: ignore[attr-defined]
            logged["best_member"] = float(best)
            for k, m in enumerate(members):
                logged.update({f"member{k}/{key}": m[key] for key in MEMBER_KEYS})
        scalars = members[best]
        self.state.last_eval = scalars
        self.state.last_eval_step = self.state.step
        score = self._score(scalars)
        if cfg.keep_best and (self.state.best_score is None or score > self.state.best_score):
            self.state.best_score = score
            save_best(self.out, self.state.step, self.agent, {"eval": scalars})
        now = time.perf_counter()
        logged.update(scalars)
        self.logger.log(self.state.step, {f"eval/{k}": v for k, v in logged.items()},
                        wall0 + now - t0)  # fmt: skip
        return now - start

    def _score(self, scalars: dict[str, float]) -> list[float]:
        """The rank of an evaluation (higher is better): laps, then ``best_by``."""
        if self.cfg.best_by == "return":
            return [scalars["laps_mean"], scalars["mean_return"]]
        speed = scalars["mean_speed_kmh"]
        limit = self.cfg.env_options.get("speed_limit_kmh")
        if limit:
            speed = min(speed, 2.0 * float(limit) - speed)
        return [scalars["laps_mean"], -scalars["off_track_rate"], speed]

    def _check_run_dir(self) -> None:
        """RunDirWriteError when the run directory was deleted or replaced meanwhile."""
        gone = run_dir_gone(self.out, self.identity)
        if gone is not None:
            raise gone

    def _checkpoint(self, t0: float, wall0: float) -> float:
        """Flush the metrics and save a checkpoint of everything; seconds spent."""
        start = time.perf_counter()
        self._check_run_dir()
        self.logger.flush(fsync=True)
        st = self.state
        st.wall_time_s = wall0 + start - t0
        snap = snapshot_env(self.venv)
        env_arrays, env_plain = (None, None) if snap is None else snap
        if env_arrays is not None:
            env_arrays["obs"] = np.asarray(self.obs)
        train_state = {
            "env_id": self.cfg.env_id,
            "num_envs": self.cfg.num_envs,
            "episodes": st.episodes,
            "wall_time_s": st.wall_time_s,
            "loop": st.to_plain(),
            "env": env_plain,
        }
        self.last_checkpoint = save_checkpoint(
            self.out,
            st.step,
            self.agent,
            train_state,
            env_arrays=env_arrays,
            keep=self.cfg.keep_checkpoints,
        )
        return time.perf_counter() - start


def _next_multiple(step: int, every: int) -> int:
    """The first multiple of ``every`` after ``step``."""
    return (step // every + 1) * every
