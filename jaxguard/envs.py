"""Driving environments: one vector-env interface over two simulator backends.

* ``highway-env`` (the reference): ``gym.make("highway-fast-v0", config=HIGHWAY_CONFIG)`` stepped
  through gymnasium's Sync or Async vector env (one worker process per core).
* ``envpool`` (fast): envpool's C++ port ``HighwayFast-v0``; its leading ``presence`` column is
  dropped so that both backends give the same (N, 5, 4) float32 layout and the same action ids.

Both follow gymnasium 1.x's NEXT_STEP autoreset: the step after an episode ends ignores the
action and returns the first observation of the next episode (reward 0, not done). Callers mask
that step (see ``jaxguard.episodes``). Each slot i is seeded once with ``seeds[i]`` and its RNG
stream then carries on, so episode k of slot i is a function of (seeds[i], k) alone, on either
backend, whatever the number of slots: the same seeds give the same episodes. The scene of
episode k does not depend on what happened in episodes 0..k-1 either (their actions, their
lengths, or whether :meth:`VecEnv.reset_slots` cut one short), which ``tests/test_envs.py``
checks: conditions that drive differently still meet the same scenes.

A :class:`Scenario` is what a run drives in: a highway-env id and the config handed to
``gym.make`` (the paper's highway-fast by default). :func:`scenario` builds one for another id
(``--env-id``: highway-v0, merge-v0, roundabout-v0, ...), gives it the observation the policy
was trained for, and refuses, by name and before any work, what jaxguard's agents cannot drive:
another observation than the policy's, an action space other than the five meta-actions,
several controlled vehicles. envpool runs only the scenarios it has ported.
"""

from __future__ import annotations

import copy
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

BACKENDS = ("highway-env", "envpool")
ENV_ID = "highway-fast-v0"
ENVPOOL_ID = "HighwayFast-v0"
MAX_STEPS = 40
PAPER_EPISODES = 1000
"""Episodes per evaluated condition in the paper's protocol (its crash rates: crashed / 1000)."""
OBS_SHAPE = (5, 4)
ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
NUM_ACTIONS = len(ACTIONS)
# The guard's failsafe (pull over), the action the guarded agent adds to A. It lives here, with
# the other action ids, so that code which only steps envs (simulator workers, rollouts) never
# imports the guard and, through it, JAX.
FAILSAFE = NUM_ACTIONS

# The paper's observation (docs/protocol.md): Kinematics x, y, vx, vy of 5 vehicles, normalised,
# relative.
HIGHWAY_CONFIG: dict[str, Any] = {
    "observation": {
        "type": "Kinematics",
        "features": ["x", "y", "vx", "vy"],
        "vehicles_count": 5,
        "normalize": True,
        "absolute": False,
    },
    "action": {"type": "DiscreteMetaAction"},
    "duration": MAX_STEPS,
}


def env_config() -> dict[str, Any]:
    """The training env as ``{"id", "config"}``: enough to rebuild it with ``gym.make``."""
    return {"id": ENV_ID, "config": copy.deepcopy(HIGHWAY_CONFIG)}


# --------------------------------------------------------------------------- scenarios

# highway-env's Kinematics observation: its constructor's defaults (highway_env 1.x,
# KinematicObservation.__init__), so that two observation configs compare by what they do,
# not by which keys they spell out.
KINEMATICS_DEFAULTS: dict[str, Any] = {
    "features": ["presence", "x", "y", "vx", "vy"], "vehicles_count": 5,
    "features_range": None, "absolute": False, "order": "sorted", "normalize": True,
    "clip": True, "see_behind": False, "observe_intentions": False, "include_obstacles": True}
# Scenarios whose env sets no time limit (merge-v0, two-way-v0 end only on a crash or at the
# end of the road) are cut at this many seconds, so that every episode fits the records'
# fixed length (a stopped car would otherwise drive forever).
DEFAULT_DURATION = 40
# Scenarios highway-env registers but cannot run: refused by name with the reason, before any
# work (found by running them, highway-env 1.12).
BROKEN = {"two-way-v0": "its reward divides by zero once the ego car is on a road with one lane "
                        "(highway_env/envs/two_way_env.py, _rewards: left_lane_reward / "
                        "(len(neighbours) - 1)), which ends the worker process"}
# envpool's C++ ports: highway-env id -> envpool task id. Only with jaxguard's observation and
# the env's own defaults (the duration aside): envpool's options are not highway-env's config.
ENVPOOL_IDS = {"highway-fast-v0": "HighwayFast-v0", "highway-v0": "Highway-v0"}


def obs_shape(observation: dict[str, Any]) -> tuple[int, int]:
    """The (vehicles, features) array a Kinematics observation config gives."""
    full = {**KINEMATICS_DEFAULTS, **observation}
    return int(full["vehicles_count"]), len(full["features"])


def _kinematics(observation: dict[str, Any]) -> dict[str, Any]:
    return {"type": observation.get("type"), **KINEMATICS_DEFAULTS,
            **{k: v for k, v in observation.items() if k != "type"}}


@dataclass(frozen=True)
class Scenario:
    """A highway-env scenario as jaxguard drives it: ``gym.make(id, config=config)``, episodes
    of at most ``max_steps`` policy steps, observations ``obs_shape``, and envpool's port
    ``envpool_id`` (None: highway-env only). Frozen and hashable (the config is kept as
    canonical JSON) so that it can sit in a run's identity and travel to worker processes."""

    id: str
    config_json: str
    obs_shape: tuple[int, int]
    max_steps: int
    envpool_id: str | None

    @property
    def config(self) -> dict[str, Any]:
        return json.loads(self.config_json)

    def as_dict(self) -> dict[str, Any]:
        """``{"id", "config", "max_steps", "obs_shape", "envpool"}`` (results.json's
        ``meta.scenario``)."""
        return {"id": self.id, "config": self.config, "max_steps": self.max_steps,
                "obs_shape": list(self.obs_shape), "envpool": self.envpool_id}


def _canonical(config: dict[str, Any]) -> str:
    return json.dumps(config, sort_keys=True)


PAPER_SCENARIO = Scenario(ENV_ID, _canonical(HIGHWAY_CONFIG), OBS_SHAPE, MAX_STEPS, ENVPOOL_ID)


class ScenarioError(ValueError):
    """A scenario jaxguard cannot drive (the message names what and what is allowed)."""


def highway_ids() -> list[str]:
    """Every env id highway-env registers (importing it registers them)."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    return sorted(k for k, v in gym.registry.items()
                  if str(getattr(v, "entry_point", "")).startswith("highway_env"))


def default_config(env_id: str) -> dict[str, Any]:
    """highway-env's default config of ``env_id`` (its class's ``default_config()``, no env
    built); ScenarioError for an id highway-env does not register."""
    import importlib

    import gymnasium as gym

    ids = highway_ids()
    if env_id not in ids:
        raise ScenarioError(f"unknown env id {env_id!r}: highway-env registers "
                            f"{', '.join(ids)}")
    spec = gym.spec(env_id)
    module, name = str(spec.entry_point).split(":")
    cls = getattr(importlib.import_module(module), name)
    return {**cls.default_config(), **(spec.kwargs or {}).get("config", {})}


def scenario(env_id: str | None = None, overrides: dict[str, Any] | None = None,
             trained_for: dict[str, Any] | None = None) -> Scenario:
    """The scenario a run drives in: ``env_id`` (default: the policy's own) with the config
    the policy was trained for, then ``overrides`` (top-level keys replace, as highway-env's
    ``configure`` does).

    ``trained_for``: the policy's ``{"id", "config"}`` (default: jaxguard's highway-fast,
    :func:`env_config`). On its own id the run takes its whole config; on another id only its
    observation (the scenario keeps its own duration, traffic and target speeds). Raises
    ScenarioError before any env is built when the observation is not Kinematics or differs
    from the policy's, when the actions are not the five meta-actions of :data:`ACTIONS`
    (DiscreteMetaAction, lateral and longitudinal), or when more than one vehicle is
    controlled. Without a time limit of its own the scenario gets ``duration`` =
    :data:`DEFAULT_DURATION` seconds, which jaxguard enforces."""
    trained_for = trained_for or env_config()
    env_id = env_id or trained_for["id"]
    overrides = dict(overrides or {})
    if env_id == ENV_ID and not overrides and trained_for == env_config():
        return PAPER_SCENARIO  # no highway-env import for the common case
    if env_id in BROKEN:
        raise ScenarioError(f"{env_id} cannot be driven: {BROKEN[env_id]}")
    defaults = default_config(env_id)
    base = (copy.deepcopy(trained_for["config"]) if env_id == trained_for["id"]
            else {"observation": copy.deepcopy(trained_for["config"]["observation"])})
    config = {**base, **overrides}
    full = {**defaults, **config}
    obs, want = dict(full.get("observation") or {}), trained_for["config"]["observation"]
    if obs.get("type") != "Kinematics":
        raise ScenarioError(f"{env_id}: observation type {obs.get('type')!r}: jaxguard's "
                            "agents see a 'Kinematics' observation")
    if _kinematics(obs) != _kinematics(want):
        diff = {k: v for k, v in _kinematics(obs).items() if _kinematics(want).get(k) != v}
        raise ScenarioError(f"{env_id}: the observation config differs from the one the policy "
                            f"was trained for in {diff} (the policy's: {want})")
    action = dict(full.get("action") or {})
    if (action.get("type") != "DiscreteMetaAction" or not action.get("lateral", True)
            or not action.get("longitudinal", True)):
        raise ScenarioError(
            f"{env_id}: action config {action}: jaxguard's agents and attacks use the five "
            f"meta-actions {', '.join(ACTIONS)} (DiscreteMetaAction with lateral and "
            "longitudinal actions)")
    if int(full.get("controlled_vehicles", 1)) != 1:
        raise ScenarioError(f"{env_id}: controlled_vehicles = {full['controlled_vehicles']}: "
                            "jaxguard drives one vehicle")
    # the duration always in the config: the record says how long an episode may last
    config["duration"] = full["duration"] = (DEFAULT_DURATION if full.get("duration") is None
                                             else full["duration"])
    duration, freq = float(full["duration"]), float(full.get("policy_frequency", 1))
    if not duration > 0 or not freq > 0:
        raise ScenarioError(f"{env_id}: duration {duration:g} s and policy_frequency "
                            f"{freq:g} Hz must be > 0")
    max_steps = math.ceil(duration * freq - 1e-9)
    # envpool: its port of the id, jaxguard's observation, nothing else but the duration moved
    moved = {k for k, v in config.items() if k != "duration" and defaults.get(k) != v}
    standard = {"observation": _kinematics(HIGHWAY_CONFIG["observation"]),
                "action": HIGHWAY_CONFIG["action"]}
    seen = {**config, "observation": _kinematics(obs)}
    ported = (env_id in ENVPOOL_IDS and seen["observation"] == standard["observation"]
              and all(seen[k] == standard.get(k) for k in moved))
    return Scenario(env_id, _canonical(config), obs_shape(obs), max_steps,
                    ENVPOOL_IDS[env_id] if ported else None)


def parse_overrides(text: str | None) -> dict[str, Any]:
    """``--env-config``'s value: a JSON object inline or the path of a .json file holding one
    (highway-env config keys, e.g. ``{"vehicles_density": 2}``); ScenarioError otherwise."""
    if text is None or not str(text).strip():
        return {}
    from pathlib import Path

    text = str(text).strip()
    source = "--env-config"
    if not text.startswith(("{", "[")) and Path(text).is_file():
        source, text = f"--env-config file {text!r}", Path(text).read_text()
    try:
        value = json.loads(text)
    except ValueError as e:
        raise ScenarioError(f"{source} {text[:80]!r} is neither valid JSON nor a readable "
                            f".json file: {e}") from None
    if not isinstance(value, dict):
        raise ScenarioError(f"{source} must be a JSON object of highway-env config keys, got "
                            f"{type(value).__name__}")
    return value


def check_scenario_backend(scn: Scenario, backend: str) -> None:
    """ScenarioError unless ``backend`` can run ``scn`` (envpool: only its ports)."""
    check_backend(backend)
    if backend == "envpool" and scn.envpool_id is None:
        raise ScenarioError(
            f"envpool has no port of {scn.id} with this config: it runs "
            f"{', '.join(ENVPOOL_IDS)} with jaxguard's observation and the env's own defaults "
            "(the duration aside); use --backend highway-env")


def check_backend(backend: str) -> str:
    """Return ``backend`` if it is known, else raise a ValueError naming the choices."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    return backend


def make_highway(scn: Scenario = PAPER_SCENARIO, extra: dict[str, Any] | None = None,
                 **kwargs):
    """One highway-env ``gym.make`` of ``scn``, its config updated with ``extra`` (e.g.
    ``offscreen_rendering``; ``kwargs``: e.g. ``render_mode``). Module-level
    so that worker processes can build it; importing highway_env registers it. The TimeLimit
    cuts an episode at ``scn.max_steps``: the step at which an env with a duration of its own
    ends it anyway, and the only end of one without (its DEFAULT_DURATION)."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    return gym.make(scn.id, config={**scn.config, **(extra or {})},
                    max_episode_steps=scn.max_steps, **kwargs)


def _highway_sync(n: int, scn: Scenario = PAPER_SCENARIO):
    import functools

    import gymnasium as gym

    return gym.vector.SyncVectorEnv([functools.partial(make_highway, scn) for _ in range(n)])


def _worker(conn, n: int, scn: Scenario) -> None:
    env = _highway_sync(n, scn)
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "reset":
                obs, _ = env.reset(seed=arg)
                conn.send(obs)
            elif cmd == "reset_slots":
                obs = env.reset(options={"reset_mask": arg})[0][arg] if arg.any() else None
                conn.send(obs)
            elif cmd == "step":
                obs, r, te, tr, info = env.step(arg)
                conn.send((obs, r, te, tr, {"crashed": info["crashed"], "speed": info["speed"]}))
            else:
                break
    finally:
        env.close()
        conn.close()


class _WorkerPool:
    """highway-env slots split into contiguous chunks, one SyncVectorEnv per worker process.

    gymnasium's AsyncVectorEnv starts one process per slot; this keeps one per core, so that
    64 slots on 2 cores cost 2 processes, not 64.
    """

    def __init__(self, num_envs: int, workers: int, scn: Scenario = PAPER_SCENARIO):
        import multiprocessing as mp

        # spawn, not fork: the parent may have JAX threads running, and fork would copy them.
        ctx = mp.get_context("spawn")
        self.bounds = np.linspace(0, num_envs, workers + 1).astype(int)
        self.conns, self.procs = [], []
        for w in range(workers):
            parent, child = ctx.Pipe()
            size = int(self.bounds[w + 1] - self.bounds[w])
            proc = ctx.Process(target=_worker, args=(child, size, scn), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)

    def _recv(self):
        try:
            return [c.recv() for c in self.conns]
        except (EOFError, ConnectionError) as e:
            raise RuntimeError(
                "a highway-env worker process died (see its traceback above); if the parent "
                "is a script read from stdin, spawned workers cannot start: run a file instead"
            ) from e

    def _chunks(self, x):
        return [x[a:b] for a, b in zip(self.bounds[:-1], self.bounds[1:])]

    def reset(self, seed=None):
        seeds = self._chunks(seed) if seed is not None else [None] * len(self.conns)
        for c, s in zip(self.conns, seeds):
            c.send(("reset", s))
        return np.concatenate(self._recv()), {}

    def reset_slots(self, mask):
        for c, m in zip(self.conns, self._chunks(mask)):
            c.send(("reset_slots", m))
        return np.concatenate([o for o in self._recv() if o is not None])

    def step(self, action):
        for c, a in zip(self.conns, self._chunks(action)):
            c.send(("step", a))
        parts = self._recv()
        info = {k: np.concatenate([p[4][k] for p in parts]) for k in ("crashed", "speed")}
        return (*(np.concatenate([p[j] for p in parts]) for j in range(4)), info)

    def close(self):
        for c in self.conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()


class VecEnv:
    """N driving slots of ``scenario`` (default: the paper's highway-fast) on one backend,
    with NEXT_STEP autoreset.

    ``reset() -> obs (N, *obs_shape) float32`` ((N, 5, 4) by default); ``step(action (N,)) ->
    (obs, reward (N,), terminated (N,), truncated (N,), info)`` with ``info = {"crashed": (N,)
    bool, "speed": (N,) float32}``.
    """

    def __init__(
        self,
        backend: str = "envpool",
        num_envs: int = 1,
        seeds: Sequence[int] | int = 0,
        *,
        workers: int | None = None,
        num_threads: int = 0,
        scenario: Scenario = PAPER_SCENARIO,
    ):
        self.backend = check_backend(backend)
        check_scenario_backend(scenario, backend)
        self.scenario = scenario
        self.obs_shape = scenario.obs_shape
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        if np.ndim(seeds) == 0:
            seeds = [int(seeds) + i for i in range(self.num_envs)]
        self.seeds = np.asarray(seeds, dtype=np.int64)
        if self.seeds.shape != (self.num_envs,):
            raise ValueError(
                f"seeds must be an int or {self.num_envs} ints, got shape {self.seeds.shape}"
            )
        if np.any(self.seeds < 0) or np.any(self.seeds >= 2**31):
            raise ValueError(f"seeds must lie in [0, 2**31), got "
                             f"{self.seeds.min()}..{self.seeds.max()}")
        if backend == "envpool":
            import envpool

            self._env = envpool.make_gymnasium(
                scenario.envpool_id,
                num_envs=self.num_envs,
                env_seed=[int(s) for s in self.seeds],
                max_episode_steps=scenario.max_steps,
                duration=int(scenario.config["duration"]),
                num_threads=num_threads,
            )
        else:
            if workers is None:
                workers = min(self.num_envs, os.cpu_count() or 1)
            if int(workers) < 1:
                raise ValueError(f"workers must be >= 1, got {workers}")
            workers = min(int(workers), self.num_envs)
            if workers > 1:
                self._env = _WorkerPool(self.num_envs, workers, scenario)
            else:
                self._env = _highway_sync(self.num_envs, scenario)
        self._started = False

    def reset(self) -> np.ndarray:
        """Seed every slot (first call only is seeded; later calls continue the streams)."""
        if self.backend == "envpool":
            obs, _ = self._env.reset()
        else:
            seed = [int(s) for s in self.seeds] if not self._started else None
            obs, _ = self._env.reset(seed=seed)
        self._started = True
        return self._obs(obs)

    def reset_slots(self, mask: np.ndarray) -> np.ndarray:
        """End the episodes of the slots in ``mask (N,)`` now and start their next ones; return
        those slots' first observations ``(mask.sum(), *obs_shape)``, in slot order.

        This is how the guard's failsafe stops an episode (the car pulls over: nothing is left
        to simulate). Slot i's next episode is the scene it would have met had its episode run
        to the end, on either backend (see the module docstring): envpool's partial reset
        (``reset(env_id)``) and gymnasium's ``reset(options={"reset_mask": ...})`` both draw it
        from the slot's own RNG stream, which the steps in between do not touch.
        """
        mask = np.asarray(mask, bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"mask must have shape ({self.num_envs},), got {mask.shape}")
        if not self._started:
            raise RuntimeError("reset_slots needs a started env: call reset() first")
        if not mask.any():
            return np.zeros((0, *self.obs_shape), np.float32)
        if self.backend == "envpool":
            ids = np.flatnonzero(mask).astype(np.int32)
            obs, info = self._env.reset(env_id=ids)
            obs = np.asarray(obs)[np.argsort(np.asarray(info["env_id"]))]
        elif isinstance(self._env, _WorkerPool):
            obs = self._env.reset_slots(mask)
        else:
            obs = self._env.reset(options={"reset_mask": mask})[0][mask]
        return self._obs(obs)

    def step(self, action: np.ndarray):
        action = np.asarray(action)
        if action.shape != (self.num_envs,):
            raise ValueError(f"action must have shape ({self.num_envs},), got {action.shape}")
        if action.size and (action.min() < 0 or action.max() >= NUM_ACTIONS):
            raise ValueError(f"action ids must lie in [0, {NUM_ACTIONS}), got {action}")
        obs, reward, terminated, truncated, info = self._env.step(action.astype(np.int32))
        info = {
            "crashed": np.asarray(info["crashed"], dtype=bool).reshape(self.num_envs),
            "speed": np.asarray(info["speed"], dtype=np.float32).reshape(self.num_envs),
        }
        return (
            self._obs(obs),
            np.asarray(reward, dtype=np.float32),
            np.asarray(terminated, dtype=bool),
            np.asarray(truncated, dtype=bool),
            info,
        )

    def _obs(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if self.backend == "envpool":
            obs = obs[..., 1:]  # drop `presence`
        return obs.reshape(-1, *self.obs_shape)

    def close(self) -> None:
        self._env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_vec_env(backend: str, num_envs: int, seed: int = 0, **kwargs) -> VecEnv:
    # kwargs: VecEnv's (workers, num_threads, scenario)
    """``num_envs`` slots seeded ``seed, seed + 1, ...`` on ``backend``."""
    return VecEnv(backend, num_envs, [seed + i for i in range(int(num_envs))], **kwargs)
