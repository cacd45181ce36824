"""Experience replay: uniform transitions (ReplayBuffer) and windows of consecutive steps for
recurrent agents (SequenceReplay)."""

from kerb.buffers.replay import ReplayBuffer
from kerb.buffers.sequence import SequenceReplay

__all__ = ["ReplayBuffer", "SequenceReplay"]
