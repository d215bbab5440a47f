"""Seeded episode collection over a ``VecEnv``, with per-episode records, guarded or not.

Slot i runs its episodes 0, 1, 2, ... in order from its own seed, and the collector keeps the
first ``episodes_per_slot`` of every slot (the bookkeeping is :class:`jaxguard.episodes.Book`'s).
The records are therefore a function of the slot seeds and the policy alone, not of timing or
of how many slots ran together.

A guarded policy (paper Figure 3) acts in A* = A ∪ {failsafe}: with ``failsafe=True``,
:data:`jaxguard.guard.FAILSAFE` ends the episode as a *stop* (not a crash) before that step, and
the slot goes on with its next episode. The vector env steps all slots together, so a stopping
slot takes one void step (its action ignored, its outcome discarded, like gymnasium's NEXT_STEP
reset step) and is then restarted by :meth:`jaxguard.envs.VecEnv.reset_slots` (a partial reset,
which both backends support), which starts the scene the slot would have met anyway. So episode
k of a slot is the same scene guarded or not, and a closed-loop guarded run can be compared
episode by episode with the unguarded one (``tests/test_guard.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from jaxguard import envs, episodes, seeds
from jaxguard import progress as progress_lib
from jaxguard.envs import FAILSAFE
from jaxguard.episodes import slot_quotas

# act(obs (N, 5, 4), t (N,) step index within the episode) -> action ids (N,)
ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

RECORD_FIELDS = ("slot", "seed", "episode", "crashed", "length", "mean_speed", "return")

# the action sent for a slot whose action the env ignores (it is stopping)
_IGNORED = envs.IDLE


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
    """The policy's greedy action (or a :class:`jaxguard.guard.GuardedPolicy`'s, in A*),
    jitted once."""
    import jax

    act = jax.jit(policy.act)
    return lambda obs, t: np.asarray(act(obs))


def run_episodes(
    env: envs.VecEnv,
    act: ActFn,
    episodes_per_slot: int | np.ndarray,
    *,
    failsafe: bool = False,
    progress: bool | str = False,
    keep_reset_obs: bool = True,
    keep_actions: bool = True,
) -> dict[str, np.ndarray]:
    """Run every slot of ``env`` for ``episodes_per_slot`` complete episodes (an int, or one
    count per slot ``(N,)``, each >= 1).

    Returns a dict of arrays with one row per episode, ordered by (slot, episode):
    ``slot, seed, episode, crashed, length, mean_speed, return`` and, if asked,
    ``reset_obs (E, *env.obs_shape)`` (each episode's first observation) and ``action_counts (E, 5)``.
    With ``failsafe``, ``act`` may return :data:`jaxguard.guard.FAILSAFE`: the episode then
    stops before that step (``length`` = the steps driven, ``stopped`` True, ``crashed``
    False) and the slot starts its next episode.
    """
    quota = np.asarray(episodes_per_slot, np.int64)
    if np.any(quota < 1):
        raise ValueError(f"episodes_per_slot must be >= 1, got {episodes_per_slot}")
    n = env.num_envs
    book = episodes.Book(n, quota)
    book.track("return").track("speed")
    book.track("action_counts", (envs.NUM_ACTIONS,), np.int64)
    book.track("reset_obs", env.obs_shape, np.float32)
    one_hot = np.eye(envs.NUM_ACTIONS, dtype=np.int64)
    ended_fields = {"stopped": False} if failsafe else {}
    obs = env.reset()
    book.put("reset_obs", obs, book.fresh)
    bar = _episode_bar(int(book.quota.sum()), progress)
    while not book.full:
        action = np.asarray(act(obs, book.t), np.int32)
        stop = np.zeros(n, bool)
        if failsafe:
            stop = book.live & (action == FAILSAFE)
            bar.update(len(book.end_now(stop, crashed=False, stopped=True)["slot"]))
            action = np.where(action == FAILSAFE, _IGNORED, action)
        obs, reward, term, trunc, info = env.step(action)
        if stop.any():
            # the failsafe's slots start their next episode (the step they just took is void)
            obs[stop] = env.reset_slots(stop)
        book.add("return", reward)
        book.add("speed", info["speed"])
        book.add("action_counts", one_hot[action])
        rows = book.end_step(term | trunc, crashed=info["crashed"], **ended_fields)
        book.put("reset_obs", obs, book.fresh)
        bar.update(len(rows["slot"]))
    bar.close()
    rec = book.records()
    out = {"slot": rec["slot"], "seed": env.seeds[rec["slot"]], "episode": rec["episode"],
           "crashed": rec["crashed"], "length": rec["length"],
           "mean_speed": _per_step(rec["speed"], rec["length"]), "return": rec["return"]}
    if failsafe:
        out["stopped"] = rec["stopped"]
    if keep_reset_obs:
        out["reset_obs"] = rec["reset_obs"]
    if keep_actions:
        out["action_counts"] = rec["action_counts"]
    return out


def _per_step(total: np.ndarray, length: np.ndarray) -> np.ndarray:
    """An episode total per step (NaN for an episode the failsafe stopped before its first)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(length > 0, total / length, np.nan)


def _episode_bar(total: int, show: bool | str):
    """A progress bar over episodes; ``show`` is a bool or the bar's label."""
    return progress_lib.bar(total, desc=show if isinstance(show, str) else "episodes",
                            unit="ep", enabled=bool(show))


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
        raise ValueError(f"unknown baseline policy {name!r}: expected one of "
                         f"{', '.join(BASELINES)}")
    return constant_policy(envs.ACTIONS.index(name.upper()))


def make_actor(spec: str, seed: int = 0) -> tuple[ActFn, str]:
    """``(act_fn, label)`` for a policy checkpoint path, ``"shipped"`` or a baseline name
    (:data:`BASELINES`; ``seed`` seeds the random one)."""
    if spec in BASELINES:
        return baseline_policy(spec, seed), spec
    from jaxguard.policy import load_policy

    try:
        policy = load_policy(spec)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{e}; the other choices: 'shipped', 'robust', "
                                f"{', '.join(BASELINES)}") from None
    return greedy_policy(policy), spec


def stream_episodes(
    backend: str,
    act: ActFn,
    episodes: int,
    *,
    seed: int,
    slots: int | None = None,
    workers: int | None = None,
    progress: bool | str = False,
    scenario: envs.Scenario = envs.PAPER_SCENARIO,
) -> dict[str, np.ndarray]:
    """The first ``episodes`` episodes of a seed stream of width W (``slots``, default
    :data:`jaxguard.seeds.WIDTH`) whose first slot seed is ``seed``: slot j is seeded
    ``seed + j`` and keeps its first ``episodes // W + (j < episodes % W)`` episodes, exactly
    as :func:`jaxguard.attacked_rollouts.run_conditions` lays out a condition, so the two give
    the same scenes (only the ``min(W, episodes)`` slots that keep one run)."""
    envs.check_backend(backend)
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    slots = seeds.WIDTH if slots is None else int(slots)
    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    quota = slot_quotas(int(episodes), slots)[:min(slots, int(episodes))]
    with envs.make_vec_env(backend, len(quota), seed, workers=workers,
                           scenario=scenario) as env:
        return run_episodes(env, act, quota, progress=progress)


def collect(
    backend: str,
    act: ActFn,
    episodes: int,
    *,
    seed: int = 0,
    num_envs: int | None = None,
    workers: int | None = None,
    progress: bool | str = False,
    scenario: envs.Scenario = envs.PAPER_SCENARIO,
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
    with envs.make_vec_env(backend, slots, seed, workers=workers, scenario=scenario) as env:
        return run_episodes(env, act, per, progress=progress)
