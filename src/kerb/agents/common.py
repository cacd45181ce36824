"""Leaves shared by the agents: target-network updates, schedules, exploration noise, seeding,
random-generator and optimiser state as flat tensors, the torch thread count, and devices.

Devices: every agent's config has ``device`` (``auto``: CUDA when
``torch.cuda.is_available()``, else the CPU; ``cpu``; ``cuda`` or ``cuda:N``), checked by
:func:`check_device` and resolved by :func:`resolve_device` when the agent is built. Networks
and optimisers live on it; replay memories stay on the host (numpy), and a sampled batch goes
over with :func:`batch_to_device` (from pinned memory, asynchronously, on CUDA; unchanged on
the CPU). Random generators that drive sampling and exploration stay on the CPU (numpy, or a
CPU ``torch.Generator``) and their draws are moved to the device, so a seed gives the same
draws on every device and a checkpoint's generator states fit any machine. State dicts hold
CPU tensors (:func:`module_state`, :func:`flatten_state`), and loading copies them onto the
agent's device.

Threads: the default networks are small (two hidden layers of 128), so a gradient update is a
few milliseconds of dense matrix work plus per-op dispatch. Measured on the 2-core development
machine while others shared it (batch 256, 2x128 TD3 update): 1 intra-op thread ~365
updates/s, 2 threads ~375; for 2x256 nets 2 threads gave +35 %. But with other processes (or
the simulator's numba kernels) busy on the same cores, 2 threads made tiny nets up to 10x
slower (OpenMP workers waiting on a busy core). :func:`configure_torch_threads` therefore
defaults to half the usable cores (1 on this machine, at most 4); the training loop calls it
once per process, agents never change it.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from kerb.errors import ConfigError

# --- devices --------------------------------------------------------------------------------

DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N")
"""What a config's ``device`` accepts (N: a CUDA device index)."""
DEVICE_DOC = "auto: CUDA when torch.cuda.is_available(), else the CPU; cpu; cuda or cuda:N"


def check_device(name: str) -> None:
    """ConfigError naming the accepted values unless ``name`` is one of
    :data:`DEVICE_CHOICES` (whether CUDA is there is :func:`resolve_device`'s question)."""
    if isinstance(name, str):
        if name in ("auto", "cpu", "cuda"):
            return
        index = name.removeprefix("cuda:")
        if name.startswith("cuda:") and index.isdigit() and index.isascii():
            return
    raise ConfigError(
        f"device must be one of {', '.join(DEVICE_CHOICES)} ({DEVICE_DOC}), got {name!r}"
    )


def _no_cuda_reason() -> str:
    built = torch.version.cuda
    why = "built without CUDA" if built is None else f"built with CUDA {built}, no GPU found"
    return f"torch {torch.__version__}, {why}"


def resolve_device(name: str) -> torch.device:
    """The torch device of a config's ``device``: ``auto`` is CUDA when
    ``torch.cuda.is_available()``, else the CPU; ``cuda`` / ``cuda:N`` without CUDA (or
    without device N) and any other value are a ConfigError saying what to use instead."""
    check_device(name)
    if name == "cpu":
        return torch.device("cpu")
    available = torch.cuda.is_available()
    if name == "auto":
        return torch.device("cuda" if available else "cpu")
    if not available:
        raise ConfigError(
            f"device={name} was asked for, but torch.cuda.is_available() is False "
            f"({_no_cuda_reason()}); use device=cpu or device=auto"
        )
    device = torch.device(name)
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise ConfigError(
            f"device={name} was asked for, but torch sees {count} CUDA device(s) "
            f"(cuda:0..cuda:{count - 1}); use one of them, device=cuda or device=auto"
        )
    return device


def to_device(x: np.ndarray | torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host array or tensor on ``device``: on the CPU ``torch.as_tensor(x)`` (no copy of a
    numpy array); on CUDA copied from pinned memory without blocking (the copy runs on the
    stream while the host goes on; the pinned block is kept until it is done)."""
    t = torch.as_tensor(x)
    if device.type != "cuda":
        return t.to(device)
    if t.device.type == "cpu":
        if not t.is_pinned():
            t = t.pin_memory()
        return t.to(device, non_blocking=True)
    return t.to(device)


def batch_to_device(
    batch: Mapping[str, np.ndarray | torch.Tensor], device: torch.device
) -> dict[str, torch.Tensor]:
    """A batch sampled on the host (arrays or CPU tensors by key) on ``device``
    (:func:`to_device`)."""
    return {k: to_device(v, device) for k, v in batch.items()}


def module_device(module: nn.Module) -> torch.device:
    """The device of a module's first parameter or buffer (the CPU for an empty module)."""
    for tensor in module.parameters():
        return tensor.device
    for tensor in module.buffers():
        return tensor.device
    return torch.device("cpu")


def cpu_module(module: nn.Module) -> nn.Module:
    """``module`` itself when all its parameters and buffers are on the CPU, else a deep copy
    moved there (for export and profiling, which run on the CPU)."""
    tensors = [*module.parameters(), *module.buffers()]
    if all(t.device.type == "cpu" for t in tensors):
        return module
    return copy.deepcopy(module).cpu()


# --- target networks ------------------------------------------------------------------------


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target <- (1 - tau) target + tau source`` for every parameter; buffers are copied.

    ``tau`` in [0, 1]: 1 is a hard update, 0 leaves the target unchanged.
    """
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must be in [0, 1], got {tau}")
    tp = list(target.parameters())
    sp = list(source.parameters())
    if len(tp) != len(sp):
        raise ValueError("target and source networks have different parameter lists")
    torch._foreach_lerp_(tp, sp, float(tau))
    for tb, sb in zip(target.buffers(), source.buffers(), strict=True):
        tb.copy_(sb)


@torch.no_grad()
def polyak_update_tensors(
    targets: Sequence[torch.Tensor], sources: Sequence[torch.Tensor], tau: float
) -> None:
    """:func:`polyak_update` on parameter lists gathered once (one fused call per update, no
    module traversal); the caller keeps any buffers in sync itself."""
    torch._foreach_lerp_(list(targets), list(sources), float(tau))


@torch.no_grad()
def hard_update(target: nn.Module, source: nn.Module) -> None:
    """Copy every parameter and buffer of ``source`` into ``target``."""
    target.load_state_dict(source.state_dict())


def actor_step(
    loss_fn: Callable[[], tuple[torch.Tensor, dict[str, torch.Tensor]]],
    optimizer: torch.optim.Optimizer,
    frozen: Sequence[nn.Parameter],
    params: Sequence[nn.Parameter],
    grad_clip: float | None,
) -> dict[str, torch.Tensor]:
    """One optimiser step on the actor loss ``loss_fn()`` (loss, metrics), computed through a
    critic whose ``frozen`` parameters get no gradient (saves their backward pass); ``params``
    are clipped to ``grad_clip`` global norm first (None: no clipping). Returns the metrics."""
    for p in frozen:
        p.requires_grad_(False)
    try:
        loss, metrics = loss_fn()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
    finally:
        for p in frozen:
            p.requires_grad_(True)
    if grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    return metrics


def frozen_copy(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` for use as a target network (no gradients)."""
    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


# --- schedules ------------------------------------------------------------------------------


class LinearSchedule:
    """``start`` at t = 0, linearly to ``end`` at t = ``duration``, then ``end``.

    t counts whatever the caller counts (env transitions for epsilon and noise).
    """

    def __init__(self, start: float, end: float, duration: int) -> None:
        if duration < 0:
            raise ValueError(f"schedule duration must be >= 0, got {duration}")
        self.start, self.end, self.duration = float(start), float(end), int(duration)

    def __call__(self, t: int) -> float:
        if self.duration == 0 or t >= self.duration:
            return self.end
        return self.start + (self.end - self.start) * max(t, 0) / self.duration


class ExponentialSchedule:
    """``end + (start - end) * 0.5 ** (t / half_life)``: halves the distance to ``end`` every
    ``half_life`` steps."""

    def __init__(self, start: float, end: float, half_life: float) -> None:
        if half_life <= 0:
            raise ValueError(f"half_life must be > 0, got {half_life}")
        self.start, self.end, self.half_life = float(start), float(end), float(half_life)

    def __call__(self, t: int) -> float:
        return self.end + (self.start - self.end) * 0.5 ** (max(t, 0) / self.half_life)


# --- exploration noise ----------------------------------------------------------------------


class GaussianNoise:
    """Independent N(0, sigma^2) noise of ``shape`` (B, A) per call; ``sigma`` may be a scalar
    or an array broadcast over the action dimensions and can be changed between calls."""

    def __init__(
        self, sigma: float | np.ndarray, shape: tuple[int, ...], rng: np.random.Generator
    ) -> None:
        self.sigma = np.asarray(sigma, dtype=np.float64)
        self.shape = tuple(shape)
        self.rng = rng

    def sample(self) -> np.ndarray:
        return self.sigma * self.rng.standard_normal(self.shape)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Nothing to forget: Gaussian noise has no state."""

    def state(self) -> np.ndarray:
        return np.zeros(self.shape)

    def load_state(self, x: np.ndarray) -> None:
        """Nothing to restore (kept for symmetry with :class:`OrnsteinUhlenbeckNoise`)."""


class OrnsteinUhlenbeckNoise:
    """Temporally correlated noise, one process per sub-environment and action dimension:
    ``x <- x - theta x dt + sigma sqrt(dt) N(0, 1)``; its stationary std is
    ``sigma / sqrt(2 theta)`` (for small ``theta dt``). ``dt`` is in the units ``theta`` is a
    rate of (1: per env step)."""

    def __init__(
        self,
        theta: float,
        sigma: float | np.ndarray,
        dt: float,
        shape: tuple[int, ...],
        rng: np.random.Generator,
    ) -> None:
        if theta < 0 or dt <= 0:
            raise ValueError(f"need theta >= 0 and dt > 0, got theta={theta}, dt={dt}")
        self.theta, self.dt = float(theta), float(dt)
        self.sigma = np.asarray(sigma, dtype=np.float64)
        self.shape = tuple(shape)
        self.rng = rng
        self.x = np.zeros(self.shape)

    def sample(self) -> np.ndarray:
        noise = self.rng.standard_normal(self.shape)
        self.x = self.x - self.theta * self.x * self.dt + self.sigma * math.sqrt(self.dt) * noise
        return self.x.copy()

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Restart the processes of the sub-environments in ``mask`` (B,) (all when None)."""
        if mask is None:
            self.x[...] = 0.0
        else:
            self.x[np.asarray(mask, dtype=bool)] = 0.0

    def state(self) -> np.ndarray:
        return self.x.copy()

    def load_state(self, x: np.ndarray) -> None:
        if x.shape != self.shape:
            raise ValueError(f"OU noise state has shape {x.shape}, expected {self.shape}")
        self.x = np.asarray(x, dtype=np.float64).copy()


def configure_torch_threads(num_threads: int | None = None) -> int:
    """Set torch's intra-op threads (default: half the usable cores, 1 to 4) and return it."""
    if num_threads is None:
        if hasattr(os, "sched_getaffinity"):
            cores = len(os.sched_getaffinity(0))
        else:
            cores = os.cpu_count() or 1
        num_threads = max(1, min(4, cores // 2))
    if num_threads < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    torch.set_num_threads(int(num_threads))
    return int(num_threads)


# --- nested state as flat tensors -----------------------------------------------------------
#
# safetensors holds a flat str -> Tensor mapping. A nested state (an optimiser's state_dict:
# dicts keyed by ints and strings, lists, tuples, python numbers, None) is written as one key
# per leaf, "<prefix>/<path>@<tag>", where the tag says how to rebuild the leaf, plus one
# marker key "<prefix>/<path>@dict|list|tuple" per container (so empty ones survive). Integer
# dict keys are written as "#<n>".

_SEP = "/"


def _key_segment(k: Any) -> str:
    if isinstance(k, bool) or not isinstance(k, int | str):
        raise TypeError(f"cannot flatten a dict key of type {type(k).__name__}: {k!r}")
    if isinstance(k, int):
        return f"#{k}"
    if not k or _SEP in k or "@" in k or k.startswith("#"):
        raise ValueError(f"cannot flatten the dict key {k!r} (empty, or holds '/', '@', '#')")
    return k


def flatten_state(obj: Any, prefix: str) -> dict[str, torch.Tensor]:
    """A nested structure of dicts, lists, tuples, tensors, bools, ints, floats, strings and
    None as flat ``str -> Tensor`` entries under ``prefix`` (see :func:`unflatten_state`)."""
    out: dict[str, torch.Tensor] = {}

    def walk(x: Any, path: str) -> None:
        if isinstance(x, torch.Tensor):
            out[f"{path}@tensor"] = x.detach().to("cpu", copy=True)
        elif isinstance(x, Mapping):
            out[f"{path}@dict"] = torch.zeros(0)
            for k, v in x.items():
                walk(v, f"{path}{_SEP}{_key_segment(k)}")
        elif isinstance(x, list | tuple):
            out[f"{path}@{'list' if isinstance(x, list) else 'tuple'}"] = torch.tensor([len(x)])
            for i, v in enumerate(x):
                walk(v, f"{path}{_SEP}{i}")
        elif isinstance(x, bool | np.bool_):
            out[f"{path}@bool"] = torch.tensor(bool(x))
        elif isinstance(x, int | np.integer):
            out[f"{path}@int"] = torch.tensor(int(x), dtype=torch.int64)
        elif isinstance(x, float | np.floating):
            out[f"{path}@float"] = torch.tensor(float(x), dtype=torch.float64)
        elif isinstance(x, str):
            out[f"{path}@str"] = torch.tensor(list(x.encode("utf-8")), dtype=torch.uint8)
        elif x is None:
            out[f"{path}@none"] = torch.zeros(0)
        else:
            raise TypeError(f"cannot flatten {type(x).__name__} at {path!r}")

    walk(obj, prefix)
    return out


def unflatten_state(flat: Mapping[str, torch.Tensor], prefix: str) -> Any:
    """Rebuild the structure :func:`flatten_state` wrote under ``prefix`` (other keys are
    ignored); a missing root raises ValueError."""
    entries: dict[tuple[str, ...], tuple[str, torch.Tensor]] = {}
    head = prefix + _SEP
    for key, value in flat.items():
        if "@" not in key:
            continue
        path, tag = key.rsplit("@", 1)
        if path == prefix:
            entries[()] = (tag, value)
        elif path.startswith(head):
            entries[tuple(path[len(head) :].split(_SEP))] = (tag, value)
    if () not in entries:
        raise ValueError(f"state has no entry {prefix!r}")

    children: dict[tuple[str, ...], list[str]] = {}
    for path in entries:
        if path:
            children.setdefault(path[:-1], []).append(path[-1])

    def build(path: tuple[str, ...]) -> Any:
        tag, value = entries[path]
        kids = children.get(path, [])
        if tag == "tensor":
            return value.clone()
        if tag == "dict":
            return {(int(k[1:]) if k.startswith("#") else k): build((*path, k)) for k in kids}
        if tag in ("list", "tuple"):
            n = int(value.reshape(-1)[0])
            name = _SEP.join((prefix, *path))
            if sorted(kids, key=int) != [str(i) for i in range(n)]:
                raise ValueError(f"state entry {name!r} lacks some of its {n} items")
            items = [build((*path, str(i))) for i in range(n)]
            return items if tag == "list" else tuple(items)
        if tag == "bool":
            return bool(value)
        if tag == "int":
            return int(value)
        if tag == "float":
            return float(value)
        if tag == "str":
            return bytes(value.tolist()).decode("utf-8")
        if tag == "none":
            return None
        raise ValueError(f"unknown tag {tag!r} in state entry {_SEP.join((prefix, *path))!r}")

    return build(())


def optimizer_state(optimizer: torch.optim.Optimizer, prefix: str) -> dict[str, torch.Tensor]:
    """An optimiser's full state_dict (moments, step counts, hyper-parameters) as flat tensors."""
    return flatten_state(optimizer.state_dict(), prefix)


def load_optimizer_state(
    optimizer: torch.optim.Optimizer, flat: Mapping[str, torch.Tensor], prefix: str
) -> None:
    """Restore :func:`optimizer_state`; a missing entry or a moment whose shape does not match
    its parameter raises ValueError naming the key."""
    sd = unflatten_state(flat, prefix)
    if not isinstance(sd, dict) or "state" not in sd or "param_groups" not in sd:
        raise ValueError(f"state entry {prefix!r} is not an optimiser state")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for pid, pstate in sd["state"].items():
        if not 0 <= pid < len(params):
            raise ValueError(f"{prefix}/#{pid}: no such parameter in the optimiser")
        for name, value in pstate.items():
            if (
                isinstance(value, torch.Tensor)
                and value.ndim > 0
                and value.shape != params[pid].shape
            ):
                raise ValueError(
                    f"{prefix}/state/#{pid}/{name}: shape {tuple(value.shape)} does not match "
                    f"the parameter's {tuple(params[pid].shape)}"
                )
    optimizer.load_state_dict(sd)


def check_module_state(
    module: nn.Module, state: Mapping[str, torch.Tensor], prefix: str
) -> dict[str, torch.Tensor]:
    """The entries of ``module``'s state_dict found under ``prefix + "."`` in ``state``;
    a missing key or a shape mismatch raises ValueError naming the key."""
    own = module.state_dict()
    picked: dict[str, torch.Tensor] = {}
    for name, tensor in own.items():
        key = f"{prefix}.{name}"
        if key not in state:
            raise ValueError(f"state has no entry {key!r}")
        value = state[key]
        if tuple(value.shape) != tuple(tensor.shape):
            raise ValueError(
                f"state entry {key!r} has shape {tuple(value.shape)}, the network needs "
                f"{tuple(tensor.shape)}"
            )
        picked[name] = value
    return picked


def module_state(module: nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    """``module.state_dict()`` under ``prefix + "."``, detached copies on the CPU (a checkpoint
    written on a GPU loads anywhere; ``load_state_dict`` copies them onto the module's device)."""
    state = module.state_dict()
    return {f"{prefix}.{k}": v.detach().to("cpu", copy=True) for k, v in state.items()}


def load_module_state(module: nn.Module, state: Mapping[str, torch.Tensor], prefix: str) -> None:
    """Restore :func:`module_state` (checked with :func:`check_module_state`)."""
    module.load_state_dict(check_module_state(module, state, prefix))


def require_keys(state: Mapping[str, torch.Tensor], keys: Iterable[str]) -> None:
    """Raise ValueError naming the first of ``keys`` missing from ``state``."""
    for key in keys:
        if key not in state:
            raise ValueError(f"state has no entry {key!r}")


def check_entry_shape(state: Mapping[str, torch.Tensor], key: str, shape: tuple[int, ...]) -> None:
    """Raise ValueError if ``state[key]`` is missing or does not have ``shape``."""
    require_keys(state, [key])
    if tuple(state[key].shape) != shape:
        raise ValueError(f"state entry {key!r} has shape {tuple(state[key].shape)}, need {shape}")


@contextlib.contextmanager
def seeded_init(seed: int) -> Iterator[None]:
    """A context in which torch's global generator is seeded with ``seed`` and restored after:
    network construction draws its initial weights from the config's seed without disturbing
    the caller's random state."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


def bounded_box(action_space: Any, algo: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 of a bounded 1-d Box action space; ConfigError naming ``algo`` for
    any other space."""
    if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
        raise ConfigError(f"{algo} needs a 1-d Box action space, got {action_space}")
    low = np.asarray(action_space.low, dtype=np.float32)
    high = np.asarray(action_space.high, dtype=np.float32)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ConfigError(f"{algo} needs a bounded action box, got {action_space}")
    return low, high
