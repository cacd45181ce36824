"""Writing a searched configuration as a tuned default: one entry replaced, the rest kept."""

from __future__ import annotations

import shutil

import pytest
import yaml

from kerb.apps.tune.write_default import defaults_file, write_tuned_default
from kerb.errors import ConfigError

ENTRY = {
    "steps": 12_000_000,
    "train": {"num_envs": 4096, "eval_every": 4_000_000, "eval_track": "training"},
    "env": {"track": "random", "initial_speed_kmh": 100.0},
    "agent": {"hidden": [64, 64], "lr": 0.0007},
}


@pytest.fixture
def lane_keeping(tmp_path):
    path = tmp_path / "LaneKeeping-v0.yaml"
    shutil.copy(defaults_file("kerb/LaneKeeping-v0"), path)
    return path


def test_the_entry_is_replaced_and_everything_else_kept(lane_keeping, tmp_path):
    before = yaml.safe_load(lane_keeping.read_text())
    text_before = lane_keeping.read_text()
    record = tmp_path / "search.json"
    write_tuned_default("ppo", "kerb/LaneKeeping-v0", ENTRY, record, path=lane_keeping)
    after = yaml.safe_load(lane_keeping.read_text())
    assert after["algos"]["ppo"] == {**ENTRY, "search": str(record.resolve())}
    others = {k: v for k, v in before["algos"].items() if k != "ppo"}
    assert {k: v for k, v in after["algos"].items() if k != "ppo"} == others
    assert after["recommended"] == before["recommended"]
    # The comments and the anchors of the other entries are the file's own still.
    head = text_before[: text_before.index("  ppo:")]
    assert lane_keeping.read_text().startswith(head)
    assert "&protocol" in lane_keeping.read_text()


def test_an_entry_whose_anchor_others_use_is_refused(lane_keeping, tmp_path):
    text = lane_keeping.read_text()
    with pytest.raises(ConfigError, match="ddac entry defines the anchor.*protocol"):
        write_tuned_default("ddac", "kerb/LaneKeeping-v0", ENTRY, tmp_path / "s.json",
                            path=lane_keeping)  # fmt: skip
    assert lane_keeping.read_text() == text


def test_a_new_algorithm_or_a_new_file(lane_keeping, tmp_path):
    write_tuned_default("sac", "kerb/LaneKeeping-v0", ENTRY, tmp_path / "s.json", path=lane_keeping)
    assert yaml.safe_load(lane_keeping.read_text())["algos"]["sac"]["steps"] == 12_000_000
    fresh = tmp_path / "New-v0.yaml"
    write_tuned_default("ppo", "kerb/New-v0", ENTRY, tmp_path / "s.json", path=fresh)
    doc = yaml.safe_load(fresh.read_text())
    assert doc["recommended"] == "ppo"
    assert doc["algos"]["ppo"]["agent"] == ENTRY["agent"]
