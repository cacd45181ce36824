"""Experience replay (uniform, circular); sequence replay for recurrent agents comes later."""

from kerb.buffers.replay import ReplayBuffer

__all__ = ["ReplayBuffer"]
