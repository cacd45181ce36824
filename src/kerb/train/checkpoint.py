"""Checkpoints: ``checkpoints/step_XXXXXXXXX/`` directories written atomically.

A checkpoint directory holds

- ``agent.safetensors``: :meth:`Agent.state_dict` (networks, optimisers, counters, generators),
- ``buffer.npz``: :meth:`Agent.buffer_state` (plain arrays, no pickles),
- ``env_state.npz``: the vector env's arrays and the current observations (so a resumed run
  continues the very episodes it was in),
- ``train_state.json``: step, episodes, wall time, the loop's counters, every random generator's
  state as plain lists, and the size and SHA-256 of each file above (written last).

It is written into a hidden temporary directory that is renamed into place; only then is the
``checkpoints/latest`` pointer replaced (atomically), and old checkpoints beyond the newest
``keep`` are removed. A process killed at any moment therefore leaves ``latest`` pointing at a
complete checkpoint. Loading never unpickles: safetensors for tensors, ``allow_pickle=False`` for
arrays, JSON for the rest.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import random
import re
import shutil
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kerb.agents.base import Agent
from kerb.errors import KerbError
from kerb.fileio import atomic_write_text, naming

CHECKPOINTS_DIR = "checkpoints"
LATEST_FILE = "latest"
AUTO_NAME = "auto"
"""The checkpoint a run is judged by: ``best`` where it kept one, else ``latest``."""
BEST_NAME = "best"
"""Pointer file naming the checkpoint of the best evaluation so far (no replay memory)."""
BEST_PREFIX = "best-"
AGENT_FILE = "agent.safetensors"
BUFFER_FILE = "buffer.npz"
ENV_FILE = "env_state.npz"
STATE_FILE = "train_state.json"
FORMAT_VERSION = 1
_NAME = re.compile(r"^step_(\d{9,})$")
_TMP_PREFIX = ".tmp-"


class CheckpointError(KerbError, ValueError):
    """A checkpoint that is missing, corrupt, truncated or does not fit the run."""


def checkpoint_name(step: int) -> str:
    """Directory name of the checkpoint at ``step``."""
    return f"step_{int(step):09d}"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _digest(path: Path) -> dict[str, Any]:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return {"bytes": path.stat().st_size, "sha256": h.hexdigest()}


def save_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` as an ``.npz`` (uncompressed) refusing object arrays, then fsync."""
    with open(path, "wb") as fh:
        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, value in arrays.items():
                arr = np.asarray(value)
                if arr.dtype.hasobject:
                    raise CheckpointError(
                        f"{path.name}: array {key!r} has dtype object, which needs pickles"
                    )
                with zf.open(key + ".npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, arr, allow_pickle=False)
        fh.flush()
        os.fsync(fh.fileno())


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    """Read an ``.npz`` written by :func:`save_arrays` without unpickling anything."""
    if not path.is_file():
        raise CheckpointError(f"{path} is missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except Exception as err:  # noqa: BLE001  (any failure of the reader means a bad file)
        raise CheckpointError(
            f"{path} is corrupt or truncated ({type(err).__name__}: {err})"
        ) from None


def _plain_rng_state() -> dict[str, Any]:
    version, state, gauss = random.getstate()
    legacy = np.random.get_state()  # noqa: NPY002  (code that still draws from the global)
    return {
        "python": [version, list(state), gauss],
        "numpy_global": [legacy[0], legacy[1].tolist(), *legacy[2:]],
        "torch": torch.get_rng_state().tolist(),
    }


def _restore_rng_state(state: dict[str, Any]) -> None:
    version, inner, gauss = state["python"]
    random.setstate((version, tuple(inner), gauss))
    name, keys, pos, has_gauss, cached = state["numpy_global"]
    legacy = (name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached)
    np.random.set_state(legacy)  # noqa: NPY002
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))


# --- the env ------------------------------------------------------------------------------


def _env_parts(venv: Any) -> dict[str, Any] | None:
    """The env, its task and world (``task``, ``world``), or with several tracks at once every
    task and world (``task0``, ``world0``, ``task1``, ...)."""
    base = getattr(venv, "unwrapped", venv)
    tasks = getattr(base, "tasks", None) or [getattr(base, "task", None)]
    if any(t is None or getattr(t, "world", None) is None for t in tasks):
        return None
    if len(tasks) == 1:
        return {"env": base, "task": tasks[0], "world": tasks[0].world}
    parts: dict[str, Any] = {"env": base}
    for i, task in enumerate(tasks):
        parts[f"task{i}"], parts[f"world{i}"] = task, task.world
    return parts


def snapshot_env(venv: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
    """The public writable arrays, scalars and generator states of a kerb vector env, its task
    and its world (None for another kind of env); read-only arrays are constants."""
    parts = _env_parts(venv)
    if parts is None:
        return None
    arrays: dict[str, np.ndarray] = {}
    plain: dict[str, Any] = {"scalars": {}, "rngs": {}}
    for part, obj in parts.items():
        for name, value in vars(obj).items():
            if name.startswith("_"):
                continue
            key = f"{part}.{name}"
            if isinstance(value, np.ndarray):
                if value.flags.writeable:
                    arrays[key] = value.copy()
            elif isinstance(value, np.random.Generator):
                plain["rngs"][key] = value.bit_generator.state
            elif isinstance(value, bool | int | float):
                plain["scalars"][key] = value
    return arrays, plain


DERIVED_WORLD_ARRAYS = frozenset({"grade"})
"""World arrays a snapshot may lack (written by a kerb before them): recomputed from the rest
after a restore."""


def restore_env(venv: Any, arrays: dict[str, np.ndarray], plain: dict[str, Any]) -> list[str]:
    """Put a :func:`snapshot_env` back into an env built and reset the same way; the list of
    differences found (empty when the env was restored completely)."""
    parts = _env_parts(venv)
    if parts is None:
        return ["the env is not a kerb vector env"]
    problems: list[str] = []
    for part, task in list(parts.items()):
        if not part.startswith("task"):
            continue
        track_seed = plain.get("scalars", {}).get(f"{part}.track_seed")
        if track_seed is not None and track_seed >= 0 and track_seed != task.track_seed:
            # The run had moved on to another procedural track: rebuild the world on it first.
            task.use_procedural_track(int(track_seed))
    parts = _env_parts(venv)
    assert parts is not None
    current = snapshot_env(venv)
    assert current is not None
    now_arrays, now_plain = current
    for key in sorted(set(now_arrays) - set(arrays)):
        if key.split(".", 1)[1] not in DERIVED_WORLD_ARRAYS:
            problems.append(f"{key} is not in the snapshot")
    for key, saved in arrays.items():
        now = now_arrays.get(key)
        if now is None:
            problems.append(f"{key} is not in this env")
        elif now.shape != saved.shape or now.dtype != saved.dtype:
            problems.append(
                f"{key} is {saved.dtype}{list(saved.shape)} in the snapshot, "
                f"{now.dtype}{list(now.shape)} here"
            )
    for key in set(now_plain["rngs"]) ^ set(plain.get("rngs", {})):
        problems.append(f"generator {key} is in only one of snapshot and env")
    if problems:
        return problems
    for key, saved in arrays.items():
        part, name = key.split(".", 1)
        np.copyto(getattr(parts[part], name), saved)
    for part, obj in parts.items():
        if part.startswith("world"):
            obj.update_grade()
    for key, state in plain.get("rngs", {}).items():
        part, name = key.split(".", 1)
        getattr(parts[part], name).bit_generator.state = state
    for key, value in plain.get("scalars", {}).items():
        part, name = key.split(".", 1)
        if hasattr(parts[part], name):
            setattr(parts[part], name, value)
    return []


# --- saving -------------------------------------------------------------------------------


def checkpoints_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / CHECKPOINTS_DIR


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoint directories of a run, oldest first."""
    root = checkpoints_dir(run_dir)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and _NAME.match(p.name)]
    return sorted(found, key=lambda p: int(_NAME.match(p.name).group(1)))


def save_checkpoint(
    run_dir: str | Path,
    step: int,
    agent: Agent,
    train_state: dict[str, Any],
    *,
    env_arrays: dict[str, np.ndarray] | None = None,
    keep: int = 3,
) -> Path:
    """Write the checkpoint at ``step`` (see the module docstring); its final path."""
    root = _checkpoints_root(run_dir)
    final = root / checkpoint_name(step)
    if final.exists() and _read_latest_name(root) != final.name:
        # Left by a run killed between the rename and the pointer: not part of this history.
        shutil.rmtree(final)
    if not final.exists():
        write = functools.partial(
            _write_checkpoint_files, step=step, agent=agent, train_state=train_state,
            env_arrays=env_arrays,
        )  # fmt: skip
        _write_atomically(final, write)
    _write_pointer(root, LATEST_FILE, final.name)
    prune_checkpoints(run_dir, keep)
    return final


def _checkpoints_root(run_dir: str | Path) -> Path:
    """``run_dir/checkpoints``, made if missing; the run directory itself must exist (one
    deleted while the run writes is not silently made again)."""
    root = checkpoints_dir(run_dir)
    try:
        root.mkdir(exist_ok=True)
    except FileNotFoundError as err:
        raise naming(err, run_dir) from None
    return root


def _write_atomically(final: Path, write: Callable[[Path], None]) -> None:
    """Fill a hidden temporary directory with ``write(tmp)`` and rename it to ``final``; on any
    error the temporary directory is removed and an OSError names ``final``."""
    tmp = final.parent / f"{_TMP_PREFIX}{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        tmp.mkdir()
        write(tmp)
        _fsync_dir(tmp)
        os.replace(tmp, final)
        _fsync_dir(final.parent)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise naming(err, final) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _write_pointer(root: Path, pointer: str, name: str) -> None:
    """Replace the pointer file ``root/pointer`` by one naming ``name`` (atomically)."""
    try:
        atomic_write_text(root / pointer, name + "\n")
        _fsync_dir(root)
    except OSError as err:
        raise naming(err, root / pointer) from err


def save_best(run_dir: str | Path, step: int, agent: Agent, train_state: dict[str, Any]) -> Path:
    """Save the agent at ``step`` as the run's best (no replay memory or env state: it is for
    evaluation and export, not for resuming): a ``best-step_...`` directory, then the
    ``checkpoints/best`` pointer replaced atomically, then the previous best removed."""
    root = _checkpoints_root(run_dir)
    final = root / f"{BEST_PREFIX}{checkpoint_name(step)}"
    previous = _read_pointer(root, BEST_NAME)
    if final.exists():
        shutil.rmtree(final)
    write = functools.partial(
        _write_checkpoint_files, step=step, agent=agent, train_state=train_state,
        env_arrays=None, with_buffer=False,
    )  # fmt: skip
    _write_atomically(final, write)
    _write_pointer(root, BEST_NAME, final.name)
    if previous is not None and previous != final.name:
        shutil.rmtree(root / previous, ignore_errors=True)
    return final


def _write_checkpoint_files(
    folder: Path,
    step: int,
    agent: Agent,
    train_state: dict[str, Any],
    env_arrays: dict[str, np.ndarray] | None,
    *,
    with_buffer: bool = True,
) -> None:
    from safetensors.torch import save

    tensors = {}
    for key, value in agent.state_dict().items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(
                f"{AGENT_FILE}: state_dict()[{key!r}] is a {type(value).__name__}, not a tensor"
            )
        tensors[key] = value.detach().cpu().contiguous().clone()
    # Serialised in memory and written by Python, so that a failed write is an OSError with
    # its errno (safetensors' own writer raises its own exception type for a full disk).
    blob = save(tensors, metadata={"algo": agent.algo, "step": str(step)})
    with open(folder / AGENT_FILE, "wb") as fh:
        fh.write(blob)
        fh.flush()
        os.fsync(fh.fileno())
    files = [AGENT_FILE]
    if with_buffer:
        save_arrays(folder / BUFFER_FILE, dict(agent.buffer_state()))
        files.append(BUFFER_FILE)
    if env_arrays is not None:
        save_arrays(folder / ENV_FILE, env_arrays)
        files.append(ENV_FILE)
    state = {
        "format": FORMAT_VERSION,
        "step": int(step),
        "algo": agent.algo,
        **train_state,
        "global_rng": _plain_rng_state(),
        "files": {name: _digest(folder / name) for name in files},
    }
    atomic_write_text(folder / STATE_FILE, json.dumps(state))


def prune_checkpoints(run_dir: str | Path, keep: int) -> None:
    """Remove all but the newest ``keep`` checkpoints (never the one ``latest`` names) and
    temporary directories that killed runs left behind."""
    root = checkpoints_dir(run_dir)
    latest = _read_latest_name(root)
    existing = list_checkpoints(run_dir)
    for path in existing[: max(len(existing) - keep, 0)]:
        if path.name != latest:
            shutil.rmtree(path, ignore_errors=True)
    for path in root.iterdir():
        if path.is_dir() and path.name.startswith(_TMP_PREFIX):
            shutil.rmtree(path, ignore_errors=True)


# --- loading ------------------------------------------------------------------------------


def _read_pointer(root: Path, pointer: str) -> str | None:
    try:
        name = (root / pointer).read_text().strip()
    except FileNotFoundError:
        return None
    return name or None


def _read_latest_name(root: Path) -> str | None:
    return _read_pointer(root, LATEST_FILE)


def resolve_checkpoint(run_dir: str | Path, checkpoint: str | int = "latest") -> Path:
    """The directory of ``checkpoint``: ``"latest"``, ``"best"``, ``"auto"`` (the best when the
    run kept one, as its validation picked it, else the latest), a step number, a ``step_...``
    name or a path; CheckpointError naming what is missing."""
    root = checkpoints_dir(run_dir)
    if checkpoint == AUTO_NAME:
        checkpoint = BEST_NAME if _read_pointer(root, BEST_NAME) is not None else "latest"
    if checkpoint == BEST_NAME:
        name = _read_pointer(root, BEST_NAME)
        if name is None:
            raise CheckpointError(
                f"{root / BEST_NAME} is missing: the run has no evaluation to pick a best by"
            )
        path = root / name
    elif checkpoint == "latest":
        pointer = root / LATEST_FILE
        name = _read_latest_name(root)
        if name is None:
            raise CheckpointError(
                f"{pointer} is missing or empty: {run_dir} has no completed checkpoint"
            )
        if not _NAME.match(name):
            raise CheckpointError(f"{pointer} names {name!r}, not a checkpoint directory")
        path = root / name
    elif isinstance(checkpoint, int) or str(checkpoint).isdigit():
        path = root / checkpoint_name(int(checkpoint))
    elif _NAME.match(str(checkpoint)):
        path = root / str(checkpoint)
    else:
        path = Path(checkpoint)
    if not path.is_dir():
        available = ", ".join(p.name for p in list_checkpoints(run_dir)) or "none"
        raise CheckpointError(f"checkpoint {path} does not exist (available: {available})")
    return path


@dataclass
class Checkpoint:
    """A loaded checkpoint."""

    path: Path
    step: int
    train_state: dict[str, Any]
    agent_state: dict[str, torch.Tensor]
    buffer_state: dict[str, np.ndarray] | None
    env_arrays: dict[str, np.ndarray] | None

    def restore_global_rng(self) -> None:
        """Put Python's, numpy's global and torch's global generators back."""
        _restore_rng_state(self.train_state["global_rng"])


def _check_file(folder: Path, name: str, expected: dict[str, Any] | None) -> Path:
    path = folder / name
    if not path.is_file():
        raise CheckpointError(f"{path} is missing")
    if expected is not None:
        size = path.stat().st_size
        if size != expected["bytes"]:
            raise CheckpointError(
                f"{path} is truncated or overwritten: {size} bytes, "
                f"{STATE_FILE} recorded {expected['bytes']}"
            )
        if _digest(path)["sha256"] != expected["sha256"]:
            raise CheckpointError(
                f"{path} is corrupt: its SHA-256 differs from the one in {STATE_FILE}"
            )
    return path


def read_train_state(folder: Path) -> dict[str, Any]:
    """``train_state.json`` of a checkpoint directory, checked for the required fields."""
    path = folder / STATE_FILE
    if not path.is_file():
        raise CheckpointError(f"{path} is missing (incomplete checkpoint)")
    try:
        state = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is corrupt or truncated: {err}") from None
    required = ("format", "step", "algo", "files", "global_rng")
    missing = [k for k in required if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}")
    if state["format"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has format {state['format']}; this kerb reads format {FORMAT_VERSION}"
        )
    return state


def load_checkpoint(
    run_dir: str | Path, checkpoint: str | int = "latest", *, with_buffer: bool = True
) -> Checkpoint:
    """Read and verify a checkpoint (sizes and hashes of every file, no pickles)."""
    from safetensors.torch import load_file

    folder = resolve_checkpoint(run_dir, checkpoint)
    state = read_train_state(folder)
    files = state["files"]
    agent_path = _check_file(folder, AGENT_FILE, files.get(AGENT_FILE))
    try:
        # Onto the CPU whatever device wrote it (the map_location); load_state_dict copies
        # the tensors onto the agent's device.
        agent_state = load_file(str(agent_path), device="cpu")
    except Exception as err:  # noqa: BLE001  (any failure of the reader means a bad file)
        raise CheckpointError(
            f"{agent_path} is corrupt or truncated ({type(err).__name__}: {err})"
        ) from None
    buffer_state = None
    if with_buffer:
        buffer_state = load_arrays(_check_file(folder, BUFFER_FILE, files.get(BUFFER_FILE)))
    env_arrays = None
    if with_buffer and ENV_FILE in files:
        env_arrays = load_arrays(_check_file(folder, ENV_FILE, files[ENV_FILE]))
    return Checkpoint(folder, int(state["step"]), state, agent_state, buffer_state, env_arrays)


def check_fits(ckpt: Checkpoint, algo: str, env_id: str | None = None) -> None:
    """CheckpointError when a checkpoint was written by another algorithm or env."""
    path = ckpt.path / STATE_FILE
    if ckpt.train_state["algo"] != algo:
        raise CheckpointError(
            f"{path}: written by algo {ckpt.train_state['algo']!r}, but the run is {algo!r}"
        )
    saved_env = ckpt.train_state.get("env_id")
    if env_id is not None and saved_env is not None and saved_env != env_id:
        raise CheckpointError(f"{path}: written on env {saved_env!r}, but the run is {env_id!r}")


def restore_agent(agent: Agent, ckpt: Checkpoint, *, with_buffer: bool = True) -> None:
    """Load a checkpoint's tensors (and replay memory) into ``agent``; CheckpointError naming
    the file when they do not fit."""
    check_fits(ckpt, agent.algo)
    try:
        agent.load_state_dict(ckpt.agent_state)
    except (ValueError, KeyError, RuntimeError) as err:
        raise CheckpointError(
            f"{ckpt.path / AGENT_FILE} does not fit this {agent.algo} agent: {err}"
        ) from None
    if with_buffer and ckpt.buffer_state is not None:
        try:
            agent.load_buffer_state(ckpt.buffer_state)
        except (ValueError, KeyError, RuntimeError) as err:
            raise CheckpointError(
                f"{ckpt.path / BUFFER_FILE} does not fit this {agent.algo} agent: {err}"
            ) from None
