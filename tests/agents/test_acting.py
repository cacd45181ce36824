"""The recurrent acting state: resets where episodes start, resizes, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kerb.agents.acting import RecurrentActing, chosen_locations


def make(batch: int = 3) -> RecurrentActing:
    return RecurrentActing(lambda b: torch.zeros(b, 2), 2, batch)


def test_begin_step_zeroes_exactly_the_rows_that_start_an_episode() -> None:
    acting = make()
    assert acting.starts.all()
    acting.begin_step(3)
    assert not acting.starts.any()
    acting.state = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    acting.mark_done(np.array([False, True, False]), np.array([False, False, True]))
    state_in = acting.begin_step(3)
    np.testing.assert_array_equal(state_in.numpy(), [[1, 2], [0, 0], [0, 0]])
    np.testing.assert_array_equal(acting.state_in, state_in.numpy())
    acting.state = torch.ones(3, 2)
    acting.start_episodes(np.array([True, False, False]))
    np.testing.assert_array_equal(acting.begin_step(3).numpy(), [[0, 0], [1, 1], [1, 1]])


def test_another_batch_size_starts_afresh() -> None:
    acting = make()
    acting.state = torch.ones(3, 2)
    acting.start_episodes(np.ones(1, dtype=bool))
    assert acting.batch == 1 and acting.begin_step(1).abs().sum() == 0
    assert acting.begin_step(4).shape == (4, 2) and acting.batch == 4


def test_state_dict_round_trip_and_named_errors() -> None:
    acting = make()
    acting.begin_step(3)
    acting.state = torch.arange(6.0).reshape(3, 2)
    acting.mark_done(np.array([True, False, False]), np.zeros(3, dtype=bool))
    other = make(1)
    other.load_state_dict(acting.state_dict())
    assert other.batch == 3 and other.starts.tolist() == [True, False, False]
    torch.testing.assert_close(other.state, acting.state)
    bad = {**acting.state_dict(), "acting/state": torch.zeros(3, 5)}
    with pytest.raises(ValueError, match="acting/state"):
        other.load_state_dict(bad)
    with pytest.raises(ValueError, match="acting/starts"):
        other.load_state_dict(
            {k: v for k, v in acting.state_dict().items() if k != "acting/starts"}
        )


def test_chosen_locations_are_the_next_steps_stored_locations() -> None:
    # Stored states (T=3, N=1, S=4): [h, loc_x, loc_y]; the location chosen at step t is in the
    # state stored with step t + 1, the last step keeps the one before.
    states = torch.tensor([[[9.0, 9.0, 0.1, 0.2]], [[9.0, 9.0, 0.3, 0.4]], [[9.0, 9.0, 0.5, 0.6]]])
    expected = torch.tensor([[[0.3, 0.4]], [[0.5, 0.6]], [[0.5, 0.6]]])
    torch.testing.assert_close(chosen_locations(states), expected)
