"""The P-controller expert on one TORCS track in kerb's simulator and in real TORCS.

The same controller and set-up as the sim-fidelity part of ``benchmarks/torcs_fidelity.py``
(whose :func:`expert_in_kerb` and :func:`expert_in_torcs` this script calls): kerb's
``PController`` at a 90 km/h limit from the start line, ``--laps`` laps, in kerb's simulator and
through ``kerb/TorcsSCR-v0`` on real TORCS with kerb's bridge. It records, for each, the laps
completed, whether and where the car left the road (|trackPos| > 1), and the lap table.

Run: ``.venv/bin/python benchmarks/expert_gap.py --track alpine-1``; writes
``benchmarks/results/expert_gap_<track>.json`` (with ``provenance``). Needs TORCS, its data and
kerb's bridge (``kerb torcs status``); without TORCS it records the kerb side only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from torcs_fidelity import expert_in_kerb, expert_in_torcs

from kerb.apps.provenance import finish, provenance
from kerb.fileio import atomic_write_text
from kerb.sim.scr_fields import COL


def _where_off(rows: np.ndarray) -> dict[str, Any] | None:
    """distFromStart [m] and sim time of the first row with |trackPos| > 1 (None if never)."""
    pos = np.abs(rows[:, COL["trackPos"]])
    off = np.flatnonzero(pos > 1.0)
    if off.size == 0:
        return None
    i = int(off[0])
    return {
        "step": i,
        "dist_from_start_m": round(float(rows[i, COL["distFromStart"]]), 1),
        "dist_raced_m": round(float(rows[i, COL["distRaced"]]), 1),
        "speed_kmh": round(float(rows[i, COL["speedX"]]), 1),
    }


def _clean(res: dict[str, Any]) -> dict[str, Any]:
    rows = res.pop("_rows")
    res["first_off_road"] = _where_off(rows)
    res["max_abs_track_pos"] = round(float(np.abs(rows[:, COL["trackPos"]]).max()), 4)
    return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--track", default="alpine-1")
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--port", type=int, default=3701)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    prov = provenance()
    result: dict[str, Any] = {
        "track": args.track,
        "laps_asked": args.laps,
        "controller": "kerb PController, 90 km/h limit, from the start line",
        "kerb": _clean(expert_in_kerb(args.track, args.laps)),
    }
    try:
        result["torcs"] = _clean(expert_in_torcs(args.track, args.laps, args.port))
    except Exception as err:  # noqa: BLE001
        result["torcs"] = {"error": f"{type(err).__name__}: {err}"}
    result["provenance"] = finish(prov)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / f"expert_gap_{args.track}.json", json.dumps(result, indent=2))
    for side in ("kerb", "torcs"):
        r = result[side]
        print(side, json.dumps({k: r.get(k) for k in ("end", "first_off_road", "error")}))


if __name__ == "__main__":
    main()
