"""kerb demos record: the P-controller's driving to a dataset on disk."""

from __future__ import annotations

import json

import numpy as np

from kerb.agents.demos import DemoDataset
from kerb.apps.cli import main


def test_record_writes_a_loadable_dataset(capsys, tmp_path) -> None:
    out = tmp_path / "demos"
    code = main(["demos", "record", "--expert", "--episodes", "2", "--max-steps", "120",
                 "--out", str(out), "--json", "track=oval", "pedal=true"])  # fmt: skip
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 2 and result["steps"] == 240 and result["action_shape"] == [2]
    data = DemoDataset.load(out, env_id="kerb/LaneKeeping-v0")
    assert data.num_episodes == 2 and np.flatnonzero(data.episode_starts).tolist() == [0, 120]
    assert np.all(np.abs(data.actions) <= 1.0)


def test_record_needs_the_expert_and_a_real_track(capsys, tmp_path) -> None:
    assert main(["demos", "record", "--out", str(tmp_path / "a")]) == 2
    assert "--expert" in capsys.readouterr().err
    assert main(["demos", "record", "--expert", "--out", str(tmp_path / "b"), "track=nowhere"]) == 2
    assert "unknown track 'nowhere'" in capsys.readouterr().err
