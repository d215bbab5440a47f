"""The pipeline every study stands on: streams, guard, breaking point, noise control, errors.

Each study (the sweep, the security and defences studies, the renderer) drives the same steps
before its own work, and they live here once:

* the budget grids (:data:`PAPER_EPS`, :data:`DEFAULT_EPS`, :data:`FINE_EPS`) and the seed
  streams a study draws its scenes from (:func:`seed_streams`: ``detector_fit``,
  ``calibration``, ``evaluation``, :mod:`jaxguard.seeds`), with the clean rollout of a stream
  (:func:`clean_call`, :func:`run_call`);
* the guard: detectors fitted on hidden states of the ``detector_fit`` stream
  (:func:`fit_detectors`), every received step of the ``calibration`` stream's drives scored
  (:func:`make_scorer`, :func:`score_trajectories`, :func:`calibration_scores`) and ρ set by any
  rule of :mod:`jaxguard.calibration` (:func:`calibrator`, :func:`calibrate`);
  :func:`fit_guards` is the three at once;
* the breaking point ε50 (:func:`jaxguard.metrics.eps50`, named here too): the smallest
  budget of the grid whose rate exceeds 50 %, strictly;
* the Gaussian-noise control of the same norm as an attack (:func:`noise_attack` as an attack
  in the rollouts, :func:`noise_in` in a threat model's geometry);
* one log line helper (:func:`log`) and one validation style: a study's checks raise
  :class:`ConfigError` naming the field, the bad value and what is allowed, and a command line
  turns it into argparse's exit 2 naming the flag (:func:`cli_errors`).
"""

from __future__ import annotations

import concurrent.futures
import functools
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import (
    attacked_rollouts,
    attacks,
    calibration,
    detectors,
    executors,
    guard,
    seeds,
    threats,
)
from jaxguard.cli import ConfigError, cli_errors  # noqa: F401 (the studies' validation style)
from jaxguard.metrics import (  # noqa: F401 (statistics of a curve: the studies' names for them)
    Eps50,
    eps50,
    eps50_interpolated,
)

# --------------------------------------------------------------------------- the grids

PAPER_EPS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
"""The paper's ℓ2 grid."""

DEFAULT_EPS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, *PAPER_EPS[1:])
"""The sweep's grid: the paper's and the small budgets below it, where the shipped agent
already breaks."""

FINE_EPS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 3.0)
"""The fine grid of the operating points (the security and defences studies' default): the
shipped agent crashes in half of its drives at ε = 0.02 under the speed attack, so a grid that
starts at 0.5 sees every detector only after the policy has long broken."""
QUICK_EPS = (0.0, 0.02, 0.1, 0.5, 3.0)
"""The sweep's ``--quick`` grid: a breaking point and both operating-curve budgets."""
WORLD_EPS = (0.0, 0.1, 0.2, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0)
"""The default grid of a threat model in world units (metres and m/s,
:mod:`jaxguard.threats`): from a tenth of a metre, below a good LiDAR detector's mean
translation error, to 10 m, over two car lengths; 0.5 and 3 are the operating curves'."""
WORLD_QUICK_EPS = (0.0, 0.2, 0.5, 3.0, 10.0)
"""``--quick``'s grid in world units."""


def grid(threat: str, quick: bool = False) -> tuple[float, ...]:
    """The default budgets of a study under the threat model named ``threat``: the paper's
    normalised grids (:data:`DEFAULT_EPS`, the quick one) for ``paper`` and any threat model
    in normalised units, the world grids for one in metres and m/s."""
    if threats.get(threat).world:
        return WORLD_QUICK_EPS if quick else WORLD_EPS
    return QUICK_EPS if quick else DEFAULT_EPS


# --------------------------------------------------------------------------- validation


# ConfigError and cli_errors live in jaxguard.cli (no JAX behind them, so that a front door that
# only steps simulators can use them); every study raises ConfigError from here.


def check_executor(executor: str, ray_address: str | None, workers: int | None,
                   block: int | None, chunk: int | None = None) -> None:
    """The executor fields every study with rollouts shares (:mod:`jaxguard.executors`):
    ConfigError unless ``executor`` is known, ``ray_address`` comes with ray, and ``workers``,
    ``block`` and ``chunk`` (:func:`jaxguard.attacked_rollouts.run_conditions`) are None or >= 1."""
    if executor not in executors.EXECUTORS:
        raise ConfigError("executor", f" must be one of {', '.join(executors.EXECUTORS)}, got "
                          f"{executor!r}")
    if ray_address and executor != "ray":
        raise ConfigError("ray_address", " needs --executor ray")
    for name, v in (("workers", workers), ("block", block), ("chunk", chunk)):
        if v is not None and v < 1:
            raise ConfigError(name, f" must be >= 1, got {v}")


# --------------------------------------------------------------------------- logging

Log = Callable[[str], None]


def log(line: str) -> None:
    """A :data:`Log` that prints to stderr, flushed (progress lines: stdout carries the
    results a command prints)."""
    print(line, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- the seed streams

STREAMS = ("detector_fit", "calibration", "evaluation")
"""The streams of a study: the detectors' training drives, the drives that set ρ, and the
evaluated ones (:mod:`jaxguard.seeds`)."""

CLEAN = [attacked_rollouts.Condition("none", 0.0)]
SCORING_THREADS = 2
"""Batches of the offline scoring in flight at once (:func:`score_trajectories`): the reference
machine's two cores."""


def seed_streams(seed: int, slots: int = seeds.WIDTH) -> dict[str, seeds.SeedRange]:
    """The slot seeds of :data:`STREAMS` for user seed ``seed``, ``slots`` wide each: disjoint,
    so the evaluated drives are neither those the detectors were fitted on nor those that set
    ρ (ValueError for a seed beyond the streams' span)."""
    return {name: seeds.stream_range(name, seed, slots) for name in STREAMS}


def clean_call(stream: str, episodes: int, seed: int, **kwargs) -> executors.Call:
    """The rollout of the first ``episodes`` clean episodes of the seed stream ``stream`` for
    user seed ``seed``; ``kwargs``: the rest of :func:`jaxguard.attacked_rollouts.run_conditions`'s
    arguments (what the records keep, the backend, the scenario, ...)."""
    return executors.Call(CLEAN, episodes, {"seed": seeds.stream_start(stream, seed), **kwargs})


def run_call(policy, call: executors.Call) -> list[dict[str, np.ndarray]]:
    """``call``'s records, run here (:func:`jaxguard.attacked_rollouts.run_conditions`), for a study
    that needs no executor."""
    return attacked_rollouts.run_conditions(policy, call.conditions, call.episodes, **call.kwargs)


# --------------------------------------------------------------------------- the guard


class FittedDetector(NamedTuple):
    """One detector fitted on clean hidden states: the StandardScaler (shared by every
    detector fitted with it), the detector, its fit time and its score of ``z (n, 2H)``."""

    scaler: Any
    detector: detectors.Detector
    fit_s: float
    score_fn: guard.ScoreFn


def fit_detectors(names: Sequence[str], z_fit: Any, seed: int) -> dict[str, FittedDetector]:
    """``{name: FittedDetector}`` on the clean hidden states ``z_fit (n, 2H)`` of the
    ``detector_fit`` stream (:func:`jaxguard.detectors.fit_detectors`: one scaler, the
    randomised detectors seeded ``seed``)."""
    fitted = detectors.fit_detectors(names, z_fit, seed)
    return {n: FittedDetector(s, d, t, guard.make_score_fn(s, d)) for n, (s, d, t)
            in fitted.items()}


def make_scorer(policy, score_fns: Mapping[str, guard.ScoreFn]) -> Callable:
    """A jitted ``x (B, 5, 4) -> scores (B, n_detectors)``: the agent's hidden state of each
    received observation, scored by every detector of ``score_fns`` (in its order)."""
    fns = list(score_fns.values())

    @jax.jit
    def scorer(x):
        z = policy.hidden(x)
        return jnp.stack([f(z) for f in fns], axis=1)

    return scorer


def score_trajectories(scorer: Callable, names: Sequence[str], obs_seq: np.ndarray,
                       batch: int = 1024) -> dict[str, np.ndarray]:
    """``{name: scores (E, T)}`` of received trajectories ``obs_seq (E, T, 5, 4)`` (NaN after each
    episode's end, where the scores are NaN too). Real steps are scored in batches of ``batch``
    rows (the last one padded), so the scorer compiles once whatever E."""
    obs_seq = np.asarray(obs_seq, np.float32)
    if obs_seq.ndim != 4 or obs_seq.shape[2:] != (5, 4):
        raise ValueError(f"obs_seq must have shape (E, T, 5, 4), got {obs_seq.shape}")
    real = ~np.isnan(obs_seq).any(axis=(2, 3))
    x = obs_seq[real]
    out = np.empty((len(x), len(names)), np.float32)

    def score(i: int) -> None:
        chunk = x[i:i + batch]
        pad = np.zeros((batch, *x.shape[1:]), np.float32)
        pad[:len(chunk)] = chunk
        out[i:i + len(chunk)] = np.asarray(scorer(pad))[:len(chunk)]

    # Two batches in flight from two threads: much of a detector's scoring (top-k, the
    # elementwise tails) runs on one core, so a second call fills the other (the same compiled
    # program on the same batches: the same bits, each written to its own rows)
    starts = range(0, len(x), batch)
    if len(starts) > 1:
        with concurrent.futures.ThreadPoolExecutor(SCORING_THREADS) as pool:
            list(pool.map(score, starts))
    else:
        for i in starts:
            score(i)
    scores = {}
    for j, name in enumerate(names):
        s = np.full(real.shape, np.nan, np.float32)
        s[real] = out[:, j]
        scores[name] = s
    return scores


def calibration_scores(policy, fitted: Mapping[str, FittedDetector], obs_seq: np.ndarray
                       ) -> dict[str, np.ndarray]:
    """``{detector: scores (E, T)}``: every step of the clean calibration drives ``obs_seq
    (E, T, 5, 4)`` scored by each detector of ``fitted``, all in one scorer (NaN after each
    drive's end)."""
    scorer = make_scorer(policy, {n: f.score_fn for n, f in fitted.items()})
    return score_trajectories(scorer, list(fitted), obs_seq)


# The calibration rules' registry lives with the rules (jaxguard.calibration: a new rule is an
# entry there); the studies' names for it stay.
SEQUENTIAL = calibration.SEQUENTIAL
CALIBRATIONS = calibration.CALIBRATIONS
STANDARDIZE_EVERY = calibration.STANDARDIZE_EVERY
calibrator = calibration.calibrator
calibrate = calibration.calibrate


class FittedGuard(NamedTuple):
    """A guard detector fitted on the ``detector_fit`` stream (:class:`FittedDetector`) with
    its scores on every step of the ``calibration`` stream's drives, ``calib_scores (E, T)``:
    enough to set ρ by any rule (:meth:`rule`)."""

    fitted: FittedDetector
    calib_scores: np.ndarray

    @property
    def score_fn(self) -> guard.ScoreFn:
        return self.fitted.score_fn

    def rule(self, mode: str, target: float) -> calibration.Calibration:
        """The calibrated rule ``mode`` at ``target`` (:func:`calibrate`)."""
        return calibrate(self.calib_scores, mode, target)


def fit_guards(policy, names: Sequence[str], z_fit: Any, calib_obs_seq: np.ndarray, seed: int
               ) -> dict[str, FittedGuard]:
    """Every detector of ``names`` fitted on the clean hidden states ``z_fit (n, 2H)`` of the
    ``detector_fit`` stream (:func:`fit_detectors`, seeded ``seed``) and scored on every step
    of the clean calibration drives ``calib_obs_seq (E, T, 5, 4)`` (:func:`calibration_scores`,
    one scorer for all)."""
    fitted = fit_detectors(names, z_fit, seed)
    scores = calibration_scores(policy, fitted, calib_obs_seq)
    return {n: FittedGuard(f, scores[n]) for n, f in fitted.items()}


# --------------------------------------------------------------------------- the noise control


def noise_attack(model, obs, target, eps, keys):
    """The control as an :data:`jaxguard.attacks.AttackFn` for the rollouts (it ignores the
    model and the target): Gaussian noise of ℓ2 norm exactly ``eps (n,)`` on each row of ``obs
    (n, 5, 4)``, then clipped to the box, drawn from the row's own key of ``keys (n, 2)``, so
    that a row's noise does not depend on the batch it runs in."""
    d = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 3), obs.shape[1:],
                                             obs.dtype))(keys)
    flat = d.reshape(obs.shape[0], -1)
    flat = flat / jnp.maximum(attacks.row_norm(flat), 1e-12) * eps[:, None]
    return jnp.clip(obs + flat.reshape(obs.shape), -1.0, 1.0)


def noise_in(geometry: threats.Geometry | None):
    """The noise control in a threat model's geometry, as an AttackFn: a Gaussian direction on
    the entries the threat model touches, of size exactly ``eps`` in its norm and units (ℓ2:
    the whole change; per vehicle: each touched vehicle's; box: ±ε on each touched entry),
    mapped back to the observation and clipped to the box; from the row's own key folded with
    3, as :func:`noise_attack`, which it is for the paper's threat model (None)."""
    if geometry is None:
        return noise_attack
    return _noise_in(geometry)


@functools.lru_cache(maxsize=16)
def _noise_in(geometry: threats.Geometry):
    scale = np.asarray(geometry.scale, np.float32)

    def attack(model, obs, target, eps, keys):
        u = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 3), obs.shape[1:],
                                                 obs.dtype))(keys) * geometry.entries(obs)
        e = eps[:, None, None]
        if geometry.norm == "box":
            u = jnp.sign(u) * e
        else:
            axes = -1 if geometry.norm == "vehicle" else (-2, -1)
            n = jnp.sqrt(jnp.sum(u * u, axis=axes, keepdims=True))
            u = jnp.where(n > 0, u / jnp.maximum(n, 1e-12), 0.0) * e
        return jnp.clip(obs + u / jnp.asarray(scale, obs.dtype), -1.0, 1.0)

    return attack
