"""Probe environments with known values (Andy Jones' RL debugging list, as in rejax's tests).

Each has the ``VecEnv`` interface and gymnasium's NEXT_STEP autoreset: the step after an
episode ends ignores the action and returns the next episode's first observation, reward 0.
"""

from __future__ import annotations

import numpy as np


class ProbeEnv:
    """``obs_fn(rng, n) -> (n, 5, 4)``; ``reward_fn(obs, action, t) -> (n,)``; episodes of
    ``horizon`` steps that end by ``terminated`` (if ``terminate``) or ``truncated``."""

    def __init__(self, num_envs, obs_fn, reward_fn, horizon=1, terminate=True, seed=0):
        self.num_envs = num_envs
        self.obs_fn, self.reward_fn = obs_fn, reward_fn
        self.horizon, self.terminate = horizon, terminate
        self.rng = np.random.default_rng(seed)
        self.seeds = np.arange(num_envs)

    def reset(self):
        self.t = np.zeros(self.num_envs, int)
        self.pending = np.zeros(self.num_envs, bool)
        self.obs = self.obs_fn(self.rng, self.num_envs, self.t)
        return self.obs.copy()

    def step(self, action):
        n = self.num_envs
        reward = self.reward_fn(self.obs, np.asarray(action), self.t).astype(np.float32)
        self.t = self.t + 1
        ended = self.t >= self.horizon
        term = ended & self.terminate
        trunc = ended & (not self.terminate)
        nxt = self.obs_fn(self.rng, n, np.where(ended, self.t - 1, self.t))
        # NEXT_STEP reset: slots that ended last step now start anew.
        fresh = self.obs_fn(self.rng, n, np.zeros(n, int))
        p = self.pending
        reward[p], term[p], trunc[p] = 0.0, False, False
        self.t[p] = 0
        nxt[p] = fresh[p]
        self.pending = (term | trunc) & ~p
        self.obs = nxt
        info = {"crashed": term.copy(), "speed": np.zeros(n, np.float32)}
        return nxt.copy(), reward, term, trunc, info

    def close(self):
        pass


def zeros_obs(rng, n, t):
    return np.zeros((n, 5, 4), np.float32)


def sign_obs(rng, n, t):
    obs = np.zeros((n, 5, 4), np.float32)
    obs[:, 0, 0] = rng.choice([-1.0, 1.0], n)
    return obs


def step_obs(rng, n, t):
    """obs[0, 0] = 1 on the first step of an episode, -1 on the second."""
    obs = np.zeros((n, 5, 4), np.float32)
    obs[:, 0, 0] = np.where(np.asarray(t) == 0, 1.0, -1.0)
    return obs
