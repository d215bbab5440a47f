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


class TableEnv:
    """Episode k of slot i lasts ``lengths[i][k % len(lengths[i])]`` steps and ends by a crash
    (``terminated``) when that length is odd, else by the time limit. NEXT_STEP autoreset as in
    gymnasium, except that the reset step is made *visible*: it pays reward 100 and speed 100,
    so any bookkeeping that fails to mask it shows. A real step pays 1 and drives at speed t.
    ``obs[:, 0, :3]`` = (slot, episode, step) of the observation; ``reset_slots`` starts the
    masked slots' next episodes at once (the guard's failsafe)."""

    def __init__(self, lengths):
        self.lengths = [list(map(int, ls)) for ls in lengths]
        self.num_envs = len(self.lengths)
        self.seeds = np.arange(self.num_envs, dtype=np.int64)

    def _len(self):
        return np.array([ls[k % len(ls)] for ls, k in zip(self.lengths, self.ep)])

    def _obs(self):
        obs = np.zeros((self.num_envs, 5, 4), np.float32)
        obs[:, 0, 0], obs[:, 0, 1], obs[:, 0, 2] = np.arange(self.num_envs), self.ep, self.t
        return obs

    def reset(self):
        self.ep = np.zeros(self.num_envs, int)
        self.t = np.zeros(self.num_envs, int)
        self.pending = np.zeros(self.num_envs, bool)
        return self._obs()

    def step(self, action):
        p = self.pending
        self.t = np.where(p, 0, self.t + 1)
        self.ep = self.ep + p
        ended = ~p & (self.t >= self._len())
        term = ended & (self._len() % 2 == 1)
        reward = np.where(p, 100.0, 1.0).astype(np.float32)
        speed = np.where(p, 100.0, self.t).astype(np.float32)
        self.pending = ended
        return self._obs(), reward, term, ended & ~term, {"crashed": term.copy(), "speed": speed}

    def reset_slots(self, mask):
        mask = np.asarray(mask, bool)
        self.ep, self.t = self.ep + mask, np.where(mask, 0, self.t)
        self.pending = self.pending & ~mask
        return self._obs()[mask]

    def close(self):
        pass
