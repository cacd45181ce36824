"""The recurrent state a recurrent agent acts with: one row per sub-environment.

DRQN/DARQN and the recurrent DDAC keep it the same way. ``start_episodes`` (after a reset) and
``mark_done`` (an episode ended in ``observe``) flag sub-environments; the next
:meth:`RecurrentActing.begin_step` zeroes their rows through
:func:`kerb.nets.recurrent.reset_where` (the one place that resets) and keeps the state fed to
the network (``state_in``, what stored-state sequence replay stores); ``state`` is the state
after the step. A batch of another size (evaluation acts on batches of one) starts afresh.
A glimpse core's state ends with the location it chose, so stored states replay where the actor
looked (:func:`chosen_locations`).

``state`` lives on the network's device (``initial_state`` puts it there); ``state_in`` and
``starts`` are host arrays, and :meth:`RecurrentActing.state_dict` holds CPU tensors.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch

from kerb.agents import common
from kerb.nets.recurrent import reset_where

KEYS = ("acting/state", "acting/state_in", "acting/starts")
"""Entries of :meth:`RecurrentActing.state_dict` (part of an agent's checkpoint)."""

ATTENTION_KEYS = ("attention", "location")
"""Per-step core outputs a recurrent agent keeps in ``last_attention`` for drawing: soft
attention weights (B, N) over the feature map positions, or the glimpse location (B, 2) in
[-1, 1]."""


def chosen_locations(states: torch.Tensor) -> torch.Tensor:
    """The glimpse locations (T, N, 2) an actor chose at each step of a replayed window: the
    location part (last two values) of the next step's stored state; the last step, whose
    successor is not in the window, keeps the previous location."""
    loc = states[..., -2:]
    return torch.cat([loc[1:], loc[-1:]], dim=0)


class RecurrentActing:
    """Acting state (B, ``state_size``) of B sub-environments (see the module docstring)."""

    def __init__(
        self, initial_state: Callable[[int], torch.Tensor], state_size: int, batch: int
    ) -> None:
        self._initial = initial_state
        self.state_size = int(state_size)
        self.reset(batch)

    def reset(self, batch: int) -> None:
        """Fresh rows for ``batch`` sub-environments, all starting an episode."""
        self.state = self._initial(batch)
        self.state_in = np.zeros((batch, self.state_size), dtype=np.float32)
        self.starts = np.ones(batch, dtype=np.bool_)

    @property
    def batch(self) -> int:
        return int(self.starts.shape[0])

    def start_episodes(self, starts: np.ndarray) -> None:
        """The marked sub-environments (B,) bool start from the zero state at the next step."""
        starts = np.asarray(starts, dtype=np.bool_).reshape(-1)
        if starts.shape[0] != self.batch:
            self.reset(starts.shape[0])
        self.starts |= starts

    def mark_done(self, terminated: np.ndarray, truncated: np.ndarray) -> None:
        """Sub-environments whose episode ended start from the zero state at the next step."""
        self.starts |= np.logical_or(terminated, truncated)

    def begin_step(self, batch: int) -> torch.Tensor:
        """The state (B, S) to feed with the next observations: the carried state, zero where
        an episode starts; kept as ``state_in``. Set ``state`` to the network's next state."""
        if batch != self.batch:
            self.reset(batch)
        with torch.no_grad():
            state_in = reset_where(self.state, torch.from_numpy(self.starts.copy()))
        self.state_in = state_in.cpu().numpy()
        self.starts[:] = False
        return state_in

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "acting/state": self.state.detach().to("cpu", copy=True),
            "acting/state_in": torch.from_numpy(self.state_in.copy()),
            "acting/starts": torch.from_numpy(self.starts.copy()),
        }

    def check_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """ValueError naming a missing entry or a wrong shape (nothing is changed)."""
        common.require_keys(state, KEYS)
        if state["acting/starts"].ndim != 1:
            raise ValueError(
                f"state entry 'acting/starts' has shape {tuple(state['acting/starts'].shape)}, "
                "need (B,)"
            )
        batch = int(state["acting/starts"].shape[0])
        common.check_entry_shape(state, "acting/state", (batch, self.state_size))
        common.check_entry_shape(state, "acting/state_in", (batch, self.state_size))

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict` (checked first by :meth:`check_state_dict`)."""
        self.check_state_dict(state)
        self.state = state["acting/state"].float().to(self.state.device, copy=True)
        self.state_in = state["acting/state_in"].numpy().astype(np.float32)
        self.starts = state["acting/starts"].numpy().astype(np.bool_)
