"""Run directories written by kerb 0.1.0 (config format 1, DAgger's regression fields flat)
still load: evaluation reads them and training resumes them exactly from their checkpoint.

The fixtures were written by commit 2530d66 (kerb 0.1.0): ``kerb train --algo dqn|dagger
--env kerb/LaneKeeping-v0 --steps 400 num_envs=2 env.track=oval`` with tiny networks.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from kerb.apps.cli import main
from kerb.train.config import CONFIG_FORMAT, read_run_config

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "runs_kerb_0.1.0"


@pytest.fixture(params=["dqn", "dagger"])
def old_run(request: pytest.FixtureRequest, tmp_path: Path) -> Path:
    run = tmp_path / request.param
    shutil.copytree(FIXTURES / request.param, run)
    return run


def test_an_old_run_is_read_with_its_agent_config(old_run: Path) -> None:
    run = read_run_config(old_run)
    assert run.train.steps == 400 and run.train.env_options["track"] == "oval"
    if run.train.algo == "dagger":
        assert run.agent.regression.hidden == (16, 16) and run.agent.regression.epochs == 2
        assert run.agent.rounds == 2 and run.agent.round_steps == 200
    else:
        assert run.agent.hidden == (16, 16) and run.agent.buffer_size == 400


def test_an_old_run_evaluates_and_resumes(capsys, old_run: Path) -> None:
    assert main(["eval", str(old_run), "--track", "oval", "--json", "--max-laps", "1"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["checkpoint_step"] == 400
    # kerb 0.2.0 stores the car's length and width among its parameters (80 columns, not 78):
    # the agent, its replay memory and the counters resume exactly, the episodes start anew.
    with pytest.warns(RuntimeWarning, match=r"params_arr is float64\[78\] in the snapshot"):
        code = main(["train", "--resume", str(old_run), "--steps", "800", "--json",
                     "--no-progress"])  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["resumed_from"] == 400 and summary["steps"] == 800
    doc = yaml.safe_load((old_run / "config.yaml").read_text())
    assert doc["config_format"] == CONFIG_FORMAT and doc["train"]["steps"] == 800
