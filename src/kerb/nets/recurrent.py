"""Recurrent cores: the temporal aggregation stage of the pipeline (LSTM, GRU).

Every core, recurrent or attention-based (:mod:`kerb.nets.attention`), follows one contract so
the agents can swap them by config:

- ``forward(x, state, starts) -> (y, state, info)`` with ``x`` a time-major sequence
  (T, B, ...), ``state`` one tensor (B, ``state_size``), ``starts`` (T, B) bool marking the
  steps that begin an episode, ``y`` (T, B, ``out_dim``), the final state (B, ``state_size``)
  and ``info`` a dict of per-step tensors (T, B, ...) (attention weights, glimpse locations,
  log-probabilities; empty for plain cores). ``info["states"]`` (T, B, ``state_size``) holds the
  state after every step.
- ``initial_state(batch_size)``: the zero state (B, ``state_size``).
- The state is reset to zero at every step where ``starts`` is true, before that step's input is
  read. :func:`reset_where` is the one place that does it.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn


def reset_where(state: torch.Tensor, starts: torch.Tensor | None) -> torch.Tensor:
    """``state`` (B, S) with the rows where ``starts`` (B,) is true set to zero (the initial
    state of a new episode); differentiable through the rows kept. ``starts`` None: no row
    starts an episode (one decision from a state the caller carries, as an exported policy
    takes it), ``state`` itself."""
    if starts is None:
        return state
    keep = (~starts.bool()).to(device=state.device, dtype=state.dtype).unsqueeze(-1)
    return state * keep


CORE_KINDS: tuple[str, ...] = ("lstm", "gru")
"""Cell types of :class:`RecurrentCore`."""


class RecurrentCore(nn.Module):
    """An LSTM or GRU cell stepped over a time-major sequence (T, B, ``in_dim``) under the
    contract above; agents act with T = 1. The state is [h, c] (B, 2 * ``hidden``) for the LSTM
    and h (B, ``hidden``) for the GRU; the output at each step is h (``out_dim = hidden``)."""

    def __init__(self, in_dim: int, hidden: int = 128, kind: str = "lstm") -> None:
        super().__init__()
        if kind not in CORE_KINDS:
            raise ValueError(
                f"unknown recurrent core {kind!r}; choose one of {', '.join(CORE_KINDS)}"
            )
        if in_dim < 1 or hidden < 1:
            raise ValueError(f"in_dim and hidden must be positive, got {in_dim} and {hidden}")
        self.kind = kind
        self.in_dim = int(in_dim)
        self.hidden = int(hidden)
        self.out_dim = self.hidden
        self.state_size = 2 * self.hidden if kind == "lstm" else self.hidden
        cell = nn.LSTMCell if kind == "lstm" else nn.GRUCell
        self.cell: nn.LSTMCell | nn.GRUCell = cell(self.in_dim, self.hidden)

    def initial_state(
        self, batch_size: int, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """The zero state (B, ``state_size``), on the parameters' device unless ``device``."""
        if device is None:
            device = self.cell.weight_ih.device
        return torch.zeros(batch_size, self.state_size, device=device)

    def _check(self, x: torch.Tensor, state: torch.Tensor, starts: torch.Tensor | None) -> None:
        """ValueError unless x (T, B, in_dim), state (B, state_size) and starts (T, B) agree."""
        if x.ndim != 3 or x.shape[2] != self.in_dim:
            raise ValueError(f"RecurrentCore expects x (T, B, {self.in_dim}), got {tuple(x.shape)}")
        t, b = x.shape[0], x.shape[1]
        if tuple(state.shape) != (b, self.state_size):
            raise ValueError(
                f"RecurrentCore expects state ({b}, {self.state_size}), got {tuple(state.shape)}"
            )
        if starts is not None and tuple(starts.shape) != (t, b):
            raise ValueError(f"RecurrentCore expects starts ({t}, {b}), got {tuple(starts.shape)}")

    def forward(
        self, x: torch.Tensor, state: torch.Tensor, starts: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Outputs (T, B, hidden), the final state (B, state_size) and
        ``{"states": (T, B, state_size)}`` of x (T, B, in_dim) from ``state`` (B, state_size),
        resetting the state where ``starts`` (T, B) is true before that step (None: nowhere)."""
        self._check(x, state, starts)
        x = x.float()
        state = state.to(x.dtype)
        starts = None if starts is None else starts.to(x.device)
        outputs: list[torch.Tensor] = []
        states: list[torch.Tensor] = []
        for t in range(x.shape[0]):
            state = reset_where(state, None if starts is None else starts[t])
            if self.kind == "lstm":
                h, c = self.cell(x[t], (state[:, : self.hidden], state[:, self.hidden :]))
                state = torch.cat([h, c], dim=-1)
            else:
                h = self.cell(x[t], state)
                state = h
            outputs.append(h)
            states.append(state)
        return torch.stack(outputs), state, {"states": torch.stack(states)}


class SequenceEncoder(nn.Module):
    """A feed-forward encoder (B, ...) -> (B, F) applied to a time-major batch (T, B, ...) or to
    a dict of such tensors by flattening T * B: gives (T, B, F), ``out_dim = encoder.out_dim``."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.out_dim = int(encoder.out_dim)

    def forward(self, x: torch.Tensor | Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Features (T, B, F) of ``x`` (T, B, ...) or {key: (T, B, ...)}."""
        values = list(x.values()) if isinstance(x, Mapping) else [x]
        if not values or any(v.ndim < 2 for v in values):
            raise ValueError("SequenceEncoder expects time-major tensors (T, B, ...)")
        t, b = values[0].shape[:2]
        if any(tuple(v.shape[:2]) != (t, b) for v in values):
            shapes = {k: tuple(v.shape) for k, v in x.items()} if isinstance(x, Mapping) else {}
            raise ValueError(f"SequenceEncoder needs one (T, B) for every key, got {shapes}")
        if isinstance(x, Mapping):
            flat: torch.Tensor | dict[str, torch.Tensor] = {
                k: v.reshape(t * b, *v.shape[2:]) for k, v in x.items()
            }
        else:
            flat = x.reshape(t * b, *x.shape[2:])
        y = self.encoder(flat)
        return y.reshape(t, b, *y.shape[1:])
