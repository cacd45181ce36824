"""The experiments of ``kerb reproduce paper``: each claim of El Sallab et al.'s results section
as a cell of training jobs, the metrics that test it, and two budgets (``full`` and ``quick``).

The full budgets are those of the measured benchmarks (``benchmarks/``, README "Learning to
drive"); the quick budgets only check that every cell runs end to end (a CI smoke test): their
policies are not expected to drive.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from kerb.apps import defaults
from kerb.apps.experiments.jobs import DEMONSTRATOR, EvalSpec, JobSpec, sorted_items
from kerb.apps.protocol import TRAINING_ENV, VALIDATION_TRACK
from kerb.errors import ConfigError

LANE = "kerb/LaneKeeping-v0"
FLICKER = "kerb/LaneKeepingFlicker-v0"
PIXELS = "kerb/LaneKeepingPixels-v0"
TRAFFIC = "kerb/Traffic-v0"
MULTICAR = "kerb/MultiCar-v0"
OPPONENT_SPEED_KMH = (54.0, 72.0)
"""The opponents' target speeds of the traffic cell: 60-80% of the limit (issue 15's)."""
SPEED_LIMIT_KMH = 90.0
TIERS = ("full", "quick")


@dataclass(frozen=True)
class Metric:
    """A per-(seed, track) number of a unit's evaluation."""

    key: str
    """Key of a track's evaluation in ``result.json`` (or ``over_limit``: how far the maximum
    speed exceeds the limit, max(0, max speed / limit - 1))."""
    label: str
    higher_is_better: bool


@dataclass(frozen=True)
class Cell:
    """One claim of the paper and the jobs that test it."""

    key: str
    title: str
    claim: str
    """What the paper says (quoted or paraphrased), which the cell measures."""
    arms: tuple[str, ...]
    """Job names compared; the first two are compared head to head."""
    metrics: tuple[Metric, ...]
    curve: str = "charts/episode_return"
    """metrics.jsonl key drawn as learning curves."""
    profile: bool = False
    """Report compute per decision (MACs, parameters, latency)."""
    first_reach: str | None = None
    """metrics.jsonl key whose first step at the top score measures convergence speed."""


LAPS = Metric("laps_mean", "laps of 3", True)
SPEED = Metric("mean_speed_kmh", "mean speed [km/h]", True)
OFF = Metric("off_track_rate", "off-track episodes", False)
JERK = Metric("steer_jerk", "steering jerk [|d steer| per step]", False)
LAT = Metric("lateral_accel_mean", "mean |lateral accel| [m/s^2]", False)
OVER = Metric("over_limit", "max speed over the limit (fraction of it)", False)
COLL = Metric("collision_events_per_km", "collisions per km (separate contacts)", False)
CONTACT = Metric("collisions_per_km", "steps in contact per km (50 Hz)", False)

CELLS: tuple[Cell, ...] = (
    Cell(
        "lane_keeping",
        "1. Lane keeping: DQN over tiled actions and DDAC",
        "Both DQN (discretised actions) and DDAC (continuous actions) learn lane keeping in TORCS.",
        ("dqn", "ddac"),
        (LAPS, OFF, SPEED),
    ),
    Cell(
        "replay",
        "2. DQN with replay memory against online updates",
        "Removing the replay memory made DQN converge faster (the paper's own observation).",
        ("dqn_online", "dqn"),
        (LAPS, OFF, SPEED),
        curve="eval/laps_mean",
        first_reach="eval/laps_mean",
    ),
    Cell(
        "smoothness",
        "3. Steering smoothness: tiled DQN against DDAC",
        "Discretised actions make DQN steer abruptly; DDAC's continuous actions are smoother.",
        ("dqn", "ddac"),
        (JERK, LAT),
    ),
    Cell(
        "apprenticeship",
        "4. Apprenticeship: the epsilon schedule (DAgger) against behaviour cloning",
        "Supervision reduced gradually from the demonstrator to the model (epsilon 1 -> 0) gives "
        "a policy that keeps the lane within the speed limit.",
        ("dagger", "bc"),
        (LAPS, OFF, OVER),
        curve="losses/bc_val",
    ),
    Cell(
        "partial_observability",
        "5. Recurrence under partial observability: DRQN against DQN on the flicker env",
        "An LSTM aggregates information over time where one observation does not tell the "
        "state (DRQN on Flickering Pong).",
        ("drqn_flicker", "dqn_flicker"),
        (LAPS, OFF),
    ),
    Cell(
        "attention",
        "6. Attention compute: full-image CNN, soft attention and glimpses on pixels, each "
        "distilled from the P-controller by DAgger",
        "Glimpse attention processes only parts of the image, cutting computation for embedded "
        "hardware, while driving as well.",
        ("glimpse", "cnn", "soft_attention"),
        (LAPS, SPEED),
        profile=True,
    ),
    Cell(
        "traffic",
        "7. Interaction with other vehicles: a learnt driver among 5 slower cars, and self-play",
        "The framework extends to driving among other cars (the paper's future work).",
        ("dagger_traffic", "ddac_traffic", "traffic_demonstrator", "selfplay"),
        (COLL, LAPS, OFF, SPEED, CONTACT),
    ),
)
CELL_KEYS = tuple(c.key for c in CELLS)


def _env(**changes: Any) -> dict[str, Any]:
    env = {**TRAINING_ENV, **changes}
    return {k: v for k, v in env.items() if v is not None}


@dataclass(frozen=True)
class _Budget:
    dqn: int
    ddac: int
    rounds: int
    round_steps: int
    drqn: int
    eval_every: int
    flicker_episodes: int
    traffic_episodes: int
    eval_max_laps: int
    eval_max_steps: int | None
    quick_agent: tuple[tuple[str, str], ...]
    quick_recurrent: tuple[tuple[str, str], ...]


def _full() -> _Budget:
    """The full budgets: those of the tuned defaults (:mod:`kerb.apps.defaults`, the one
    table of budgets) of each cell's (algorithm, env)."""
    dagger = defaults.tuned("dagger", LANE)
    assert dagger is not None, "the tuned defaults hold DAgger on lane keeping"
    return _Budget(
        dqn=defaults.steps("dqn", LANE),
        ddac=defaults.steps("ddac", LANE),
        rounds=int(dagger.agent["rounds"]),
        round_steps=int(dagger.agent["round_steps"]),
        drqn=defaults.steps("drqn", FLICKER),
        eval_every=50_000,
        flicker_episodes=5,
        traffic_episodes=5,
        eval_max_laps=3,
        eval_max_steps=None,
        quick_agent=(),
        quick_recurrent=(),
    )


_QUICK = _Budget(
    dqn=2_400,
    ddac=2_400,
    rounds=2,
    round_steps=1_200,
    drqn=1_600,
    eval_every=0,
    flicker_episodes=2,
    traffic_episodes=2,
    eval_max_laps=1,
    eval_max_steps=600,
    quick_agent=(("learning_starts", "400"), ("batch_size", "32")),
    quick_recurrent=(("learning_starts", "400"), ("batch_size", "4"), ("seq_len", "8")),
)


def paper_jobs(tier: str, tracks: tuple[str, ...]) -> dict[str, JobSpec]:
    """Every job of the paper's cells at budget ``tier`` (``full`` or ``quick``), evaluated on
    the held-out ``tracks``."""
    if tier not in TIERS:
        raise ValueError(f"tier must be one of {TIERS}, got {tier!r}")
    b = _full() if tier == "full" else _QUICK
    tiles = _env(pedal=None)  # tiled actions keep throttle and brake apart
    train = {
        "num_envs": 8,
        "eval_every": b.eval_every,
        "eval_track": VALIDATION_TRACK,
        "eval_max_laps": b.eval_max_laps,
        "keep_best": b.eval_every > 0,
    }

    def ev(env_id: str, episodes: int, keep_best: bool) -> EvalSpec:
        return EvalSpec(
            env_id=env_id,
            tracks=tracks,
            episodes=episodes,
            max_laps=b.eval_max_laps,
            max_steps=b.eval_max_steps,
            checkpoint="best" if keep_best else "latest",
        )

    def job(
        name: str,
        algo: str,
        env_id: str,
        steps: int,
        env: dict[str, Any],
        agent: tuple[tuple[str, str], ...] = (),
        episodes: int = 1,
        label: str = "",
        profile: bool = False,
        train_fields: dict[str, Any] | None = None,
    ) -> JobSpec:
        fields = {**train, **(train_fields or {})}
        return JobSpec(
            name=name,
            algo=algo,
            env_id=env_id,
            steps=steps,
            env_kwargs=sorted_items(env),
            agent_overrides=tuple(sorted(agent)),
            train=sorted_items(fields),
            evaluation=ev(env_id, episodes, bool(fields["keep_best"])),
            profile=profile,
            label=label or name,
        )

    quick = b.quick_agent
    rec = b.quick_recurrent
    apprentice = _env(new_track_every=500, reward_weights=None)
    rounds = (("rounds", str(b.rounds)), ("round_steps", str(b.round_steps)))
    labels = b.rounds * b.round_steps
    jobs = [
        job("dqn", "dqn", LANE, b.dqn, tiles, quick, label="DQN (tiles, replay)"),
        job("ddac", "ddac", LANE, b.ddac, _env(), quick, label="DDAC"),
        job(
            "dqn_online",
            "dqn",
            LANE,
            b.dqn,
            tiles,
            (*quick, ("replay", "false")),
            label="DQN (tiles, no replay)",
        ),
        job(
            "dagger",
            "dagger",
            LANE,
            labels,
            apprentice,
            rounds,
            label="DAgger (epsilon 1 -> 0)",
            train_fields={"eval_every": 0, "keep_best": False},
        ),
        job(
            "bc",
            "bc",
            LANE,
            labels,
            apprentice,
            rounds,
            label="behaviour cloning",
            train_fields={"eval_every": 0, "keep_best": False},
        ),
        job(
            "drqn_flicker",
            "drqn",
            FLICKER,
            b.drqn,
            tiles,
            rec,
            b.flicker_episodes,
            label="DRQN (LSTM, 1 frame)",
        ),
        job(
            "dqn_flicker",
            "dqn",
            FLICKER,
            b.drqn,
            tiles,
            quick,
            b.flicker_episodes,
            label="DQN (1 frame)",
        ),
        *attention_jobs(tier, ev(PIXELS, 1, False)),
        *traffic_jobs(tier, lambda env_id, keep: ev(env_id, b.traffic_episodes, keep)),
    ]
    return {j.name: j for j in jobs}


def _agent_items(agent: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    """A tuned default's agent settings as ``key=value`` override strings."""

    def text(v: Any) -> str:
        return json.dumps(v, separators=(",", ":")) if isinstance(v, list | dict) else str(v)

    return tuple(sorted((k, text(v)) for k, v in agent.items()))


def _tuned_job(
    name: str,
    algo: str,
    env_id: str,
    tier: str,
    evaluation: EvalSpec,
    label: str,
    agent_changes: dict[str, Any] | None = None,
    profile: bool = False,
) -> JobSpec:
    """The tuned default of (``algo``, ``env_id``) as a job: what ``kerb train --algo ALGO
    --env ENV_ID`` trains (with ``agent_changes`` on top, a nested mapping key by key); at the
    quick tier with a tiny budget (a smoke test)."""
    tuned = defaults.tuned(algo, env_id)
    if tuned is None:
        raise ConfigError(f"no tuned default of {algo} on {env_id}")
    steps = tuned.steps
    train = dict(tuned.train)
    agent = dict(tuned.agent)
    for key, value in (agent_changes or {}).items():
        nested = isinstance(value, dict) and isinstance(agent.get(key), dict)
        agent[key] = {**agent[key], **value} if nested else value
    if tier == "quick":
        train.update(eval_every=0, keep_best=False)
        if algo in ("dagger", "bc"):
            agent.update(rounds=2, round_steps=1200)
            steps = 2400
        else:
            train["num_envs"] = min(int(train.get("num_envs", 8)), 64)
            steps = 2400 if algo != "ppo" else 64 * 16 * 2
            if algo in ("dqn", "ddac"):
                agent.update(learning_starts=400, batch_size=32)
    return JobSpec(
        name=name,
        algo=algo,
        env_id=env_id,
        steps=steps,
        env_kwargs=sorted_items(tuned.env),
        agent_overrides=_agent_items(agent),
        train=sorted_items(train),
        evaluation=dataclasses.replace(
            evaluation, checkpoint="best" if train.get("keep_best") else "latest"
        ),
        profile=profile,
        label=label,
    )


ATTENTION_NETS = {
    "cnn": "full-image CNN",
    "soft_attention": "soft attention (DARQN's)",
    "glimpse": "glimpses (RAM's)",
}
"""The attention cell's students, by ``net=``."""


def attention_jobs(tier: str, evaluation: EvalSpec) -> list[JobSpec]:
    """The attention cell's arms: pixel students of the pixel env's tuned default (DAgger: the
    P-controller reading the SCR sensors labels the student's own states, the student reads
    only the image), one per network, each profiled (MACs per decision)."""
    return [
        _tuned_job(
            net,
            "dagger",
            PIXELS,
            tier,
            evaluation,
            f"{label} (DAgger from pixels)",
            agent_changes={"net": net},
            profile=True,
        )
        for net, label in ATTENTION_NETS.items()
    ]


def traffic_jobs(tier: str, evaluation: Any) -> list[JobSpec]:
    """The traffic cell's arms, each the tuned default of its (algorithm, env) among
    opponents at 60-80% of the limit: DAgger and DDAC single drivers on kerb/Traffic-v0, the
    traffic demonstrator (no training), and self-play on kerb/MultiCar-v0 (its recommended
    algorithm). ``evaluation(env_id, keep_best)`` is the cell's :class:`EvalSpec`."""
    selfplay_algo = defaults.recommended(MULTICAR)
    single = evaluation(TRAFFIC, False)
    dagger = _tuned_job("dagger_traffic", "dagger", TRAFFIC, tier, single, "DAgger among 5 cars")
    env = {k: v for k, v in dagger.env_kwargs if k not in ("track", "new_track_every")}
    return [
        dagger,
        _tuned_job("ddac_traffic", "ddac", TRAFFIC, tier, single, "DDAC among 5 cars"),
        JobSpec(
            name="traffic_demonstrator",
            algo=DEMONSTRATOR,
            env_id=TRAFFIC,
            steps=0,
            env_kwargs=sorted_items(env),
            agent_overrides=(("expert", "traffic"),),
            evaluation=single,
            label="traffic demonstrator",
        ),
        _tuned_job(
            "selfplay",
            selfplay_algo,
            MULTICAR,
            tier,
            evaluation(MULTICAR, False),
            f"self-play, 8 cars ({selfplay_algo})",
        ),  # fmt: skip
    ]


def cells_named(keys: tuple[str, ...] | None) -> tuple[Cell, ...]:
    """The cells named by ``keys`` (all for None), in the paper's order; ValueError naming an
    unknown key."""
    if not keys:
        return CELLS
    unknown = [k for k in keys if k not in CELL_KEYS]
    if unknown:
        raise ConfigError(f"unknown cell(s) {unknown}; the cells are {list(CELL_KEYS)}")
    return tuple(c for c in CELLS if c.key in keys)
