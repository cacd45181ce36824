"""``kerb tune``: the command line of :mod:`kerb.apps.tune.study`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def cmd_tune(args: argparse.Namespace) -> int:
    from kerb.apps.tune.study import tune
    from kerb.typed_config import split_pairs

    try:
        tune(
            args.algo,
            args.env,
            args.out,
            trials=args.trials,
            budget=args.budget,
            seeds=args.seeds,
            fixed=split_pairs(args.overrides),
            workers=args.workers,
            ray_address=args.ray,
            cpus_per_trial=args.cpus_per_trial,
            sampler_seed=args.seed,
            write_default=args.write_default,
            command=["kerb", *sys.argv[1:]],
        )
    except KeyboardInterrupt:
        print(
            f"kerb: interrupted; the study and the trials' checkpoints are kept: run the same "
            f"command again to resume {args.out}",
            file=sys.stderr,
        )
        return 130
    return 0


def add_tune_parser(sub: argparse._SubParsersAction) -> None:
    tune = sub.add_parser(
        "tune",
        help="search an agent's and its env's keys (Optuna) on the validation track",
        description="Each trial is a kerb train run from the tuned default of (algo, env), "
        "scored on its validation evaluations only and stopped early when it falls below the "
        "median of the earlier trials. Resumable: run the same command again after a kill. "
        "The search space per algorithm is kerb/apps/tune/search_spaces.yaml.",
    )
    tune.add_argument("--algo", required=True, help="algorithm (one with a search space)")
    tune.add_argument("--env", required=True, help="kerb env id")
    tune.add_argument("--out", type=Path, required=True, help="search directory")
    tune.add_argument("--trials", type=_positive, required=True, help="trials to run")
    tune.add_argument(
        "--budget", type=_positive, default=None, help="env steps per trial (the tuned budget)"
    )
    tune.add_argument("--seeds", type=_positive, default=1, help="seeds per trial (1)")
    tune.add_argument("--workers", type=_positive, default=1, help="rungs at once, here (1)")
    tune.add_argument("--ray", default=None, metavar="ADDRESS", help="run rungs on a Ray cluster")
    tune.add_argument(
        "--cpus-per-trial", type=float, default=1.0, help="CPUs a rung takes on Ray (1)"
    )
    tune.add_argument("--seed", type=int, default=0, help="seed of the sampler")
    tune.add_argument(
        "--write-default",
        action="store_true",
        help="write the best configuration as the tuned default of (algo, env)",
    )
    tune.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="fixed overrides of every trial"
    )
    tune.set_defaults(func=cmd_tune)
