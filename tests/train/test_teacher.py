"""A trained run as DAgger's privileged teacher: it reads the state of the student's cars as its
own env built it, whatever the student reads; mismatched action boxes and non-runs are clear
errors; ``--teacher`` labels a pixel student's states end to end."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from train_helpers import small_run

import kerb
from kerb.envs.actions import ActionTiling
from kerb.errors import ConfigError, KerbError
from kerb.train.checkpoint import load_checkpoint
from kerb.train.config import make_train_config
from kerb.train.evaluate import load_agent
from kerb.train.loop import train
from kerb.train.teacher import load_teacher

ENV = {"track": "oval", "pedal": True}
PIXELS = {**ENV, "image_size": 36, "speed_bar": True}


@pytest.fixture(scope="module")
def teacher_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small DDAC run on the oval with one pedal axis: a policy whose actions are its own,
    not the P-controller's."""
    out = tmp_path_factory.mktemp("teacher") / "ddac"
    cfg, agent = small_run("ddac", steps=800, extra=["env.pedal=true"])
    train(cfg, agent, out, progress=False)
    return out


def test_the_teacher_acts_on_the_state_of_the_students_cars(teacher_run: Path) -> None:
    pixels = kerb.make_vec("kerb/LaneKeepingPixels-v0", 4, **PIXELS)
    state = kerb.make_vec("kerb/LaneKeeping-v0", 4, **ENV)
    teacher = load_teacher(teacher_run, pixels)
    policy, _ = load_agent(teacher_run)
    obs, _ = state.reset(seed=5)
    image, _ = pixels.reset(seed=5)
    assert image.shape == (4, 36, 36, 3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        np.testing.assert_allclose(teacher.observations(), obs, atol=1e-6)
        np.testing.assert_allclose(teacher(), policy.act(obs, explore=False), atol=1e-5)
        actions = rng.uniform(-0.3, 0.6, (4, 2)).astype(np.float32)
        obs, *_ = state.step(actions)
        pixels.step(actions)


def test_a_teacher_in_another_action_box_or_no_run_is_a_clear_error(
    teacher_run: Path, tmp_path: Path
) -> None:
    two_pedals = kerb.make_vec("kerb/LaneKeepingPixels-v0", 2, track="oval", image_size=36)
    with pytest.raises(ConfigError, match="set env.pedal to match"):
        load_teacher(teacher_run, two_pedals)
    pixels = kerb.make_vec("kerb/LaneKeepingPixels-v0", 2, **PIXELS)
    with pytest.raises(KerbError, match="not a kerb run directory"):
        load_teacher(tmp_path, pixels)
    pixel_teacher = tmp_path / "pixel_teacher"
    shutil.copytree(teacher_run, pixel_teacher)
    doc = yaml.safe_load((pixel_teacher / "config.yaml").read_text())
    doc["train"]["env_id"] = "kerb/LaneKeepingPixels-v0"
    (pixel_teacher / "config.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match="a privileged teacher reads the state"):
        load_teacher(pixel_teacher, pixels)


def test_a_pixel_student_is_labelled_by_the_teacher(teacher_run: Path, tmp_path: Path) -> None:
    train_opts = {"steps": 128, "num_envs": 4, "eval_every": 0, "checkpoint_every_s": 0}
    cfg = make_train_config("dagger", "kerb/LaneKeepingPixels-v0", train_opts, PIXELS)
    agent = {"teacher": str(teacher_run), "net": "cnn", "rounds": 2, "round_steps": 64,
             "regression.hidden": "16", "regression.epochs": 1}  # fmt: skip
    train(cfg, agent, tmp_path / "student", progress=False)
    labels = load_checkpoint(tmp_path / "student").buffer_state["labels"]
    # The first labels are the teacher's actions at the seeded start states (epsilon 1).
    state = kerb.make_vec("kerb/LaneKeeping-v0", 4, **ENV)
    obs, _ = state.reset(seed=cfg.seed)
    policy, _ = load_agent(teacher_run)
    np.testing.assert_allclose(labels[:4], policy.act(obs, explore=False), atol=1e-5)
    assert len(labels) == 128
    with pytest.raises(ConfigError, match="not both"):
        train(cfg, {**agent, "expert": "traffic"}, tmp_path / "both", progress=False)


def test_a_discrete_teacher_labels_with_its_tiles(tmp_path: Path) -> None:
    cfg, agent = small_run("dqn", steps=400, extra=["learning_starts=100"])
    train(cfg, agent, tmp_path / "dqn", progress=False)
    pixels = kerb.make_vec("kerb/LaneKeepingPixels-v0", 3, track="oval", image_size=36)
    state = kerb.make_vec("kerb/LaneKeeping-v0", 3, track="oval")
    teacher = load_teacher(tmp_path / "dqn", pixels)
    policy, _ = load_agent(tmp_path / "dqn")
    obs, _ = state.reset(seed=2)
    pixels.reset(seed=2)
    tiles = policy.act(obs, explore=False)
    np.testing.assert_array_equal(teacher(), ActionTiling().table[tiles])
    assert teacher().shape == (3, 3)
