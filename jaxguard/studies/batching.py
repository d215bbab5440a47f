"""Attack batching as a study: throughput against batch shape, the bits a row gets in batches of
other shapes, fixed-shape chunking, and the peers on the same rows (``python -m
experiments.batching``; docs/batching.md).

Every part runs the paper's targeted ℓ2 PGD (Foolbox 3 ``L2PGD`` semantics,
:func:`jaxguard.attacks.pgd`) on the shipped policy and real driving observations (the clean
agent's, at a random step of held-out evaluation drives; a batch larger than the pool repeats it,
which changes no cost):

* ``throughput``: observation·steps per second and the share of the machine's measured fp32
  matmul roofline (the MLP's forward and input-gradient FLOPs) against rows per call, beside
  the bare matrix products of the same shapes (:func:`gemm_chain`: what PGD's own GEMMs can
  reach), with the compiled program's memory (XLA's own ``memory_analysis``);
* ``axes``: K budgets or K restarts on the batch axis (one call of K·N rows) against a Python loop
  of K calls of N rows, and against the combinator jaxguard runs restarts with
  (:class:`jaxguard.attacks.BestOf`, its attempts one after another in one program);
* ``shapes``: which batch sizes give a row the same bits (the first M rows of a batch of M
  against the same rows inside larger batches), and how far results move where they do not:
  success flags that flip and the largest difference of δ;
* ``chunking``: :class:`jaxguard.attacks.Chunked` (fixed chunks of C rows) against one batch: its
  cost, and whether a row's result is then the same bits alone and inside the batch;
* ``contenders``: Foolbox 3 on JAX (the jitted model) and on PyTorch, the Adversarial Robustness
  Toolbox's ``ProjectedGradientDescent`` and torchattacks' ``PGDL2``, on the same rows, weights,
  targets, ε and steps, alternating in one run, with the agreement of their success flags with
  jaxguard's. They are the ``bench`` extra, never runtime dependencies; a contender asked for but
  not installed fails the run before any work, naming what to install.

Times are medians of ``repeats`` calls after a warm-up (compilation excluded, reported apart).
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import attacked_rollouts, attacks, files
from jaxguard.studies import pipeline
from jaxguard.studies.pipeline import ConfigError

CONTENDERS = ("foolbox_jax", "foolbox_torch", "art", "torchattacks")
"""The peers: each needs the ``bench`` extra (``pip install -e ".[bench]"``, then
``pip install --no-deps torchattacks==3.5.1``: its metadata pins an old requests and asks for
torchvision, neither of which its PGD uses)."""
INSTALL = {
    "foolbox_jax": "pip install -e \".[dev]\" (foolbox==3.3.4)",
    "foolbox_torch": "pip install -e \".[dev,bench]\" (foolbox and torch==2.13.0)",
    "art": "pip install -e \".[bench]\" (adversarial-robustness-toolbox==1.20.1, torch)",
    "torchattacks": "pip install --no-deps torchattacks==3.5.1 (and torch==2.13.0)",
}
_MODULES = {"foolbox_jax": ("foolbox",), "foolbox_torch": ("foolbox", "torch"),
            "art": ("art", "torch"), "torchattacks": ("torchattacks", "torch")}


@dataclass(frozen=True)
class BatchingConfig:
    """What the study measures (every field is a flag of ``python -m experiments.batching``)."""

    rows: tuple[int, ...] = (1, 10, 100, 1000, 10000, 100000)
    """rows per call of the throughput curve"""
    steps: int = 20
    """PGD steps (the paper's 20)"""
    eps: float = 0.5
    """the ℓ2 budget (normalised units; the paper's smallest)"""
    step_size: float = 0.1
    """PGD step α (absolute, the paper's reading)"""
    repeats: int = 7
    """timed calls per point (their median is reported)"""
    axis_rows: int = 1000
    """rows N of the budgets-and-restarts comparison"""
    axis_counts: tuple[int, ...] = (1, 2, 4, 8, 16)
    """K budgets (or restarts) on the batch axis against a loop of K calls"""
    shape_rows: tuple[int, ...] = (1, 8, 16, 64, 65, 128, 256, 352, 512, 704, 1024)
    """batch sizes whose rows are compared bit for bit (704: a sweep group, 11 budgets × 64
    slots)"""
    chunks: tuple[int, ...] = (8, 16, 32, 64, 128, 256, 352, 512, 1024)
    """chunk sizes C of fixed-shape chunking"""
    chunk_rows: int = 704
    """the batch chunking is measured on (the sweep's group of 11 budgets × 64 slots)"""
    closed_episodes: int = 1000
    """episodes of the closed-loop comparison: the speed attack's cells alone and inside the
    sweep's group of its 11 budgets (0 skips it)"""
    closed_eps: tuple[float, ...] = (0.02, 0.05)
    """the cells run alone (the shipped policy's breaking points)"""
    closed_chunk: int = 352
    """the chunk size the closed loop is also run with"""
    contenders: tuple[str, ...] = CONTENDERS
    """peers run beside jaxguard (foolbox_jax, foolbox_torch, art, torchattacks)"""
    contender_rows: tuple[int, ...] = (100, 1000, 10000)
    """rows per call of the peers' comparison"""
    threads: int | None = None
    """torch threads (none: one per core)"""
    seed: int = 0
    """seed of the observations, targets and keys"""

    QUICK: ClassVar[dict] = {"rows": (1, 10, 100, 1000), "repeats": 2, "axis_rows": 200,
                             "axis_counts": (1, 4), "shape_rows": (1, 64, 256, 704),
                             "chunks": (64, 256, 704), "contender_rows": (100, 1000),
                             "closed_episodes": 64}
    """``--quick``: the same questions on fewer and smaller points (under two minutes)."""


def validate(cfg: BatchingConfig) -> BatchingConfig:
    """``cfg`` if every value is allowed, else a ConfigError naming the field."""
    for name in ("rows", "axis_counts", "shape_rows", "chunks", "contender_rows"):
        v = getattr(cfg, name)
        if not v:
            raise ConfigError(name, " is empty")
        bad = [x for x in v if isinstance(x, bool) or not isinstance(x, int) or x < 1]
        if bad:
            raise ConfigError(name, f" must be integers >= 1, got {bad}")
    for name in ("steps", "repeats", "axis_rows", "chunk_rows"):
        if getattr(cfg, name) < 1:
            raise ConfigError(name, f" must be >= 1, got {getattr(cfg, name)}")
    if not (math.isfinite(cfg.eps) and cfg.eps > 0):
        raise ConfigError("eps", f" must be finite and > 0, got {cfg.eps}")
    if not (math.isfinite(cfg.step_size) and cfg.step_size > 0):
        raise ConfigError("step_size", f" must be finite and > 0, got {cfg.step_size}")
    if cfg.closed_episodes < 0:
        raise ConfigError("closed_episodes", f" must be >= 0, got {cfg.closed_episodes}")
    if cfg.closed_chunk < 1:
        raise ConfigError("closed_chunk", f" must be >= 1, got {cfg.closed_chunk}")
    grid = set(pipeline.DEFAULT_EPS[1:])
    if not cfg.closed_eps or any(e not in grid for e in cfg.closed_eps):
        raise ConfigError("closed_eps", f" must be budgets of the sweep's grid "
                          f"{sorted(grid)}, got {list(cfg.closed_eps)}")
    unknown = [c for c in cfg.contenders if c not in CONTENDERS]
    if unknown or len(set(cfg.contenders)) != len(cfg.contenders):
        raise ConfigError("contenders", f" must be distinct names from {', '.join(CONTENDERS)}, "
                          f"got {list(cfg.contenders)}")
    if cfg.threads is not None and cfg.threads < 1:
        raise ConfigError("threads", f" must be >= 1, got {cfg.threads}")
    return cfg


def missing_contenders(names: Sequence[str]) -> dict[str, str]:
    """``{contender: what to install}`` for the contenders of ``names`` whose packages are not
    importable (found without importing them)."""
    import importlib.util

    return {n: INSTALL[n] for n in names
            if any(importlib.util.find_spec(m) is None for m in _MODULES[n])}


# --------------------------------------------------------------------------- the rows


def driving_rows(policy, n: int, seed: int):
    """``(obs (n, 5, 4), target (n,))``: the clean agent's observation at a random step of
    ``min(n, 4096)`` held-out evaluation drives (the rollouts' reservoir step), repeated to n
    rows, and a target action per row other than the clean action (uniform over the four)."""
    pool = min(int(n), 4096)
    (rec,) = pipeline.run_call(policy, pipeline.clean_call("evaluation", pool, seed,
                                                           keep_hidden=True))
    obs = np.resize(rec["obs_sample"], (n, *rec["obs_sample"].shape[1:])).astype(np.float32)
    rng = np.random.default_rng(seed)
    clean = np.asarray(policy.act(obs))
    target = ((clean + rng.integers(1, 5, n)) % 5).astype(np.int32)
    return obs, target


def row_keys(seed: int, n: int) -> jax.Array:
    """One PRNG key per row (a row's random start independent of its batch)."""
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(n))


def pgd_flops(hidden: int, rows: int, steps: int, features: int = 20, actions: int = 5
              ) -> float:
    """The MLP's forward and input-gradient FLOPs over ``rows`` rows and ``steps`` steps: 2 per
    weight and row forward, 2 backward to the input (the weights' own gradient is not taken)."""
    weights = features * hidden + hidden * hidden + hidden * actions
    return 4.0 * weights * rows * steps


def matmul_roofline(repeats: int = 5, n: int = 2048) -> dict:
    """The machine's measured fp32 matmul throughput: JAX (and torch, if installed) on an n×n
    product, the best median in GFLOP/s (``roofline_gflops``)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    f(a, a).block_until_ready()
    out = {"n": n, "jax_gflops": 2 * n**3 / _median(lambda: f(a, a).block_until_ready(),
                                                     repeats) / 1e9}
    try:
        import torch
    except ImportError:
        pass
    else:
        b = torch.randn(n, n)
        b @ b
        out["torch_gflops"] = 2 * n**3 / _median(lambda: b @ b, repeats) / 1e9
    out["roofline_gflops"] = max(v for k, v in out.items() if k.endswith("gflops"))
    return out


def gemm_chain(hidden: int, rows: int, steps: int, repeats: int, features: int = 20,
               actions: int = 5) -> float:
    """GFLOP/s of the bare matrix products one PGD step makes on ``rows`` rows, ``steps``
    times in one loop (the three forward products and the three of the input gradient, with
    random weights; no tanh, loss, projection or norm): the roofline of PGD's own shapes, which
    small products reach less well than the square one."""
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    w = [jax.random.normal(k[0], (features, hidden)), jax.random.normal(k[1], (hidden, hidden)),
         jax.random.normal(k[2], (hidden, actions))]
    x = jax.random.normal(k[3], (rows, features))

    @jax.jit
    def run(x):
        def body(_, x):
            h1 = x @ w[0]
            h2 = h1 @ w[1]
            g = (h2 @ w[2]) @ w[2].T
            g = g @ w[1].T
            return x + 1e-6 * (g @ w[0].T)  # a dependency from step to step, as PGD has

        return jax.lax.fori_loop(0, steps, body, x)

    run(x).block_until_ready()
    med = _median(lambda: run(x).block_until_ready(), repeats)
    return pgd_flops(hidden, rows, steps, features, actions) / med / 1e9


def _median(f: Callable[[], object], repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _pgd(cfg: BatchingConfig, chunk: int | None = None, random_start: bool = False):
    """The paper's attacker as the rollouts run it (:func:`jaxguard.attacks.pgd_attack`), no
    random start unless asked (the peers' comparison), optionally chunked."""
    pgd_cfg = attacks.PGDConfig(steps=cfg.steps, step_size=cfg.step_size,
                                random_start=random_start)
    return attacks.chunked(attacks.pgd_attack(pgd_cfg), chunk)


def _call(policy, attack, obs, target, eps, keys):
    return attacked_rollouts.attack_rows(policy, attack, obs, target, eps, keys)


def _block(policy, attack, obs, target, eps, keys):
    return _call(policy, attack, obs, target, eps, keys).block_until_ready()


# --------------------------------------------------------------------------- the parts


def throughput(cfg: BatchingConfig, policy, obs, target, roof: dict, log=pipeline.log
               ) -> list[dict]:
    """Per rows-per-call R of ``cfg.rows``: the median time of one call, obs·steps/s, GFLOP/s,
    the share of the roofline, the compile time and XLA's memory analysis of the program."""
    attack = _pgd(cfg)
    out = []
    for r in cfg.rows:
        row = _throughput_point(cfg, policy, attack, obs, target, r, roof)
        log(f"throughput: {r} rows: {row['obs_steps_per_s']:.3g} obs·steps/s, "
            f"{100 * row['roofline_share']:.1f} % of the roofline")
        out.append(row)
    return out


def _throughput_point(cfg, policy, attack, obs, target, r: int, roof: dict) -> dict:
    o, t = jnp.asarray(obs[:r]), jnp.asarray(target[:r])
    e, k = jnp.full(r, cfg.eps, jnp.float32), row_keys(cfg.seed, r)

    def call():
        return _call(policy, attack, o, t, e, k).block_until_ready()

    t0 = time.perf_counter()
    call()
    compile_s = time.perf_counter() - t0
    med = _median(call, cfg.repeats)
    gflops = pgd_flops(policy.hidden_size, r, cfg.steps) / med / 1e9
    gemm = gemm_chain(policy.hidden_size, r, cfg.steps, cfg.repeats)
    return {"rows": r, "median_s": med, "obs_steps_per_s": r * cfg.steps / med,
            "gflops": gflops, "roofline_share": gflops / roof["roofline_gflops"],
            "gemm_chain_gflops": gemm, "gemm_chain_share": gflops / gemm,
            "first_call_s": compile_s, **_memory(policy, attack, o, t, e, k)}


def _memory(policy, attack, o, t, e, k) -> dict:
    """XLA's memory analysis of the compiled call: argument, output and temporary bytes."""
    fn = attacked_rollouts._rows_fn(policy.actor, attack, False)
    try:
        m = fn.lower(policy.params["actor"], o, t, e, k).compile().memory_analysis()
    except Exception:  # noqa: BLE001 (a backend without the analysis)
        return {"temp_bytes": None, "argument_bytes": None, "output_bytes": None}
    return {"temp_bytes": int(m.temp_size_in_bytes),
            "argument_bytes": int(m.argument_size_in_bytes),
            "output_bytes": int(m.output_size_in_bytes)}


def dispatch_knee(rows: Sequence[dict], share: float = 0.9) -> int | None:
    """The smallest rows per call whose throughput reaches ``share`` of the curve's best: where
    the per-call overhead stops mattering."""
    if not rows:
        return None
    best = max(r["obs_steps_per_s"] for r in rows)
    return min(r["rows"] for r in rows if r["obs_steps_per_s"] >= share * best)


def axes(cfg: BatchingConfig, policy, obs, target, log=pipeline.log) -> list[dict]:
    """K budgets, or K restarts, on the batch axis (one call of K·N rows) against a loop of K
    calls of N rows; restarts also as :func:`jaxguard.attacks.restarts` (a BestOf of K attempts
    in one program, one after another)."""
    out = []
    for k in cfg.axis_counts:
        row = _axes_point(cfg, policy, obs[:cfg.axis_rows], target[:cfg.axis_rows], k)
        log(f"axes: K = {k}: budgets batch {row['eps_batch_s']:.3g} s vs loop "
            f"{row['eps_loop_s']:.3g} s; restarts batch {row['restarts_batch_s']:.3g}, loop "
            f"{row['restarts_loop_s']:.3g}, BestOf {row['restarts_best_of_s']:.3g} s")
        out.append(row)
    return out


def _axes_point(cfg, policy, o, t, k: int) -> dict:
    n = len(o)
    plain = _pgd(cfg)
    starts = _pgd(cfg, random_start=True)
    budgets = np.linspace(cfg.eps / k, cfg.eps, k).astype(np.float32)
    big_o, big_t = jnp.asarray(np.tile(o, (k, 1, 1))), jnp.asarray(np.tile(t, k))
    keys = row_keys(cfg.seed, k * n)
    small = [(jnp.asarray(o), jnp.asarray(t), jnp.full(n, b, jnp.float32),
              keys[i * n:(i + 1) * n]) for i, b in enumerate(budgets)]
    best = attacks.restarts(attacks.PGDConfig(steps=cfg.steps, step_size=cfg.step_size,
                                              random_start=True), n=k)
    e_n = jnp.full(n, cfg.eps, jnp.float32)
    e_big = jnp.asarray(np.repeat(budgets, n))
    e_same = jnp.full(k * n, cfg.eps, jnp.float32)
    runs = {
        "eps_batch": lambda: _call(policy, plain, big_o, big_t, e_big, keys),
        "eps_loop": lambda: [_call(policy, plain, *a) for a in small],
        "restarts_batch": lambda: _call(policy, starts, big_o, big_t, e_same, keys),
        "restarts_loop": lambda: [_call(policy, starts, a[0], a[1], e_n, a[3]) for a in small],
        "restarts_best_of": lambda: _call(policy, best, small[0][0], small[0][1], e_n,
                                          keys[:n]),
    }
    for f in runs.values():
        jax.block_until_ready(f())
    times = {name: [] for name in runs}
    for _ in range(cfg.repeats):  # alternating, so that load hits every variant alike
        for name, f in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            times[name].append(time.perf_counter() - t0)
    return {"k": k, "rows": n, **{f"{name}_s": float(np.median(v))
                                  for name, v in times.items()}}


def shapes(cfg: BatchingConfig, policy, obs, target, log=pipeline.log) -> dict:
    """Each row's attacked result in batches of every size M of ``cfg.shape_rows`` (the first M
    rows, per-row keys and random starts, as the rollouts): for each pair M < M2, whether the
    first M rows are the same bits in both, the fraction whose success flag differs, and the
    largest ℓ2 difference of their δ."""
    attack = _pgd(cfg, random_start=True)
    big = max(cfg.shape_rows)
    o, t = jnp.asarray(obs[:big]), jnp.asarray(target[:big])
    e, k = jnp.full(big, cfg.eps, jnp.float32), row_keys(cfg.seed, big)
    res = {m: np.asarray(_call(policy, attack, o[:m], t[:m], e[:m], k[:m]))
           for m in cfg.shape_rows}
    hit = {m: np.asarray(policy.act(jnp.asarray(x))) == np.asarray(target[:m])
           for m, x in res.items()}
    pairs = []
    for m in cfg.shape_rows:
        for m2 in cfg.shape_rows:
            if m2 <= m:
                continue
            d = np.linalg.norm((res[m2][:m] - res[m]).reshape(m, -1), axis=1)
            pairs.append({"rows": m, "inside": m2, "same_bits": bool(np.array_equal(
                res[m2][:m], res[m])), "success_flips": float(np.mean(hit[m2][:m] != hit[m])),
                "max_delta_diff": float(d.max())})
    same = sum(p["same_bits"] for p in pairs)
    log(f"shapes: {same} of {len(pairs)} batch-size pairs give the same bits")
    return {"eps": cfg.eps, "pairs": pairs}


def chunking(cfg: BatchingConfig, policy, obs, target, log=pipeline.log) -> list[dict]:
    """One batch of ``cfg.chunk_rows`` rows, unchunked (C = None) and in chunks of every C of
    ``cfg.chunks``: the median call time (the variants alternating, so that load hits all
    alike), its ratio to one batch, and whether rows 0–63 alone and rows 64–199 alone are the
    same bits as inside the batch."""
    n = cfg.chunk_rows
    o, t = jnp.asarray(obs[:n]), jnp.asarray(target[:n])
    e, k = jnp.full(n, cfg.eps, jnp.float32), row_keys(cfg.seed, n)
    parts = [(0, min(64, n)), (min(64, n - 1), min(200, n))]
    variants = {c: _pgd(cfg, c, random_start=True) for c in (None, *cfg.chunks)}
    same = {}
    for c, attack in variants.items():  # the bits, and every program compiled before timing
        full = np.asarray(_call(policy, attack, o, t, e, k))
        same[c] = [bool(np.array_equal(full[a:b], np.asarray(
            _call(policy, attack, o[a:b], t[a:b], e[a:b], k[a:b])))) for a, b in parts]
    times = {c: [] for c in variants}
    for _ in range(cfg.repeats):
        for c, attack in variants.items():
            t0 = time.perf_counter()
            _block(policy, attack, o, t, e, k)
            times[c].append(time.perf_counter() - t0)
    base = float(np.median(times[None]))
    out = []
    for c in variants:
        med = float(np.median(times[c]))
        out.append({"chunk": c, "rows": n, "median_s": med, "cost": med / base,
                    "same_bits_alone": same[c], "parts": [list(p) for p in parts]})
        log(f"chunking: C = {c}: {med / base:.2f}× one batch, rows alone the same bits: "
            f"{same[c]}")
    return out


def closed_loop(cfg: BatchingConfig, policy, log=pipeline.log) -> list[dict]:
    """The rollouts' view: the speed attack's cells of ``cfg.closed_eps`` driven alone (64
    rows a step) and inside the sweep's group of all 11 budgets (704 rows), on the same
    ``closed_episodes`` evaluation-stream episodes, one batch a step and in chunks of
    ``closed_chunk``: how many episodes end differently (crash or length) and whether every
    record is the same bits."""
    from jaxguard import seeds
    from jaxguard.attacked_rollouts import Condition

    if not cfg.closed_episodes:
        return []
    first = seeds.stream_start("evaluation", cfg.seed)
    grid_eps = [float(e) for e in pipeline.DEFAULT_EPS[1:]]
    conds = [Condition("speed", e) for e in grid_eps]
    pgd_cfg = attacks.PGDConfig(steps=cfg.steps, step_size=cfg.step_size)
    out = []
    for chunk in (None, cfg.closed_chunk):
        attack = attacks.chunked(attacks.pgd_attack(pgd_cfg), chunk)
        t0 = time.time()
        grid = attacked_rollouts.run_conditions(policy, conds, cfg.closed_episodes, seed=first,
                                                attack=attack)
        grid_s = time.time() - t0
        for e in cfg.closed_eps:
            t0 = time.time()
            (alone,) = attacked_rollouts.run_conditions(policy, [Condition("speed", float(e))],
                                                        cfg.closed_episodes, seed=first,
                                                        attack=attack)
            g = grid[grid_eps.index(float(e))]
            ends = (alone["crashed"] != g["crashed"]) | (alone["length"] != g["length"])
            differ = [k for k in alone if not np.array_equal(alone[k], g[k], equal_nan=True)]
            row = {"chunk": chunk, "eps": float(e), "episodes": cfg.closed_episodes,
                   "end_differently": int(ends.sum()), "fields_differ": differ,
                   "crash_rate_alone": float(alone["crashed"].mean()),
                   "crash_rate_in_group": float(g["crashed"].mean()),
                   "group_s": round(grid_s, 2), "alone_s": round(time.time() - t0, 2)}
            log(f"closed loop: speed@{e:g}, C = {chunk}: {row['end_differently']} of "
                f"{row['episodes']} episodes end differently alone; fields that differ: "
                f"{differ or 'none'}")
            out.append(row)
    return out


# --------------------------------------------------------------------------- the peers


def torch_actor(policy, freeze: bool = True):
    """The policy's actor as a ``torch.nn`` module with the same weights (flatten, two tanh
    layers, logits), in eval mode; ``freeze``: no gradient for the weights."""
    import torch

    p = policy.params["actor"]
    h = policy.hidden_size
    d = int(np.prod(policy.obs_shape))
    net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(d, h), torch.nn.Tanh(),
                              torch.nn.Linear(h, h), torch.nn.Tanh(), torch.nn.Linear(h, 5))
    with torch.no_grad():
        for layer, name in zip((net[1], net[3], net[5]), ("dense1", "dense2", "logits")):
            layer.weight.copy_(torch.from_numpy(np.asarray(p[name]["kernel"]).T.copy()))
            layer.bias.copy_(torch.from_numpy(np.asarray(p[name]["bias"]).copy()))
    net.eval()
    if freeze:
        for q in net.parameters():
            q.requires_grad_(False)
    return net


def contender_fns(cfg: BatchingConfig, policy, obs, target) -> dict[str, Callable]:
    """``{name: () -> x_adv (N, 5, 4) numpy}`` for jaxguard and each asked-for peer, all on
    ``obs``, ``target``, ``cfg.eps``, ``cfg.steps`` and α, from x itself (no random start), each
    at its best settings: Foolbox on the jitted model and on the frozen torch module, ART's
    ``ProjectedGradientDescent`` (ℓ2, targeted, its batch the whole batch), torchattacks'
    ``PGDL2`` (targeted by label; the box mapped to its [0, 1] by its normalisation)."""
    n = len(obs)
    jo, jt = jnp.asarray(obs), jnp.asarray(target)
    e, k = jnp.full(n, cfg.eps, jnp.float32), row_keys(cfg.seed, n)
    ours_attack = _pgd(cfg)
    fns: dict[str, Callable] = {
        "jaxguard": lambda: np.asarray(_call(policy, ours_attack, jo, jt, e, k))}
    need_torch = any(c != "foolbox_jax" for c in cfg.contenders)
    if need_torch:
        import torch

        torch.set_num_threads(cfg.threads or os.cpu_count() or 1)
        net = torch_actor(policy)
        tx, tt = torch.from_numpy(obs), torch.from_numpy(target).long()
    for name in cfg.contenders:
        if name in ("foolbox_jax", "foolbox_torch"):
            import foolbox as fb

            fb_attack = fb.attacks.L2PGD(steps=cfg.steps, abs_stepsize=cfg.step_size,
                                         random_start=False)
            if name == "foolbox_jax":
                model = fb.JAXModel(jax.jit(policy.logits), bounds=(-1.0, 1.0))
                crit = fb.criteria.TargetedMisclassification(jt)

                def run(m=model, c=crit, a=fb_attack):
                    _, x, _ = a(m, jo, c, epsilons=cfg.eps)
                    return np.asarray(x)
            else:
                model = fb.PyTorchModel(net, bounds=(-1.0, 1.0))
                crit = fb.criteria.TargetedMisclassification(tt)

                def run(m=model, c=crit, a=fb_attack):
                    _, x, _ = a(m, tx, c, epsilons=cfg.eps)
                    return x.numpy()
            fns[name] = run
        elif name == "art":
            from art.attacks.evasion import ProjectedGradientDescent
            from art.estimators.classification import PyTorchClassifier

            clf = PyTorchClassifier(net, loss=torch.nn.CrossEntropyLoss(),
                                    input_shape=tuple(policy.obs_shape), nb_classes=5,
                                    clip_values=(-1.0, 1.0), device_type="cpu")
            art_attack = ProjectedGradientDescent(clf, norm=2, eps=cfg.eps,
                                                  eps_step=cfg.step_size, max_iter=cfg.steps,
                                                  targeted=True, num_random_init=0,
                                                  batch_size=n, verbose=False)
            onehot = np.eye(5, dtype=np.float32)[target]
            fns[name] = lambda a=art_attack, y=onehot: a.generate(obs, y=y)
        elif name == "torchattacks":
            import torchattacks

            # torchattacks works on images in [0, 1] of shape (N, C, H, W): the observation as
            # one channel, and its [-1, 1] box as [0, 1] (x = 2u − 1), so ε and α halve
            class Unit(torch.nn.Module):
                def __init__(self, inner):
                    super().__init__()
                    self.inner = inner

                def forward(self, u):
                    return self.inner((2 * u - 1)[:, 0])

            ta = torchattacks.PGDL2(Unit(net).eval(), eps=cfg.eps / 2, alpha=cfg.step_size / 2,
                                    steps=cfg.steps, random_start=False)
            ta.set_mode_targeted_by_label(quiet=True)
            u = ((tx + 1) / 2)[:, None]

            def run(a=ta, u=u):
                return (2 * a(u, tt) - 1)[:, 0].detach().numpy()

            fns[name] = run
    return fns


def contenders(cfg: BatchingConfig, policy, obs, target, log=pipeline.log) -> list[dict]:
    """Per rows of ``cfg.contender_rows``: each contender's median time (alternating, after a
    warm-up), its speed relative to jaxguard, and the fraction of rows whose success flag agrees
    with jaxguard's (and the largest ℓ2 distance of their results)."""
    out = []
    for r in cfg.contender_rows:
        o, t = obs[:r], target[:r]
        fns = contender_fns(cfg, policy, o, t)
        results = {name: f() for name, f in fns.items()}  # warm-up (and compilation)
        times = {name: [] for name in fns}
        for _ in range(cfg.repeats):
            for name, f in fns.items():
                t0 = time.perf_counter()
                f()
                times[name].append(time.perf_counter() - t0)
        hit = {name: np.asarray(policy.act(jnp.asarray(x, jnp.float32))) == t
               for name, x in results.items()}
        med = {name: float(np.median(v)) for name, v in times.items()}
        for name in fns:
            d = np.linalg.norm((results[name] - results["jaxguard"]).reshape(r, -1), axis=1)
            out.append({"rows": r, "contender": name, "median_s": med[name],
                        "obs_steps_per_s": r * cfg.steps / med[name],
                        "vs_jaxguard": med[name] / med["jaxguard"],
                        "success_rate": float(hit[name].mean()),
                        "success_agreement": float(np.mean(hit[name] == hit["jaxguard"])),
                        "max_result_diff": float(d.max())})
        log(f"contenders at {r} rows: " + ", ".join(
            f"{x['contender']} {x['vs_jaxguard']:.2f}×" for x in out if x["rows"] == r))
    return out


# --------------------------------------------------------------------------- the study


def run(cfg: BatchingConfig, policy, out: Path, *, policy_sha256: str | None = None,
        log=pipeline.log) -> dict:
    """Every part of the study (module docstring) on ``policy``; writes results.json, the
    figures and REPORT.md into ``out`` and returns the results."""
    cfg = validate(cfg)
    missing = missing_contenders(cfg.contenders)
    if missing:
        raise ConfigError("contenders", " not installed: " + "; ".join(
            f"{n}: {how}" for n, how in missing.items()))
    t_start = time.time()
    n = max(max(cfg.rows), cfg.axis_rows * max(cfg.axis_counts), max(cfg.shape_rows),
            cfg.chunk_rows, max(cfg.contender_rows))
    obs, target = driving_rows(policy, n, cfg.seed)
    roof = matmul_roofline()
    log(f"roofline: {roof['roofline_gflops']:.1f} GFLOP/s fp32 matmul")
    timings = {}
    parts = {}
    for name, fn in (("throughput", lambda: throughput(cfg, policy, obs, target, roof, log)),
                     ("axes", lambda: axes(cfg, policy, obs, target, log)),
                     ("shapes", lambda: shapes(cfg, policy, obs, target, log)),
                     ("chunking", lambda: chunking(cfg, policy, obs, target, log)),
                     ("closed_loop", lambda: closed_loop(cfg, policy, log)),
                     ("contenders", lambda: contenders(cfg, policy, obs, target, log))):
        t0 = time.time()
        parts[name] = fn()
        timings[name] = round(time.time() - t0, 2)
    res = {"meta": {"config": _config_dict(cfg), "policy_sha256": policy_sha256,
               "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                           "processor": platform.processor()},
               "roofline": roof, "wall_s": round(time.time() - t_start, 2),
               "part_wall_s": timings, "versions": _versions()},
           **parts, "dispatch_knee_rows": dispatch_knee(parts["throughput"])}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from jaxguard.reports import batching as report

    report.write_outputs(res, out)
    return res


def _config_dict(cfg: BatchingConfig) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()}


def _versions() -> dict:
    import importlib.metadata as md

    v = files.versions()
    for dist in ("foolbox", "adversarial-robustness-toolbox", "torchattacks", "torch"):
        try:
            v[dist] = md.version(dist)
        except md.PackageNotFoundError:
            v[dist] = None
    return v
