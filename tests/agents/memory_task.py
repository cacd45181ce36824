"""A memory task for recurrent agents: a cue (+1 or -1) is shown at the first step of an
episode only; ``delay`` blank steps later the agent must answer with the action of the cue's
sign (action 1 for +1, 0 for -1): +1 for the right answer, -1 for the wrong one, 0 before.
A feed-forward agent sees the same observation at the answer step whatever the cue, so it
cannot do better than chance (expected reward 0); a recurrent one can reach +1.

The continuous version answers with a 1-D action a, rewarded -(a - cue)^2: without memory the
best answer is a = 0 (reward -1), remembering the cue gives 0."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

OBS_SPACE = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
ACTION_SPACE = gym.spaces.Discrete(2)
CONTINUOUS_ACTION_SPACE = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


class CueTask:
    """B independent episodes of ``delay + 1`` steps; observation [cue at t=0 else 0,
    1 at the answer step else 0]; tile answers, or 1-D actions when ``continuous``."""

    def __init__(self, num_envs: int, delay: int, seed: int, continuous: bool = False) -> None:
        self.b, self.delay, self.continuous = num_envs, delay, continuous
        self.rng = np.random.default_rng(seed)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.cue = self.rng.choice([-1.0, 1.0], size=num_envs)

    def obs(self) -> np.ndarray:
        o = np.zeros((self.b, 2), dtype=np.float32)
        o[:, 0] = np.where(self.t == 0, self.cue, 0.0)
        o[:, 1] = (self.t == self.delay).astype(np.float32)
        return o

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(reward, terminated, final observation, next observation) of one vector step."""
        answer = self.t == self.delay
        if self.continuous:
            score = -((actions[:, 0] - self.cue) ** 2)
        else:
            score = np.where((actions == 1) == (self.cue > 0), 1.0, -1.0)
        reward = np.where(answer, score, 0.0).astype(np.float32)
        self.t += 1
        final = self.obs()
        self.t[answer] = 0
        self.cue[answer] = self.rng.choice([-1.0, 1.0], size=int(answer.sum()))
        return reward, answer, final, self.obs()


def train_and_score(
    agent, steps: int, delay: int, seed: int = 0, continuous: bool = False
) -> float:
    """Train ``agent`` on :class:`CueTask` for ``steps`` vector steps; its mean greedy answer
    reward over 200 fresh episodes (tiles: +1 always right, 0 chance; continuous: 0 perfect,
    -1 the best constant answer)."""
    task = CueTask(agent.num_envs, delay, seed, continuous)
    agent.start_episodes(np.ones(agent.num_envs, dtype=np.bool_))
    obs = task.obs()
    for _ in range(steps):
        actions = agent.act(obs, explore=True)
        reward, term, final, nxt = task.step(actions)
        agent.observe(obs, actions, reward, final, term, np.zeros_like(term))
        agent.update()
        obs = nxt
    test = CueTask(agent.num_envs, delay, seed + 1000, continuous)
    agent.start_episodes(np.ones(agent.num_envs, dtype=np.bool_))
    obs, total, answers = test.obs(), 0.0, 0
    while answers < 200:
        actions = agent.act(obs, explore=False)
        reward, term, _final, obs = test.step(actions)
        agent.start_episodes(term)
        total += float(reward.sum())
        answers += int(term.sum())
    return total / answers
