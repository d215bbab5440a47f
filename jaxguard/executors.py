"""Where the batched rollouts run: in this process, or as tasks on a Ray cluster.

The unit of work is one call of :func:`jaxguard.attacked_rollouts.run_conditions`: a
condition group of a study (the sweep's detector-fit, calibration and per-attack stages, one closed-loop run of
the security study), with its slots, seeds and episode quotas fixed in advance; or, when the
call sets ``block`` (``--block``), one condition × block of its slots (:func:`split`,
:func:`merge`). A study hands
its independent units to :meth:`map` at once; :class:`Local` runs them one after the other in
this process (today's behaviour, the default), :class:`Ray` runs each as a Ray task, as many at
a time as there are workers. A unit's records are the same bits wherever it runs: the same
jitted computation on the same batch, seeded only by its slots (``tests/test_executors.py``
checks local against 1, 2 and 3 Ray workers, records and results.json).

Why a whole group by default and not a block of its slots: a slot's trajectory depends only
on its seed in exact arithmetic, but XLA picks its matrix kernels by shape, so the same row
computed in a batch of 8 rows and in one of 704 can differ in the last bits (measured: the
speed attack at ε = 0.5 and 3, 64 slots in one batch against blocks of 8 in the same
process), and PGD amplifies such a difference into another trajectory. XLA's thread count
does not matter (the same run single- and multi-threaded is identical). With ``block`` the
campaign computes each condition's slots in fixed blocks, one jitted call per block, so a
block is the same bits alone on a worker or beside the others in :class:`Local`'s one batch
of env slots; the block size is then part of what the numbers depend on (a study's config),
the sharding is not.

A task whose worker dies is re-run by Ray (``max_retries``): its records are then made once,
by the retry, and nothing is counted twice or lost; the study saves each unit's records to
its cache as soon as they arrive, so a killed driver resumes from them. Each task rebuilds the
policy from its flax bytes and JSON config (:func:`jaxguard.policy.policy_to_bytes`; no pickle
of the policy). Ray is an optional extra (``pip install -e ".[ray]"``); the default path never
imports it. ``tasks`` holds one line per finished unit (worker, episodes, env steps, wall
time): :func:`throughput` sums them per worker for the reports.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from jaxguard import attacked_rollouts, seeds
from jaxguard import episodes as episodes_lib
from jaxguard import progress as progress_lib
from jaxguard.policy import Policy, policy_from_bytes, policy_to_bytes

EXECUTORS = ("local", "ray")

INSTALL = 'pip install -e ".[ray]"'

FAULT_ONCE = "JAXGUARD_FAULT_ONCE"
"""Test hook: when this environment variable (of the driver, read as :meth:`Ray.map` starts)
names a file that does not exist yet, the first Ray task to see it creates the file and kills
its own worker process (as a crashed machine
would), so that a test can check that the retry yields the same records."""

# Each worker drives its unit single-threaded: the cluster's parallelism is its workers, and
# XLA's own thread pool would fight them for the same cores.
WORKER_ENV = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
              "OMP_NUM_THREADS": "1", "JAX_PLATFORMS": "cpu"}


class ExecutorError(RuntimeError):
    """An executor that cannot run: Ray missing, a cluster that cannot be reached, bad sizes.
    Raised before any work."""


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """A TCP connection to ``host:port`` (or ``ray://host:port``) within ``timeout`` seconds,
    else :class:`ExecutorError`: ``ray.init`` itself keeps retrying an unreachable address for
    minutes. ``auto`` and other forms are left to Ray."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise ExecutorError(f"--ray-address {address!r}: cannot reach the Ray cluster "
                            f"({e}); start one with `ray start --head` or leave --ray-address "
                            "out for a local cluster") from None


def _task_line(worker: str, recs: Sequence[dict], wall: float) -> dict:
    episodes = int(sum(len(r["length"]) for r in recs))
    steps = int(sum(int(np.sum(r["length"])) for r in recs))
    return {"worker": worker, "episodes": episodes, "env_steps": steps, "wall_s": round(wall, 3)}


class Call(NamedTuple):
    """One unit of work: the arguments of :func:`jaxguard.attacked_rollouts.run_conditions`
    after the policy (``kwargs``: ``seed``, ``slots``, ``backend``, ``attack``, ``keep_hidden``, ...)."""

    conditions: list
    episodes: Any
    kwargs: dict


def split(call: Call) -> list[tuple[int | None, Call]]:
    """The units of a call: itself (``(None, call)``) when its ``kwargs`` set no ``block``;
    else one ``(condition index, call)`` per condition and block of its running slots
    (``slot_range``), each giving exactly that block's rows of the whole call
    (:func:`jaxguard.attacked_rollouts.run_conditions`)."""
    block = call.kwargs.get("block")
    if block is None:
        return [(None, call)]
    width = int(call.kwargs.get("slots") or seeds.WIDTH)
    quota = np.broadcast_to(np.asarray(call.episodes, np.int64), (len(call.conditions),))
    return [(c, Call([cond], int(n), {**call.kwargs, "slot_range": (a, min(a + int(block),
                                                                          width))}))
            for c, (cond, n) in enumerate(zip(call.conditions, quota))
            for a in range(0, min(int(n), width), int(block))]


def unit_episodes(call: Call) -> int:
    """The episodes a call records (a unit's: its slots' quotas only)."""
    quota = np.broadcast_to(np.asarray(call.episodes, np.int64), (len(call.conditions),))
    if "slot_range" not in call.kwargs:
        return int(quota.sum())
    a, b = call.kwargs["slot_range"]
    width = int(call.kwargs.get("slots") or seeds.WIDTH)
    return int(episodes_lib.slot_quotas(quota, width)[:, a:b].sum())


def merge(units: Sequence[tuple[int | None, Call]], recs: Sequence[list[dict]]) -> list[dict]:
    """One call's records from its units' (:func:`split`, in that order): per condition, its
    blocks' records one after the other, i.e. ordered by slot then episode as a whole run."""
    if len(units) == 1 and units[0][0] is None:
        return recs[0]
    by_cond: dict[int, list[dict]] = {}
    for (c, _), (r,) in zip(units, recs):
        by_cond.setdefault(c, []).append(r)
    return [{k: np.concatenate([r[k] for r in parts]) for k in parts[0]}
            for _, parts in sorted(by_cond.items())]


def call_line(lines: Sequence[dict]) -> dict:
    """One line for a call from its units' lines: its episodes, env steps and busy seconds
    summed, and ``tasks``, the units' own lines (what :func:`throughput` sums)."""
    workers = sorted({x["worker"] for x in lines})
    return {"worker": ",".join(workers), "episodes": sum(x["episodes"] for x in lines),
            "env_steps": sum(x["env_steps"] for x in lines),
            "wall_s": round(sum(x["wall_s"] for x in lines), 3), "tasks": list(lines)}


OnDone = Callable[[int, list, dict], None]
"""``on_done(i, records, line)``: called in the driver as call i finishes (any order on Ray);
``line``: :func:`call_line`."""
OnStart = Callable[[int], None]
"""``on_start(i)``: called in the driver as call i starts (locally) or is submitted (Ray)."""
OnUnit = Callable[[int, int, list, dict], None]
"""``on_unit(i, u, records, line)``: called in the driver as unit u of call i (:func:`split`)
finishes, when the call runs as units (Ray with ``block``, or a call with cached units)."""
Cached = dict
"""``{(i, u): (records, line)}``: units of calls already made (a resumed run's unit cache);
they are not run again, and their call is merged with them."""


class _Executor:
    """What both executors share: one unit through :meth:`map`, and use as a context manager
    (``close`` at the end)."""

    name = ""
    tasks: list[dict]

    def map(self, policy: Policy, calls: Sequence[Call], on_done: OnDone | None = None,
            progress: bool = False, on_start: OnStart | None = None,
            on_unit: OnUnit | None = None, cached: Cached | None = None) -> list[list[dict]]:
        raise NotImplementedError

    def run_conditions(self, policy: Policy, conditions, episodes, *, progress: bool = False,
                       **kwargs) -> list[dict]:
        """One unit: :func:`jaxguard.attacked_rollouts.run_conditions`'s arguments, through
        :meth:`map`."""
        return self.map(policy, [Call(conditions, episodes, kwargs)], progress=progress)[0]

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Local(_Executor):
    """Every unit in this process, one after the other, in order. ``workers``: highway-env
    worker processes (None: one per core); changes no number."""

    name = "local"

    def __init__(self, workers: int | None = None):
        if workers is not None and int(workers) < 1:
            raise ExecutorError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self.tasks: list[dict] = []

    def map(self, policy: Policy, calls: Sequence[Call], on_done: OnDone | None = None,
            progress: bool = False, on_start: OnStart | None = None,
            on_unit: OnUnit | None = None, cached: Cached | None = None) -> list[list[dict]]:
        """Every call's records, in order (:func:`jaxguard.attacked_rollouts.run_conditions` on
        each, in one batch; a call with ``cached`` units runs only its other units, one by one,
        which gives the same bits: :func:`split`)."""
        cached = cached or {}
        out = []
        for i, call in enumerate(calls):
            if on_start:
                on_start(i)
            units = split(call)
            have = {u: cached[(i, u)] for u in range(len(units)) if (i, u) in cached}
            if not have:
                t0 = time.time()
                recs = attacked_rollouts.run_conditions(policy, call.conditions, call.episodes,
                                                        workers=self.workers, progress=progress,
                                                        **call.kwargs)
                line = _task_line("local", recs, time.time() - t0)
                self.tasks.append(line)
                lines = [line]
            else:
                for u, (_, unit) in enumerate(units):
                    if u in have:
                        continue
                    t0 = time.time()
                    r = attacked_rollouts.run_conditions(policy, unit.conditions, unit.episodes,
                                                         workers=self.workers, **unit.kwargs)
                    have[u] = (r, _task_line("local", r, time.time() - t0))
                    self.tasks.append(have[u][1])
                    if on_unit:
                        on_unit(i, u, *have[u])
                recs = merge(units, [have[u][0] for u in range(len(units))])
                lines = [have[u][1] for u in range(len(units))]
            if on_done:
                on_done(i, recs, call_line(lines))
            out.append(recs)
        return out

    def describe(self) -> dict:
        return {"name": self.name, "workers": self.workers}


def _run_unit(blob: tuple[bytes, str], call: Call, counter=None, marker: str | None = None):
    """One Ray task: rebuild the policy, run one unit, return its records and its line;
    ``counter``: a :func:`_progress_counter` actor told of every finished episode; ``marker``:
    the driver's :data:`FAULT_ONCE` file, if set (an argument rather than the worker's
    environment, so that a cluster started before the variable was set obeys it too)."""
    if marker and not os.path.exists(marker):
        with open(marker, "w") as f:  # the first task to get here dies once, as a machine would
            f.write("killed\n")
        os._exit(1)
    import ray

    t0 = time.time()
    policy = policy_from_bytes(*blob)
    tell = None if counter is None else (lambda k: counter.add.remote(k))
    recs = attacked_rollouts.run_conditions(policy, call.conditions, call.episodes, workers=1,
                                            progress=False, on_episodes=tell, **call.kwargs)
    if counter is not None:  # an actor runs one caller's calls in order: all counted by now
        ray.get(counter.add.remote(0))
    worker = ray.get_runtime_context().get_worker_id()[:12]
    return recs, _task_line(worker, recs, time.time() - t0)


def _progress_counter(ray):
    """A Ray actor that sums the episodes every task reports (no CPU of its own): the
    driver's one bar over all workers reads it."""

    @ray.remote(num_cpus=0)
    class Counter:
        def __init__(self):
            self.n = 0

        def add(self, k: int) -> None:
            self.n += int(k)

        def get(self) -> int:
            return self.n

    return Counter.remote()


def worker_env() -> dict[str, str]:
    """The environment of Ray's worker processes: one thread each (:data:`WORKER_ENV`), and the
    driver's persistent compilation cache, if it has one (:func:`jaxguard.cli.compilation_cache`),
    so that a worker loads what another compiled."""
    env = dict(WORKER_ENV)
    for name in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        if os.environ.get(name):
            env[name] = os.environ[name]
    return env


def start_cluster(ray, workers: int, address: str | None = None) -> None:
    """``ray.init`` as the executor starts a cluster: ``workers`` CPUs of a local one (or the
    one at ``address``), no dashboard, workers in :func:`worker_env`. A process that calls it
    first (a test session, a notebook) keeps one cluster for every :class:`Ray` it makes."""
    ray.init(address=address, num_cpus=None if address else int(workers),
             include_dashboard=False, configure_logging=False, log_to_driver=False,
             runtime_env={"env_vars": worker_env()})


class Ray(_Executor):
    """Each unit a Ray task (module docstring). ``workers``: the CPUs of the local cluster
    started here (``address`` None; default one per core); with ``address`` (e.g. ``"auto"``,
    ``"host:6379"``, ``"ray://host:10001"``) an existing cluster runs them, as many at a time as
    it has CPUs. ``max_retries``: re-runs of a task whose worker died."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None, *,
                 max_retries: int = 3):
        try:
            import ray
        except ImportError:
            raise ExecutorError(f"--executor ray needs Ray, an optional extra: {INSTALL}"
                                ) from None
        workers = (os.cpu_count() or 1) if workers is None else int(workers)
        if workers < 1:
            raise ExecutorError(f"--workers must be >= 1, got {workers}")
        self.workers, self.address, self.max_retries = workers, address, int(max_retries)
        self.tasks: list[dict] = []
        self.counted: int | None = None  # episodes the last progress counter saw
        # an address is checked even when this process is already connected to a cluster:
        # a typo must not fall back on whatever cluster happens to be up
        if address:
            check_reachable(address)
        self._started = not ray.is_initialized()
        try:
            if self._started:
                start_cluster(ray, workers, address)
        except Exception as e:  # noqa: BLE001 (ray raises ConnectionError, RuntimeError, ...)
            where = f"the Ray cluster at {address!r}" if address else "a local Ray cluster"
            raise ExecutorError(f"--ray-address: cannot reach {where}: {e}") from None
        self._ray = ray
        self._remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(_run_unit)

    def map(self, policy: Policy, calls: Sequence[Call], on_done: OnDone | None = None,
            progress: bool = False, on_start: OnStart | None = None,
            on_unit: OnUnit | None = None, cached: Cached | None = None) -> list[list[dict]]:
        """Every call's records, in order; the units run as Ray tasks, side by side (those in
        ``cached`` are not run again)."""
        cached = cached or {}
        ray = self._ray
        marker = os.environ.get(FAULT_ONCE) or None
        blob = ray.put(policy_to_bytes(policy))
        # one bar over all workers, fed by a counter actor as episodes end anywhere; a unit
        # re-run after a worker died counts its episodes again here (not in the results)
        counter = _progress_counter(ray) if progress else None
        units = [split(call) for call in calls]
        got: list[dict] = [{} for _ in calls]  # per call: unit index -> (records, line)
        refs = {}
        for i, parts in enumerate(units):
            if on_start:
                on_start(i)
            for u, (_, unit) in enumerate(parts):
                if (i, u) in cached:
                    got[i][u] = cached[(i, u)]
                else:
                    refs[self._remote.remote(blob, unit, counter, marker)] = (i, u)
        total = sum(unit_episodes(unit) for i, parts in enumerate(units)
                    for u, (_, unit) in enumerate(parts) if (i, u) not in cached)
        bar = progress_lib.bar(total, desc="episodes (all workers)", unit="ep",
                               enabled=progress)
        out: list[Any] = [None] * len(calls)

        def complete(i: int) -> None:  # the call's last unit is in: merge, hand over
            parts = [got[i][k] for k in range(len(units[i]))]
            out[i] = merge(units[i], [r for r, _ in parts])
            if on_done:
                on_done(i, out[i], call_line([x for _, x in parts]))

        for i in range(len(calls)):
            if len(got[i]) == len(units[i]):  # every unit cached
                complete(i)
        pending, shown = list(refs), 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in ready:
                recs, line = ray.get(ref)
                i, u = refs[ref]
                got[i][u] = (recs, line)
                self.tasks.append(line)
                if on_unit and len(units[i]) > 1:
                    on_unit(i, u, recs, line)
                if len(got[i]) == len(units[i]):
                    complete(i)
            if counter is not None:
                n = min(int(ray.get(counter.get.remote())), total)
                bar.update(n - shown)
                shown = n
        self.counted = None if counter is None else int(ray.get(counter.get.remote()))
        bar.close()
        return out

    def describe(self) -> dict:
        return {"name": self.name, "workers": self.workers, "address": self.address,
                "max_retries": self.max_retries}

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()


def make(name: str = "local", workers: int | None = None, address: str | None = None):
    """The executor called ``name`` (:data:`EXECUTORS`); :class:`ExecutorError` before any work
    if it cannot run (unknown name, Ray missing, cluster unreachable, ``--ray-address`` with the
    local executor)."""
    if name not in EXECUTORS:
        raise ExecutorError(f"--executor must be one of {', '.join(EXECUTORS)}, got {name!r}")
    if name == "local":
        if address:
            raise ExecutorError("--ray-address needs --executor ray")
        return Local(workers)
    return Ray(workers, address)


def throughput(tasks: Sequence[dict]) -> list[dict]:
    """Per worker: tasks, episodes, env steps, busy seconds and env steps per busy second."""
    out: dict[str, dict] = {}
    for t in tasks:
        w = out.setdefault(t["worker"], {"worker": t["worker"], "tasks": 0, "episodes": 0,
                                         "env_steps": 0, "busy_s": 0.0})
        w["tasks"] += 1
        w["episodes"] += t["episodes"]
        w["env_steps"] += t["env_steps"]
        w["busy_s"] += t["wall_s"]
    for w in out.values():
        w["busy_s"] = round(w["busy_s"], 2)
        w["steps_per_s"] = round(w["env_steps"] / w["busy_s"], 1) if w["busy_s"] > 0 else None
    return sorted(out.values(), key=lambda w: w["worker"])
