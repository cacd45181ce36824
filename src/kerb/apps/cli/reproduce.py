"""``kerb reproduce paper``: the command line of :mod:`kerb.apps.experiments.runner`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from kerb.apps.experiments.paper_cells import CELL_KEYS


def _cells(text: str) -> tuple[str, ...]:
    keys = tuple(k.strip() for k in text.split(",") if k.strip())
    unknown = [k for k in keys if k not in CELL_KEYS]
    if unknown or not keys:
        raise argparse.ArgumentTypeError(
            f"unknown cell(s) {unknown or [text]}; choose from {','.join(CELL_KEYS)}"
        )
    return keys


def cmd_reproduce(args: argparse.Namespace) -> int:
    from kerb.apps.experiments.runner import reproduce

    try:
        reproduce(
            args.out,
            seeds=args.seeds,
            quick=args.quick,
            cells=args.cells,
            workers=args.workers,
            ray_address=args.ray,
            report_only=args.report_only,
        )
    except KeyboardInterrupt:
        print(
            f"kerb: interrupted; the finished units and the checkpoints are kept: run the same "
            f"command again to resume {args.out}",
            file=sys.stderr,
        )
        return 130
    return 0


def add_reproduce_parser(sub: argparse._SubParsersAction) -> None:
    rep = sub.add_parser("reproduce", help="run the paper's experiments and write a report")
    what = rep.add_subparsers(dest="experiment", required=True)
    paper = what.add_parser(
        "paper",
        help="El Sallab et al.'s results section, cell by cell",
        description="Train, evaluate and report every cell (resumable: run the same command "
        "again after a kill). Cells: " + ", ".join(CELL_KEYS) + ".",
    )
    paper.add_argument("--out", type=Path, required=True, help="experiment directory")
    paper.add_argument("--seeds", type=int, default=None, help="seeds per job (5; 2 with --quick)")
    paper.add_argument("--quick", action="store_true", help="tiny budgets: a smoke test")
    paper.add_argument("--cells", type=_cells, default=None, help="comma-separated cell keys")
    paper.add_argument("--workers", type=int, default=None, help="parallel units (CPU cores)")
    paper.add_argument("--ray", default=None, metavar="ADDRESS", help="run units on a Ray cluster")
    paper.add_argument(
        "--report-only", action="store_true", help="run nothing: report the finished units"
    )
    paper.set_defaults(func=cmd_reproduce)
