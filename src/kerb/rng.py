"""Seeded random generators and their states as plain arrays (checkpoints hold no pickles).

Every random draw in kerb comes from a generator made here from a user-given seed.
"""

from __future__ import annotations

import numpy as np
import torch


def make_generators(seed: int) -> tuple[np.random.Generator, torch.Generator]:
    """A numpy Generator and a torch Generator, independent streams drawn from ``seed``."""
    np_seq, torch_seq = np.random.SeedSequence(int(seed)).spawn(2)
    gen = torch.Generator()
    gen.manual_seed(int(torch_seq.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))
    return np.random.default_rng(np_seq), gen


def derive_seed(seed: int, stream: int) -> int:
    """A 63-bit seed for the named sub-stream ``stream`` of ``seed`` (e.g. the replay buffer)."""
    seq = np.random.SeedSequence(int(seed), spawn_key=(int(stream),))
    return int(seq.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


_MASK64 = (1 << 64) - 1


def generator_state_array(rng: np.random.Generator) -> np.ndarray:
    """The state of a PCG64 numpy Generator as a (6,) uint64 array (no pickles)."""
    st = rng.bit_generator.state
    if st["bit_generator"] not in ("PCG64", "PCG64DXSM"):
        raise ValueError(f"only PCG64 generators can be saved, got {st['bit_generator']}")
    s, inc = int(st["state"]["state"]), int(st["state"]["inc"])
    words = [s >> 64, s & _MASK64, inc >> 64, inc & _MASK64, st["has_uint32"], st["uinteger"]]
    return np.asarray(words, dtype=np.uint64)


def set_generator_state_array(rng: np.random.Generator, arr: np.ndarray) -> None:
    """Restore :func:`generator_state_array` into ``rng`` (same bit generator kind)."""
    a = np.asarray(arr)
    if a.shape != (6,):
        raise ValueError(f"generator state must have shape (6,), got {a.shape}")
    w = [int(v) for v in a.astype(np.int64).view(np.uint64)]
    st = rng.bit_generator.state
    st["state"] = {"state": (w[0] << 64) | w[1], "inc": (w[2] << 64) | w[3]}
    st["has_uint32"], st["uinteger"] = w[4], w[5]
    rng.bit_generator.state = st


def generator_state_tensor(rng: np.random.Generator) -> torch.Tensor:
    """:func:`generator_state_array` as an int64 tensor (bit-for-bit), for state dicts."""
    return torch.from_numpy(generator_state_array(rng).view(np.int64).copy())


def set_generator_state_tensor(rng: np.random.Generator, t: torch.Tensor) -> None:
    """Restore :func:`generator_state_tensor`."""
    set_generator_state_array(rng, t.detach().cpu().numpy().astype(np.int64).view(np.uint64))
