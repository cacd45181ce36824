"""The traffic demonstrator among opponents: the expert row of the traffic cell.

For each held-out track and seed: ``kerb drive --expert traffic --env kerb/Traffic-v0 --track T
--laps 3 --seed S --json`` (5 scripted opponents whose target speeds are drawn in 60-80% of the
90 km/h limit, spawned ahead of and behind the start line by the seed), and the same with the
paper's P-controller (``--expert pcontroller``), which keeps its line and its speed whatever is
ahead. Reported per drive and totalled per expert: laps, off-track, contacts
(``collision_events``) per km, mean speed, overtakes and positions gained, and the share of
steps with a time headway under 1 s; and each expert's mean speed on the empty road
(``kerb/LaneKeeping-v0``, the same tracks), to which its speed in traffic is compared. The
target of the issue: every drive 3 laps, never off the road, no contact. Writes
``benchmarks/results/traffic_expert_seeds<a>-<b>.json``.

Run: ``.venv/bin/python benchmarks/traffic_expert.py [--seeds 5]``.
"""

from __future__ import annotations

import argparse
from typing import Any

from ppo_time_to_drive import write_result

from kerb.apps.protocol import held_out_tracks
from kerb.apps.provenance import finish, provenance
from kerb.train.rollout import expert_drive

ENV_ID = "kerb/Traffic-v0"
SPEED_LIMIT_KMH = 90.0


def totals(drives: list[dict[str, Any]]) -> dict[str, Any]:
    """Drives that lap 3 times without leaving the road; contacts per km over all drives (a
    drive that stands still counts as failed, its distance as driven)."""
    km = sum(max(d["distance_m"], 0.0) for d in drives) / 1000.0
    contacts = sum(d["collision_events"] for d in drives)
    return {
        "drives": len(drives),
        "drives_3_laps_on_road": sum(d["laps"] >= 3 and not d["off_track"] for d in drives),
        "drives_without_contact": sum(d["collision_events"] == 0 for d in drives),
        "distance_km": round(km, 3),
        "contacts": contacts,
        "contacts_per_km": round(contacts / km, 4) if km > 0 else None,
        "mean_speed_kmh": round(sum(d["mean_speed_kmh"] for d in drives) / len(drives), 2),
        "overtakes_per_lap": round(
            sum(d["overtakes"] for d in drives) / max(sum(d["laps"] for d in drives), 1), 3
        ),
        "headway_below_1s_share": round(
            sum(d["headway_below_1s_share"] for d in drives) / len(drives), 4
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    prov = provenance()
    experts: dict[str, Any] = {}
    for expert in ("traffic", "pcontroller"):
        drives = []
        for track in held_out_tracks():
            for seed in range(args.seeds):
                summary, _ = expert_drive(
                    track, 3, SPEED_LIMIT_KMH, None, seed, expert=expert, env_id=ENV_ID
                )
                keep = (
                    "track", "laps", "lap_times_s", "off_track", "mean_speed_kmh",
                    "max_speed_kmh", "distance_m", "collision_events",
                    "collision_events_per_km", "overtakes", "positions_gained",
                    "headway_below_1s_share", "wall_time_s",
                )  # fmt: skip
                drives.append({"seed": seed, **{k: summary[k] for k in keep}})
                d = drives[-1]
                print(f"{expert} {track} seed {seed}: {d['laps']} laps, off {d['off_track']}, "
                      f"{d['collision_events']} contacts, {d['mean_speed_kmh']} km/h, "
                      f"{d['overtakes']} overtakes", flush=True)  # fmt: skip
        alone = {
            track: expert_drive(track, 3, SPEED_LIMIT_KMH, None, 0, expert=expert)[0][
                "mean_speed_kmh"
            ]
            for track in held_out_tracks()
        }
        summary = totals(drives)
        empty_mean = sum(alone.values()) / len(alone)
        experts[expert] = {
            "command": f"kerb drive --expert {expert} --env {ENV_ID} --track T --laps 3 "
            "--seed S --json",
            "totals": summary,
            "empty_road_mean_speed_kmh": {t: round(v, 2) for t, v in alone.items()},
            "speed_in_traffic_over_empty_road": round(summary["mean_speed_kmh"] / empty_mean, 4),
            "drives": drives,
        }
    result = {
        "benchmark": "traffic_expert",
        "env_id": ENV_ID,
        "speed_limit_kmh": SPEED_LIMIT_KMH,
        "opponents": "5, target speeds uniform in 60-80% of the limit (54-72 km/h)",
        "tracks": list(held_out_tracks()),
        "target": "every drive 3 laps, never off the road, no contact",
        "experts": experts,
        "provenance": finish(prov),
    }
    write_result(f"traffic_expert_seeds0-{args.seeds - 1}.json", result)


if __name__ == "__main__":
    main()
