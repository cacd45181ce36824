"""Wall time of ``kerb reproduce paper --quick`` (the smoke test of every cell that CI runs).

Runs ``kerb reproduce paper --quick --out TMP --workers W`` in a fresh temporary directory and
records its wall time, its exit status, the number of units it finished (``units/*/seed*/
result.json``) and each unit's own wall time where its ``result.json`` holds one.

Run: ``.venv/bin/python benchmarks/reproduce_quick.py [--workers 1] [--wait-quiet 600]``;
writes ``benchmarks/results/reproduce_quick_workers<W>.json`` (with ``provenance``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from kerb.apps.provenance import finish, provenance, wait_for_quiet
from kerb.fileio import atomic_write_text


def _kerb_exe() -> str:
    exe = Path(sys.executable).parent / "kerb"
    return str(exe) if exe.is_file() else "kerb"


def _unit_wall(result: dict[str, Any]) -> float | None:
    for key in ("wall_time_s", "train_wall_time_s"):
        if isinstance(result.get(key), int | float):
            return float(result[key])
    train = result.get("train")
    if isinstance(train, dict) and isinstance(train.get("wall_time_s"), int | float):
        return float(train["wall_time_s"])
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--wait-quiet", type=float, default=0.0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    quiet = wait_for_quiet(timeout_s=args.wait_quiet) if args.wait_quiet > 0 else None
    prov = provenance()
    with tempfile.TemporaryDirectory(prefix="kerb-reproduce-quick-") as tmp:
        out = Path(tmp) / "paper"
        cmd = [_kerb_exe(), "reproduce", "paper", "--quick", "--out", str(out),
               "--workers", str(args.workers)]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - t0
        units = []
        for path in sorted(out.glob("units/*/seed*/result.json")):
            res = json.loads(path.read_text())
            units.append(
                {"unit": f"{path.parent.parent.name}/{path.parent.name}", "wall_time_s":
                 _unit_wall(res)}
            )  # fmt: skip
        report = out / "report.md"
        report_written = report.is_file()
    result: dict[str, Any] = {
        "command": "kerb reproduce paper --quick --out TMP --workers " + str(args.workers),
        "returncode": proc.returncode,
        "wall_time_s": round(wall, 1),
        "units_finished": len(units),
        "report_written": report_written,
        "units": units,
        "stderr_tail": proc.stderr[-1500:],
    }
    if quiet is not None:
        result["waited_for_quiet"] = quiet
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"reproduce_quick_workers{args.workers}.json"
    atomic_write_text(args.out / name, json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k not in ("units", "provenance")}))


if __name__ == "__main__":
    main()
