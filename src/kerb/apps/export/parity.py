"""The parity check of an export: onnxruntime against PyTorch on the real observations of a
seeded rollout of the run's env."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kerb.apps.export.graph import (
    ExportablePolicy,
    ExportError,
    PolicySignature,
    _run_ort,
    _run_torch,
)

PARITY_ATOL = 1e-5
"""Absolute part of the largest accepted |onnxruntime - PyTorch| of the parity check."""
PARITY_RTOL = 1e-6
"""Relative part of the parity tolerance: an output may differ by ``atol + rtol * max|output|``
(float32 rounding grows with the magnitude: Q-values of a trained DQN are in the tens)."""


class ParityError(ExportError):
    """onnxruntime's outputs differ from PyTorch's by more than the tolerance."""


# --- observations ---------------------------------------------------------------------------


@dataclass
class Rollout:
    """Observations (T, B, ...) and episode starts (T, B) of a seeded rollout."""

    obs: np.ndarray
    starts: np.ndarray


def rollout_observations(
    policy: ExportablePolicy,
    sig: PolicySignature,
    env_id: str,
    env_options: dict[str, Any],
    *,
    table: np.ndarray | None = None,
    steps: int = 12,
    batch: int = 8,
    seed: int = 0,
    noise: float = 0.3,
) -> Rollout:
    """``steps`` observations of ``batch`` sub-environments of ``env_id`` reset with ``seed``,
    driven by ``policy`` (through the tile ``table`` for a discrete policy) with seeded
    exploration: Gaussian noise of ``noise`` half-ranges on continuous actions, a uniform
    random tile with probability ``noise`` on discrete ones. Half-way, every other
    sub-environment is reset (a new episode starts there)."""
    import kerb

    rng = np.random.default_rng(seed)
    # Observations of one track (a batch of a few needs no tracks driven at once).
    env = kerb.make_vec(env_id, batch, **{**env_options, "tracks_at_once": 1})
    try:
        space = env.single_action_space
        low = np.asarray(space.low, dtype=np.float32)
        high = np.asarray(space.high, dtype=np.float32)
        obs, _ = env.reset(seed=seed)
        state = np.zeros((batch, sig.state_size), np.float32)
        starts = np.ones(batch, dtype=bool)
        all_obs, all_starts = [], []
        for _ in range(steps):
            all_obs.append(np.array(obs, dtype=sig.obs_dtype, copy=True))
            all_starts.append(starts.copy())
            inputs = [obs]
            if sig.recurrent:
                state[starts] = 0.0
                inputs.append(state)
            outs = _run_torch(policy, sig, inputs)
            if sig.recurrent:
                state = outs[-1].astype(np.float32)
            if sig.discrete:
                assert table is not None
                tiles = outs[1].astype(np.int64)
                explore = rng.random(batch) < noise
                tiles = np.where(explore, rng.integers(0, len(table), batch), tiles)
                action = table[tiles]
            else:
                half = (high - low) / 2.0
                action = outs[0] + noise * half * rng.standard_normal(outs[0].shape)
                action = np.clip(action, low, high).astype(np.float32)
            obs, _, terminated, truncated, _ = env.step(action)
            starts = np.asarray(terminated) | np.asarray(truncated)
            if len(all_obs) == steps // 2:
                # Start new episodes in every other sub-environment half-way: the recurrent
                # check then also covers the zero state at an episode start.
                mask = np.arange(batch) % 2 == 1
                obs, _ = env.reset(options={"reset_mask": mask})
                starts = starts | mask
    finally:
        env.close()
    return Rollout(np.stack(all_obs), np.stack(all_starts))


def _step_outputs(run: Any, sig: PolicySignature, rollout: Rollout) -> list[list[np.ndarray]]:
    """The outputs of ``run(inputs)`` at every step of ``rollout``, a recurrent policy reading
    its own previous ``next_state`` (zeroed where an episode starts)."""
    steps, batch = rollout.starts.shape
    state = np.zeros((batch, sig.state_size), np.float32)
    per_step = []
    for t in range(steps):
        inputs = [rollout.obs[t]]
        if sig.recurrent:
            state = np.where(rollout.starts[t][:, None], 0.0, state).astype(np.float32)
            inputs.append(state)
        outs = run(inputs)
        if sig.recurrent:
            state = np.asarray(outs[-1], dtype=np.float32)
        per_step.append(outs)
    return per_step


# --- checks ---------------------------------------------------------------------------------


def check_parity(
    policy: ExportablePolicy,
    session: Any,
    sig: PolicySignature,
    rollout: Rollout,
    atol: float = PARITY_ATOL,
) -> dict[str, Any]:
    """Max abs difference between onnxruntime and PyTorch over every output, step and
    sub-environment of ``rollout`` (each recurrent side fed back its own ``next_state``), and
    over batches of one; ParityError when an output differs by more than ``atol + rtol *``
    its largest magnitude (:data:`PARITY_RTOL`)."""
    ref = _step_outputs(lambda x: _run_torch(policy, sig, x), sig, rollout)
    got = _step_outputs(lambda x: _run_ort(session, sig, x), sig, rollout)
    # Batches of one (the deployed case) from the first observation.
    first = [rollout.obs[0][:1]]
    if sig.recurrent:
        first.append(np.zeros((1, sig.state_size), np.float32))
    ref.append(_run_torch(policy, sig, first))
    got.append(_run_ort(session, sig, first))
    diffs = {name: 0.0 for name in sig.output_names if name != "action" or not sig.discrete}
    scales = dict.fromkeys(diffs, 0.0)
    mismatched = untied = 0
    for r_step, g_step in zip(ref, got, strict=True):
        for name, r, g in zip(sig.output_names, r_step, g_step, strict=True):
            if r.shape != g.shape:
                raise ParityError(f"output {name}: onnxruntime shape {g.shape}, torch {r.shape}")
            if name == "action" and sig.discrete:
                # A different greedy tile is only a tie within tolerance, never a real difference.
                rows = np.flatnonzero(r != g)
                q = r_step[0]
                tol = 2 * (atol + PARITY_RTOL * float(np.max(np.abs(q), initial=0.0)))
                mismatched += rows.size
                untied += int(np.sum(q[rows, g[rows]] < q[rows].max(axis=-1) - tol))
            else:
                diffs[name] = max(diffs[name], float(np.max(np.abs(r - g), initial=0.0)))
                scales[name] = max(scales[name], float(np.max(np.abs(r), initial=0.0)))
    tols = {name: atol + PARITY_RTOL * scales[name] for name in diffs}
    max_diff = max(diffs.values())
    steps, batch = rollout.starts.shape
    result = {
        "max_abs_diff": max_diff,
        "max_abs_diff_per_output": diffs,
        "atol": atol,
        "rtol": PARITY_RTOL,
        "tolerance_per_output": tols,
        "steps": int(steps),
        "batch": int(batch),
        "episode_starts": int(rollout.starts[1:].sum()),
    }
    if sig.discrete:
        result["action_mismatches"] = mismatched
    if any(not diffs[name] <= tols[name] for name in diffs) or untied:
        limits = {name: float(f"{tols[name]:.3g}") for name in diffs}
        raise ParityError(
            f"onnxruntime and PyTorch differ by {max_diff:.3g} (max abs; per output {diffs}; "
            f"{untied} greedy tile(s) differ without a tie), more than the tolerance "
            f"{atol:g} + {PARITY_RTOL:g} x max|output| ({limits})"
        )
    return result
