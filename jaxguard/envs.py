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
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

BACKENDS = ("highway-env", "envpool")
ENV_ID = "highway-fast-v0"
ENVPOOL_ID = "HighwayFast-v0"
MAX_STEPS = 40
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
    import copy

    return {"id": ENV_ID, "config": copy.deepcopy(HIGHWAY_CONFIG)}


def check_backend(backend: str) -> str:
    """Return ``backend`` if it is known, else raise a ValueError naming the choices."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    return backend


def _make_highway(config: dict[str, Any]):
    # Module-level so that worker processes can build it; importing highway_env registers it.
    import gymnasium as gym
    import highway_env  # noqa: F401

    return gym.make(ENV_ID, config=config)


def _highway_sync(n: int):
    import functools

    import gymnasium as gym

    return gym.vector.SyncVectorEnv(
        [functools.partial(_make_highway, HIGHWAY_CONFIG) for _ in range(n)])


def _worker(conn, n: int) -> None:
    env = _highway_sync(n)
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

    def __init__(self, num_envs: int, workers: int):
        import multiprocessing as mp

        # spawn, not fork: the parent may have JAX threads running, and fork would copy them.
        ctx = mp.get_context("spawn")
        self.bounds = np.linspace(0, num_envs, workers + 1).astype(int)
        self.conns, self.procs = [], []
        for w in range(workers):
            parent, child = ctx.Pipe()
            size = int(self.bounds[w + 1] - self.bounds[w])
            proc = ctx.Process(target=_worker, args=(child, size), daemon=True)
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
    """N driving slots on one backend, with NEXT_STEP autoreset.

    ``reset() -> obs (N, 5, 4) float32``; ``step(action (N,)) -> (obs, reward (N,), terminated (N,),
    truncated (N,), info)`` with ``info = {"crashed": (N,) bool, "speed": (N,) float32}``.
    """

    def __init__(
        self,
        backend: str = "envpool",
        num_envs: int = 1,
        seeds: Sequence[int] | int = 0,
        *,
        workers: int | None = None,
        num_threads: int = 0,
    ):
        self.backend = check_backend(backend)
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
                ENVPOOL_ID,
                num_envs=self.num_envs,
                env_seed=[int(s) for s in self.seeds],
                max_episode_steps=MAX_STEPS,
                duration=MAX_STEPS,
                num_threads=num_threads,
            )
        else:
            if workers is None:
                workers = min(self.num_envs, os.cpu_count() or 1)
            if int(workers) < 1:
                raise ValueError(f"workers must be >= 1, got {workers}")
            workers = min(int(workers), self.num_envs)
            if workers > 1:
                self._env = _WorkerPool(self.num_envs, workers)
            else:
                self._env = _highway_sync(self.num_envs)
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
        those slots' first observations ``(mask.sum(), 5, 4)``, in slot order.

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
            return np.zeros((0, *OBS_SHAPE), np.float32)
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
        return obs.reshape(-1, *OBS_SHAPE)

    def close(self) -> None:
        self._env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_vec_env(backend: str, num_envs: int, seed: int = 0, **kwargs) -> VecEnv:
    """``num_envs`` slots seeded ``seed, seed + 1, ...`` on ``backend``."""
    return VecEnv(backend, num_envs, [seed + i for i in range(int(num_envs))], **kwargs)
