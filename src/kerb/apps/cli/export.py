"""``kerb export DIR --onnx policy.onnx [--checkpoint C] [--int8] [--int8-float-first]
[--json]`` (see :mod:`kerb.apps.export`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from kerb.apps.cli.output import print_json


def _size(n: int) -> str:
    return f"{n / 1024:.1f} KiB" if n < 1024**2 else f"{n / 1024**2:.2f} MiB"


def cmd_export(args: argparse.Namespace) -> int:
    from kerb.apps.export import export_run

    result: dict[str, Any] = export_run(
        args.run_dir,
        args.onnx,
        args.checkpoint,
        int8=args.int8,
        int8_float_first=args.int8_float_first,
        seed=args.seed,
    )
    if args.json:
        print_json(result)
        return 0
    kind = "recurrent" if result["recurrent"] else "feed-forward"
    parity = result["parity"]
    print(
        f"{result['algo']} net={result['net']} ({kind}) of {result['env_id']}, checkpoint step "
        f"{result['checkpoint_step']:,} -> {result['onnx']} ({_size(result['size_bytes'])}, "
        f"{result['exporter']} exporter, opset {result['opset']})"
    )
    print(f"  inputs {', '.join(result['inputs'])} -> outputs {', '.join(result['outputs'])}")
    if result["recurrent"]:
        print(
            f"  state size {result['state_size']}: feed zeros at an episode start, then each "
            "step's next_state"
        )
    print(
        f"  parity with PyTorch: max abs difference {parity['max_abs_diff']:.2e} "
        f"(<= {parity['atol']:g}) over {parity['steps']} steps x {parity['batch']} envs"
    )
    q = result.get("int8")
    if q:
        line = (
            f"  int8: {q['onnx']} ({_size(q['size_bytes'])}, x{q['size_ratio']:.2f}), action "
            f"difference max {q['max_abs_action_diff']:.3g} mean {q['mean_abs_action_diff']:.3g}"
        )
        if q["float_nodes"]:
            line += f", kept in float: {', '.join(q['float_nodes'])}"
        if "argmax_changed_share" in q:
            line += f", greedy tile changed in {q['argmax_changed_share']:.1%} of decisions"
        print(line)
    return 0


def add_export_parser(sub: Any) -> None:
    """Add ``kerb export`` to the subcommands ``sub`` of the ``kerb`` parser."""
    exp = sub.add_parser(
        "export", help="export a run's policy to ONNX, checked against PyTorch with onnxruntime"
    )
    exp.add_argument("run_dir", type=Path)
    exp.add_argument(
        "--onnx", type=Path, default=None, help="output file (default: DIR/policy.onnx)"
    )
    exp.add_argument(
        "--checkpoint",
        default="auto",
        help="auto (best if the run kept one, else latest), latest, best, a step or step_XXXXXXXXX",
    )
    exp.add_argument(
        "--int8", action="store_true", help="also write NAME.int8.onnx (dynamic int8 weights)"
    )
    exp.add_argument(
        "--int8-float-first",
        action="store_true",
        help="--int8 with the first matrix product (the one reading the observation) in float",
    )
    exp.add_argument("--seed", type=int, default=0, help="seed of the parity-check rollout")
    exp.add_argument("--json", action="store_true")
    exp.set_defaults(func=cmd_export)
