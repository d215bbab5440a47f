"""Seeded episode collection over a ``VecEnv``, with per-episode records.

Slot i runs its episodes 0, 1, 2, ... in order from its own seed, and the collector keeps the
first ``episodes_per_slot`` of every slot. The records are therefore a function of the slot
seeds and the policy alone, not of timing or of how many slots ran together.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tqdm.auto import tqdm

from jaxguard import envs

# act(obs (N, 5, 4), t (N,) step index within the episode) -> action ids (N,)
ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

RECORD_FIELDS = ("slot", "seed", "episode", "crashed", "length", "mean_speed", "return")


def constant_policy(action: int) -> ActFn:
    """Always the same action (e.g. ``envs.SLOWER``)."""
    if not 0 <= int(action) < envs.NUM_ACTIONS:
        raise ValueError(f"action must lie in [0, {envs.NUM_ACTIONS}), got {action}")
    return lambda obs, t: np.full(obs.shape[0], int(action), np.int32)


def random_policy(seed: int) -> ActFn:
    """Uniformly random actions from a seeded generator."""
    rng = np.random.default_rng(seed)
    return lambda obs, t: rng.integers(0, envs.NUM_ACTIONS, obs.shape[0]).astype(np.int32)


def greedy_policy(policy) -> ActFn:
    """The policy's greedy action, jitted once."""
    import jax

    act = jax.jit(policy.act)
    return lambda obs, t: np.asarray(act(obs))


def run_episodes(
    env: envs.VecEnv,
    act: ActFn,
    episodes_per_slot: int,
    *,
    progress: bool | str = False,
    keep_reset_obs: bool = True,
    keep_actions: bool = True,
) -> dict[str, np.ndarray]:
    """Run every slot of ``env`` for ``episodes_per_slot`` complete episodes.

    Returns a dict of arrays with one row per episode, ordered by (slot, episode):
    ``slot, seed, episode, crashed, length, mean_speed, return`` and, if asked,
    ``reset_obs (E, 5, 4)`` (each episode's first observation) and ``action_counts (E, 5)``.
    """
    if int(episodes_per_slot) < 1:
        raise ValueError(f"episodes_per_slot must be >= 1, got {episodes_per_slot}")
    n, quota = env.num_envs, int(episodes_per_slot)
    total = n * quota
    obs = env.reset()
    t = np.zeros(n, np.int64)
    ep_ret = np.zeros(n)
    ep_speed = np.zeros(n)
    ep_counts = np.zeros((n, envs.NUM_ACTIONS), np.int64)
    ep_reset = obs.copy()
    done_count = np.zeros(n, np.int64)
    resetting = np.zeros(n, bool)  # this step is the NEXT_STEP reset: its action is ignored
    rows: list[tuple] = []
    resets, counts = [], []
    bar = tqdm(total=total, desc=progress if isinstance(progress, str) else "episodes",
               disable=not progress, unit="ep", leave=False)
    while done_count.min() < quota:
        action = np.asarray(act(obs, t), np.int32)
        obs, reward, term, trunc, info = env.step(action)
        live = ~resetting
        # Episode accumulators for the step that really happened.
        ep_ret[live] += reward[live]
        ep_speed[live] += info["speed"][live]
        ep_counts[live, action[live]] += 1
        t[live] += 1
        ended = live & (term | trunc)
        for i in np.flatnonzero(ended):
            if done_count[i] < quota:
                rows.append((i, env.seeds[i], done_count[i], bool(info["crashed"][i] or term[i]),
                             t[i], ep_speed[i] / t[i], ep_ret[i]))
                resets.append(ep_reset[i].copy())
                counts.append(ep_counts[i].copy())
                bar.update(1)
            done_count[i] += 1
        # Slots that were resetting now hold a fresh episode's first observation.
        ep_reset[resetting] = obs[resetting]
        t[resetting] = 0
        ep_ret[resetting] = 0.0
        ep_speed[resetting] = 0.0
        ep_counts[resetting] = 0
        resetting = ended
    bar.close()
    order = np.lexsort((np.array([r[2] for r in rows]), np.array([r[0] for r in rows])))
    cols = list(zip(*rows))
    out = {
        "slot": np.asarray(cols[0], np.int64)[order],
        "seed": np.asarray(cols[1], np.int64)[order],
        "episode": np.asarray(cols[2], np.int64)[order],
        "crashed": np.asarray(cols[3], bool)[order],
        "length": np.asarray(cols[4], np.int64)[order],
        "mean_speed": np.asarray(cols[5], np.float64)[order],
        "return": np.asarray(cols[6], np.float64)[order],
    }
    if keep_reset_obs:
        out["reset_obs"] = np.stack(resets)[order]
    if keep_actions:
        out["action_counts"] = np.stack(counts)[order]
    return out


def summarize(records: dict[str, np.ndarray]) -> dict[str, float]:
    """Crash rate (Wilson 95 %), mean speed, length and return (mean ± 95 % normal interval)."""
    from jaxguard import metrics

    e = len(records["crashed"])
    crashes = int(records["crashed"].sum())
    out = {
        "episodes": e,
        "crashes": crashes,
        "crash_rate": crashes / e,
        "crash_rate_ci95": list(metrics.wilson_interval(crashes, e)),
    }
    for key in ("mean_speed", "length", "return"):
        m, lo, hi = metrics.mean_ci(records[key])
        out[key] = m
        out[f"{key}_ci95"] = [lo, hi]
    if "action_counts" in records:
        c = records["action_counts"].sum(0)
        out["action_hist"] = {a: float(c[j] / max(c.sum(), 1)) for j, a in enumerate(envs.ACTIONS)}
    return out


BASELINES = ("slower", "idle", "faster", "random")


def baseline_policy(name: str, seed: int = 0) -> ActFn:
    """A reference policy by name: always SLOWER / IDLE / FASTER, or uniformly random."""
    if name == "random":
        return random_policy(seed)
    if name not in BASELINES:
        raise ValueError(f"unknown baseline policy {name!r}: expected one of {', '.join(BASELINES)}")
    return constant_policy(envs.ACTIONS.index(name.upper()))


def collect(
    backend: str,
    act: ActFn,
    episodes: int,
    *,
    seed: int = 0,
    num_envs: int | None = None,
    workers: int | None = None,
    progress: bool | str = False,
) -> dict[str, np.ndarray]:
    """At least ``episodes`` seeded episodes on ``backend``: slots seeded ``seed, seed+1, ...``
    each run ``ceil(episodes / slots)`` episodes (so the count may round up a little)."""
    envs.check_backend(backend)
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if num_envs is None:
        num_envs = 64 if backend == "envpool" else 8
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    per = -(-int(episodes) // int(num_envs))
    slots = -(-int(episodes) // per)
    with envs.make_vec_env(backend, slots, seed, workers=workers) as env:
        return run_episodes(env, act, per, progress=progress)
