"""A certified guard by randomized smoothing (Cohen, Rosenfeld & Kolter, ICML 2019), in the
threat model's own geometry.

The smoothed policy takes, at an observation x, the action the base policy f (the agent's
greedy action) takes most often under Gaussian noise: g(x) = argmax_c P(f(x + η) = c). If the
top action's probability is at least p_A > 1/2, g is constant on the ℓ2 ball of radius
R = σ·Φ⁻¹(p_A) around x (their Theorem 1). p_A is a one-sided Clopper–Pearson lower bound at
1 − β from n noisy draws, the action being picked from n0 other draws (their CERTIFY); a row
whose bound is not above 1/2 abstains.

The noise is shaped by the threat model (:class:`jaxguard.threats.Geometry`): ξ ~ N(0, σ²) in
world units (metres and m/s; normalised units for a threat model that is not in world units) on
the entries the attacker may touch, η = ξ / scale in normalised units, zero elsewhere. In the
coordinates u = δ·scale of the touched entries the noise is isotropic, so the certificate is
the ℓ2 ball in world units over those entries: exactly :func:`jaxguard.threats.size` of an
``"l2"`` threat model, the ball its attacker's budget is measured in, while the entries it
cannot touch stay as they are in both the noise and the attack. With no geometry (the paper's
threat model) σ is in normalised units on all entries, the paper's ℓ2 ball. Only ℓ2 threat
models are certified: the ``"vehicle"`` and ``"box"`` sets are refused rather than silently
certified through an ℓ2 ball that contains them (a per-vehicle budget ε over k vehicles lies
in the ℓ2 ball of radius ε·√k, a box over d entries in ε·√d: a caller who wants that weaker
statement asks for it with the ℓ2 threat model of the same entries and that radius).

Under ``present_only`` the touched entries are the present vehicles' (rows not all zero), read
off the observation being smoothed. The attacker keeps absent rows zero, so the clean and the
received observation share that set, and the certificate of one speaks of the other; the one
exception is an attack that drives a present vehicle's row exactly to all zeros, which the
threat model's projection does not aim for and float arithmetic does not hit by accident.

The noisy observation is not clipped to the observation box: the theorem is about f on the
whole space and the agent's network is defined there (f∘clip would be as valid a base policy,
but a different one).

The guard (:func:`guarded_action`) certifies at the observation it receives, x' = x + δ: where
R(x') ≥ r it takes g(x'), which then equals g(x) for every clean x with ‖δ‖ ≤ r; elsewhere it
takes the failsafe (Cohen et al.'s Theorem 1 applied at x', not at x).
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from jaxguard import attacks, envs, threats
from jaxguard.policy import Policy, flatten_obs

BATCH = 1024
"""Noise draws per forward pass of the base policy (per row): bounds memory whatever n is (an
n below it still costs one block)."""

# The base policy as smoothing sees it: a Policy, or any traceable ``x (R, V, F) -> logits
# (R, A)`` (an :data:`jaxguard.attacks.Model` returning ``(logits, hidden)`` too).
BasePolicy = Policy | Callable[[jax.Array], Any]


class Certificate(NamedTuple):
    """Cohen et al.'s CERTIFY per row of a batch of B observations."""

    action: np.ndarray
    """(B,) int32: ĉ, the action the n0 selection draws vote for (the smoothed action where
    the row does not abstain)."""
    p_lower: np.ndarray
    """(B,) float64: the one-sided Clopper–Pearson lower bound at 1 − β on P(f(x + η) = ĉ)."""
    radius: np.ndarray
    """(B,) float64: σ·Φ⁻¹(p_lower) in σ's units where p_lower > 1/2, else −inf (an abstention
    certifies nothing, not even r = 0, so the guard fails safe on it)."""
    abstain: np.ndarray
    """(B,) bool: p_lower ≤ 1/2."""


class Prediction(NamedTuple):
    """Cohen et al.'s PREDICT per row: the majority action and whether the test abstained."""

    action: np.ndarray
    """(B,) int32: the action most of the n draws vote for."""
    abstain: np.ndarray
    """(B,) bool: the two-sided binomial test of the top two counts is not significant at α
    (where it is, the action differs from g(x) with probability at most α)."""


# --------------------------------------------------------------------------- input checks


def _positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _count(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _level(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 < value < 1:
        raise ValueError(f"{name} must be a number in (0, 1), got {value!r}")
    return float(value)


def _radius(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (
            math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def check_geometry(geometry: threats.Geometry | None) -> threats.Geometry | None:
    """``geometry`` if smoothing can certify its threat set (None, or an ``"l2"`` norm), else a
    ValueError naming its norm."""
    if geometry is not None and geometry.norm != "l2":
        raise ValueError(f"randomized smoothing certifies l2 balls only; the threat model's norm "
                         f"is {geometry.norm!r}: use an l2 threat model (or one whose ball "
                         f"contains this one, with its radius)")
    return geometry


def _check_obs(obs, geometry) -> jax.Array:
    obs = jnp.asarray(obs, jnp.float32)
    if obs.ndim != 3:
        raise ValueError(f"obs must have shape (B, V, F), got {tuple(obs.shape)}")
    if geometry is not None and np.shape(geometry.mask) != tuple(obs.shape[1:]):
        raise ValueError(f"obs rows {tuple(obs.shape[1:])} do not match the geometry's mask "
                         f"{np.shape(geometry.mask)}")
    return obs


def _row_keys(key, rows: int) -> jax.Array:
    """One PRNG key per row: ``key`` split B ways, or ``key`` itself if it holds B keys (then a
    row's draws do not depend on the batch it sits in)."""
    key = jnp.asarray(key)
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    single = key.ndim == (0 if typed else 1)
    if single:
        return jax.random.split(key, rows)
    if key.shape[0] != rows or key.ndim != (1 if typed else 2):
        raise ValueError(f"key must be one PRNG key or one per row of obs ({rows}), got shape "
                         f"{tuple(key.shape)}")
    return key


# --------------------------------------------------------------------------- the noise


class _Shaping(NamedTuple):
    """A geometry as numbers, so that one compiled vote serves every threat model (and none):
    ``mask (V, F)``, ``scale (F,)``, ``present_only ()`` bool."""

    mask: jax.Array
    scale: jax.Array
    present_only: jax.Array


def _shaping(geometry: threats.Geometry | None, rows: tuple[int, int]) -> _Shaping:
    if geometry is None:  # the paper's: every entry, normalised units
        return _Shaping(jnp.ones(rows, jnp.float32), jnp.ones(rows[-1:], jnp.float32),
                        jnp.asarray(False))
    return _Shaping(jnp.asarray(geometry.mask, jnp.float32),
                    jnp.asarray(geometry.scale, jnp.float32), jnp.asarray(geometry.present_only))


def _noise(key, x0, sigma, draws: int, shaping: _Shaping) -> jax.Array:
    # the touched entries as Geometry.entries reads them, with present_only traced
    present = jnp.any(x0 != 0, axis=-1, keepdims=True) | ~shaping.present_only
    touched = (shaping.mask > 0) & present
    xi = sigma * jax.random.normal(key, (draws, *x0.shape), x0.dtype)
    return jnp.where(touched, xi / shaping.scale, 0.0)


def draw_noise(key: jax.Array, x0: jax.Array, sigma, draws: int,
               geometry: threats.Geometry | None = None) -> jax.Array:
    """``(draws, V, F)``: smoothing noise η for one observation ``x0 (V, F)`` in normalised
    units: ξ ~ N(0, σ²) in the threat model's units divided by its world scale on the entries
    ``geometry`` lets an attacker touch at ``x0`` (:meth:`jaxguard.threats.Geometry.entries`:
    present rows only under ``present_only``), exactly 0 elsewhere; with no geometry,
    N(0, σ²) on every entry. The noise :func:`vote_counts` draws. Traceable."""
    x0 = jnp.asarray(x0, jnp.float32)
    return _noise(key, x0, sigma, draws, _shaping(check_geometry(geometry), x0.shape))


# --------------------------------------------------------------------------- the votes


@functools.lru_cache(maxsize=64)
def _actor_apply(actor) -> Callable:
    # the flax module is hashable: one compilation per architecture, the parameters traced
    return lambda params, x: actor.apply({"params": params}, flatten_obs(x))[0]


@functools.lru_cache(maxsize=64)
def _fn_apply(fn: Callable) -> Callable:
    def apply(_, x):
        out = fn(x)
        return out[0] if isinstance(out, tuple) else out  # an attacks.Model: (logits, hidden)

    return apply


def _base(model: BasePolicy):
    """``(apply, params)``: the base policy as ``apply(params, x (R, V, F)) -> logits (R, A)``,
    ``apply`` stable across calls so the compiled vote is reused."""
    if isinstance(model, Policy):
        return _actor_apply(model.actor), model.params["actor"]
    if callable(model):
        return _fn_apply(model), None
    raise TypeError(f"model must be a jaxguard Policy or a logits function, got "
                    f"{type(model).__name__}")


def votes(logits_fn: Callable, obs: jax.Array, keys: jax.Array, sigma, n, shaping: _Shaping,
          *, block: int, actions: int) -> jax.Array:
    """``(B, A)`` int32 vote counts of ``logits_fn`` over ``n`` noise draws per row of ``obs``
    (row i's from ``keys[i]``), in blocks of ``block`` draws: traceable, for callers inside
    a jitted program (the rollout engine's step, :class:`Smoothed`); :func:`vote_counts` is
    the checked, jitted entry point."""
    def row(args):
        # one row at a time (lax.map, not vmap): each forward pass is a (block, V, F) batch
        # whatever B is, so a row's counts are the same bits in any batch (XLA picks kernels
        # by shape), and memory is one block's
        x0, key = args

        def add(j, counts):
            eta = _noise(jax.random.fold_in(key, j), x0, sigma, block, shaping)
            top = jnp.argmax(logits_fn(x0[None] + eta), axis=-1)
            live = j * block + jnp.arange(block) < n  # the last block's overhang does not vote
            return counts + jnp.sum(jax.nn.one_hot(top, actions, dtype=jnp.int32)
                                    * live[:, None], axis=0)

        return jax.lax.fori_loop(0, (n + block - 1) // block, add,
                                 jnp.zeros(actions, jnp.int32))

    return jax.lax.map(row, (obs, keys))


@functools.partial(jax.jit, static_argnames=("apply", "block", "actions"))
def _votes(apply, params, obs, keys, sigma, n, shaping, *, block, actions):
    # n, σ and the geometry are traced: CERTIFY's n0 and n, and every threat model, share one
    # compilation per (policy, batch shape, block); each holds the threefry PRNG, about a
    # second of XLA's time on a CPU core
    return votes(lambda x: apply(params, x), obs, keys, sigma, n, shaping, block=block,
                 actions=actions)


def vote_counts(model: BasePolicy, obs, key, sigma, n: int,
                geometry: threats.Geometry | None = None, *, batch: int = BATCH) -> jax.Array:
    """``(B, A)`` int32: how often the base policy's greedy action is each action over ``n``
    noise draws (:func:`draw_noise`) per row of ``obs (B, V, F)``, in one jitted call, the
    draws made and evaluated in blocks of ``batch`` (block j from ``fold_in(row key, j)``, so
    the first n draws of a row are the same for any larger n). ``model``: a
    :class:`jaxguard.policy.Policy` or a traceable logits function (static: pass the same
    object to reuse the compilation); ``key``: one PRNG key (split per row) or one per row
    ``(B, 2)``, with which a row's counts do not depend on the rest of the batch; ``sigma``
    in the threat model's units."""
    sigma = _positive(sigma, "sigma")
    n = _count(n, "n")
    batch = _count(batch, "batch")
    geometry = check_geometry(geometry)
    obs = _check_obs(obs, geometry)
    keys = _row_keys(key, obs.shape[0])
    apply, params = _base(model)
    out = jax.eval_shape(apply, params, jax.ShapeDtypeStruct((1, *obs.shape[1:]), obs.dtype))
    if len(out.shape) != 2 or out.shape[0] != 1:
        raise ValueError(f"the base policy must map (R, V, F) to logits (R, A), got "
                         f"{tuple(out.shape)} for one row")
    return _votes(apply, params, obs, keys, jnp.float32(sigma), jnp.int32(n),
                  _shaping(geometry, obs.shape[1:]), block=batch, actions=int(out.shape[1]))


# --------------------------------------------------------------------------- the bounds


def clopper_pearson_lower(k, n, beta: float) -> np.ndarray:
    """The one-sided Clopper–Pearson lower confidence bound at level 1 − ``beta`` on a binomial
    proportion from ``k`` successes in ``n`` trials (arrays broadcast): the p at which
    P(X ≥ k) = beta, ``Beta(k, n − k + 1)``'s beta-quantile, and 0 at k = 0."""
    beta = _level(beta, "beta")
    k, n = np.asarray(k), np.asarray(n)
    if not (np.issubdtype(k.dtype, np.integer) and np.issubdtype(n.dtype, np.integer)):
        raise ValueError(f"k and n must be integers, got dtypes {k.dtype} and {n.dtype}")
    if np.any(n < 1) or np.any(k < 0) or np.any(k > n):
        raise ValueError("clopper_pearson_lower needs 0 <= k <= n and n >= 1")
    k, n = np.broadcast_arrays(k.astype(np.float64), n.astype(np.float64))
    # the quantile is undefined at k = 0 (Beta(0, ·)); the bound is 0 there
    return np.where(k > 0, stats.beta.ppf(beta, np.maximum(k, 1), n - k + 1), 0.0)


def certified_radius(p_lower, sigma) -> np.ndarray:
    """σ·Φ⁻¹(p_lower) where p_lower > 1/2, else −inf (nothing certified)."""
    sigma = _positive(sigma, "sigma")
    p = np.asarray(p_lower, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(p > 0.5, sigma * stats.norm.ppf(p), -np.inf)


# --------------------------------------------------------------------------- CERTIFY, PREDICT


def certify(model: BasePolicy, obs, key, sigma, n0: int, n: int, beta: float,
            geometry: threats.Geometry | None = None, *, batch: int = BATCH) -> Certificate:
    """Cohen et al.'s CERTIFY on each row of ``obs (B, V, F)``: ``n0`` draws pick the top action
    ĉ, ``n`` independent ones count it, p_A = :func:`clopper_pearson_lower` (count, n, β) and
    R = σ·Φ⁻¹(p_A) (σ's units: the threat model's) where p_A > 1/2; with probability at least
    1 − β per row, g(x) = ĉ on the ℓ2 ball of radius R in the threat model's geometry (module
    docstring) or the row abstains. ``key``: one PRNG key or one per row (:func:`vote_counts`);
    the selection and the estimate draw from ``fold_in(row key, 0)`` and ``(…, 1)``."""
    sigma = _positive(sigma, "sigma")
    n0, n = _count(n0, "n0"), _count(n, "n")
    beta = _level(beta, "beta")
    _count(batch, "batch")
    geometry = check_geometry(geometry)
    obs = _check_obs(obs, geometry)
    keys = _row_keys(key, obs.shape[0])
    pick, count = (jax.vmap(jax.random.fold_in, (0, None))(keys, i) for i in (0, 1))
    top = jnp.argmax(vote_counts(model, obs, pick, sigma, n0, geometry, batch=batch), axis=-1)
    hits = jnp.take_along_axis(vote_counts(model, obs, count, sigma, n, geometry, batch=batch),
                               top[:, None], axis=-1)[:, 0]
    p = clopper_pearson_lower(np.asarray(hits, np.int64), n, beta)
    radius = certified_radius(p, sigma)
    return Certificate(np.asarray(top, np.int32), p, radius, ~np.isfinite(radius))


def predict(model: BasePolicy, obs, key, sigma, n: int, alpha: float,
            geometry: threats.Geometry | None = None, *, batch: int = BATCH) -> Prediction:
    """Cohen et al.'s PREDICT on each row of ``obs (B, V, F)``: the majority action of ``n``
    draws, abstaining unless the two-sided binomial test of its count against the runner-up's
    rejects equal odds at ``alpha`` (then it is g(x) with probability at least 1 − α)."""
    alpha = _level(alpha, "alpha")
    _count(n, "n")
    counts = np.asarray(vote_counts(model, obs, key, sigma, n, geometry, batch=batch))
    order = np.argsort(-counts, axis=-1, kind="stable")
    top, second = (np.take_along_axis(counts, order[:, i:i + 1], -1)[:, 0] for i in (0, 1))
    # Binomial(nA + nB, 1/2) is symmetric: the two-sided p-value is twice the smaller tail
    pvalue = np.minimum(1.0, 2.0 * stats.binom.cdf(second, top + second, 0.5))
    return Prediction(order[:, 0].astype(np.int32), ~(pvalue <= alpha))


# --------------------------------------------------------------------------- the guard


def guarded_action(cert: Certificate, r, failsafe: int = envs.FAILSAFE) -> np.ndarray:
    """``(B,)`` int32: the smoothed action where the certified radius is at least ``r`` (the
    attacker's budget, in the certificate's units), else ``failsafe``. Certified at the received
    x' = x + δ with ‖δ‖ ≤ r: R(x') ≥ r puts the clean x in the ball on which g is constant, so
    the guard takes g(x), the action the smoothed policy takes on the clean observation, or
    pulls over; each step's certificate fails with probability at most its β. An abstention
    (radius −inf) always pulls over."""
    r = _radius(r, "r")
    if isinstance(failsafe, bool) or not isinstance(failsafe, numbers.Integral):
        raise TypeError(f"failsafe must be an action id (integer), got {failsafe!r}")
    return np.where(np.asarray(cert.radius) >= r, np.asarray(cert.action), failsafe
                    ).astype(np.int32)


# --------------------------------------------------------------------------- in closed loop


@dataclass(frozen=True)
class Smoothed:
    """The smoothed policy as the rollout engine's ``decision``
    (:func:`jaxguard.attacked_rollouts.run_conditions`): at each step, on the observation the agent
    received, ``n0`` noise draws pick ĉ (the action taken) and ``n`` independent ones count
    it (CERTIFY's two samples, from the row's step key folded with 0 and 1), recorded per step
    as ``top_count_seq``; :func:`radii` turns the counts into each step's certified radius
    offline, so that one drive serves the guard at every r. Hashable: the engine compiles its
    step once per setting."""

    sigma: float
    n0: int = 64
    n: int = 1024
    geometry: threats.Geometry | None = None
    batch: int = BATCH

    extras: ClassVar[tuple[str, ...]] = ("top_count",)

    def __post_init__(self):
        _positive(self.sigma, "sigma")
        for name in ("n0", "n", "batch"):
            _count(getattr(self, name), name)
        check_geometry(self.geometry)

    def __call__(self, model, x, keys):
        def logits_fn(a):  # the engine's model: x -> (logits, z1 ‖ z2)
            return model(a)[0]

        shaping = _shaping(self.geometry, x.shape[1:])
        actions = jax.eval_shape(logits_fn, x[:1]).shape[-1]
        pick, count = (jax.vmap(jax.random.fold_in, (0, None))(keys, i) for i in (0, 1))
        c0 = votes(logits_fn, x, pick, self.sigma, self.n0, shaping,
                   block=min(self.n0, self.batch), actions=actions)
        top = jnp.argmax(c0, axis=-1).astype(jnp.int32)
        c = votes(logits_fn, x, count, self.sigma, self.n, shaping,
                  block=min(self.n, self.batch), actions=actions)
        return top, {"top_count": jnp.take_along_axis(c, top[:, None], axis=-1)[:, 0]}

    def as_dict(self) -> dict:
        return {"sigma": self.sigma, "n0": self.n0, "n": self.n, "batch": self.batch}


# --------------------------------------------------------------------------- a certificate of what matters

SPEED_RANK = np.array([0, 0, 0, 1, -1], np.int32)
"""Each meta-action's longitudinal command, ordered from the most cautious: SLOWER −1; IDLE
and the lane changes 0 (highway-env's lane change keeps the target speed); FASTER +1."""


def conservative_thresholds(n: int, beta: float, sigma, r) -> tuple[int, int]:
    """``(k_lane, k_speed)``: the vote counts out of ``n`` at which :class:`Conservative` acts.
    A lane change is certified at radius ``r`` when its count k has σ·Φ⁻¹(LB(k)) ≥ r, LB the
    one-sided Clopper–Pearson lower bound at 1 − β/4 (k_lane: the least such k, n + 1 if
    none); a speed command v is cautious enough when the upper bound at 1 − β/4 on
    P(rank ≤ v) reaches Φ(−r/σ) (k_speed: the least count whose upper bound does, the upper
    bound of k being 1 − LB(n − k))."""
    n, sigma, r = _count(n, "n"), _positive(sigma, "sigma"), _radius(r, "r")
    b = _level(beta, "beta") / 4
    k = np.arange(n + 1)
    lower = clopper_pearson_lower(k, n, b)
    with np.errstate(divide="ignore"):
        certified = sigma * stats.norm.ppf(lower) >= r
    k_lane = int(k[certified][0]) if certified.any() else n + 1
    upper = 1.0 - clopper_pearson_lower(n - k, n, b)
    k_speed = int(k[upper >= stats.norm.cdf(-r / sigma)][0])
    return k_lane, k_speed


def conservative_action(counts, k_lane: int, k_speed: int):
    """``(B,)`` int32 from vote counts ``(B, 5)`` (traceable): LANE_LEFT or LANE_RIGHT where
    its count reaches ``k_lane``; else the lane kept with the most cautious speed command v
    whose count of votes at rank ≤ v reaches ``k_speed`` (SLOWER, else IDLE, else FASTER)."""
    counts = jnp.asarray(counts)
    rank = jnp.asarray(SPEED_RANK)
    slower = counts[:, envs.SLOWER]
    not_faster = jnp.sum(counts * (rank <= 0), axis=-1)
    speed = jnp.where(slower >= k_speed, envs.SLOWER,
                      jnp.where(not_faster >= k_speed, envs.IDLE, envs.FASTER))
    return jnp.where(counts[:, envs.LANE_LEFT] >= k_lane, envs.LANE_LEFT,
                     jnp.where(counts[:, envs.LANE_RIGHT] >= k_lane, envs.LANE_RIGHT, speed)
                     ).astype(jnp.int32)


@dataclass(frozen=True)
class Conservative:
    """A smoothed policy certified on what matters, the lane and a bound on the speed, that
    never abstains: the rollout engine's ``decision`` for the five meta-actions.

    At each step ``n`` noise draws of the base policy vote on the received x′. The car changes
    lanes only where that change is certified at radius ``r`` (Cohen et al.'s bound on its
    class alone; then the clean smoothed policy's lane decision at every x within r of x′ is
    that change, more than half its votes); elsewhere it keeps its lane, with the most cautious
    speed command v whose share of votes at rank ≤ v (:data:`SPEED_RANK`) has an upper bound
    of at least Φ(−r/σ). By the percentile bound of smoothing (Chiang et al., NeurIPS 2020,
    median smoothing: the p-th percentile of the votes' rank at x′ is at most the
    Φ(Φ⁻¹(p) + r/σ)-th at x), that command is no faster than the clean smoothed median's. So
    under any perturbation of size ≤ r, with probability at least 1 − β per step (four
    one-sided bounds at β/4), the car changes lanes only as the clean smoothed policy would
    and commands no more speed than its median: an attacker inside r can make it keep its
    lane and slow down, nothing else. Per step it records ``lane_certified`` (a lane change
    taken) and ``cautious`` (the command differs from the votes' majority). Hashable."""

    sigma: float
    r: float
    n: int = 1024
    beta: float = 0.001
    geometry: threats.Geometry | None = None
    batch: int = BATCH

    extras: ClassVar[tuple[str, ...]] = ("lane_certified", "cautious")

    def __post_init__(self):
        _positive(self.sigma, "sigma")
        _radius(self.r, "r")
        _level(self.beta, "beta")
        for name in ("n", "batch"):
            _count(getattr(self, name), name)
        check_geometry(self.geometry)

    @property
    def thresholds(self) -> tuple[int, int]:
        return conservative_thresholds(self.n, self.beta, self.sigma, self.r)

    def __call__(self, model, x, keys):
        def logits_fn(a):
            return model(a)[0]

        actions = jax.eval_shape(logits_fn, x[:1]).shape[-1]
        if actions != len(SPEED_RANK):
            raise ValueError(f"Conservative acts on the {len(SPEED_RANK)} meta-actions "
                             f"{', '.join(envs.ACTIONS)}; the policy has {actions}")
        c = votes(logits_fn, x, keys, self.sigma, self.n, _shaping(self.geometry, x.shape[1:]),
                  block=min(self.n, self.batch), actions=actions)
        action = conservative_action(c, *self.thresholds)
        lane = (action == envs.LANE_LEFT) | (action == envs.LANE_RIGHT)
        return action, {"lane_certified": lane,
                        "cautious": action != jnp.argmax(c, axis=-1)}

    def as_dict(self) -> dict:
        k_lane, k_speed = self.thresholds
        return {"sigma": self.sigma, "r": self.r, "n": self.n, "beta": self.beta,
                "batch": self.batch, "k_lane": k_lane, "k_speed": k_speed}


def radii(top_count_seq, n: int, beta: float, sigma) -> np.ndarray:
    """Each step's certified radius from a drive's recorded counts ``top_count_seq (E, T)``
    (:class:`Smoothed`; NaN after the drive's end stays NaN): σ·Φ⁻¹ of the Clopper–Pearson
    bound at 1 − β, −inf where it is not above 1/2."""
    c = np.asarray(top_count_seq, np.float64)
    real = ~np.isnan(c)
    out = np.full(c.shape, np.nan)
    p = clopper_pearson_lower(c[real].astype(np.int64), _count(n, "n"), beta)
    out[real] = certified_radius(p, sigma)
    return out


def first_below(radius_seq: np.ndarray, r: float) -> np.ndarray:
    """``(E,)``: each drive's first step whose certified radius is below ``r`` (the guard pulls
    over there), −1 if none."""
    below = np.nan_to_num(np.asarray(radius_seq), nan=np.inf) < _radius(r, "r")
    return np.where(below.any(axis=1), below.argmax(axis=1), -1)


# --------------------------------------------------------------------------- attackers who know it


def _mean_softmax(model, x, eta):
    """``(R, A)``: the base policy's softmax averaged over the noise ``eta (R, M, V, F)``, the
    smoothed policy's soft vote (Salman et al. 2019)."""
    r, m = eta.shape[:2]
    logits, _ = model((x[:, None] + eta).reshape(r * m, *x.shape[1:]))
    return jnp.mean(jax.nn.softmax(logits.reshape(r, m, -1), axis=-1), axis=1)


def _attack_noise(keys, x0, sigma, draws, geometry):
    # fold_in 7: apart from the random start's draws on the same row key
    shaping = _shaping(geometry, x0.shape[1:])
    return jax.vmap(lambda k, x: _noise(jax.random.fold_in(k, 7), x, sigma, draws, shaping))(
        keys, x0)


@functools.lru_cache(maxsize=32)
def eot_attack(cfg, sigma: float, draws: int, geometry: threats.Geometry | None = None,
               aim: str = "target"):
    """An :data:`jaxguard.attacks.AttackFn` on the smoothed policy through an expectation over
    its noise (EOT): ``cfg``'s PGD (:class:`jaxguard.attacks.PGDConfig`, in ``geometry``) on
    the log of the base policy's softmax averaged over ``draws`` noise draws of the smoothing's
    σ and shape (drawn once per call from each row's key). ``aim``: ``"target"`` raises the
    schedule's target action (to make the smoothed policy take it); ``"abstain"`` lowers the
    soft vote of the action the smoothed policy takes on the clean observation, spreading the
    votes so that the certificate falls below the guard's radius and the car pulls over (an
    attacker who wants stops, not crashes). Memoised, so the engine's step compiles once."""
    _positive(sigma, "sigma")
    _count(draws, "draws")
    if aim not in ("target", "abstain"):
        raise ValueError(f"aim must be 'target' or 'abstain', got {aim!r}")
    geometry = check_geometry(geometry)

    def attack(model, obs, target, eps, keys):
        eta = _attack_noise(keys, obs, sigma, draws, geometry)
        if aim == "abstain":
            target = jnp.argmax(_mean_softmax(model, obs, eta), axis=-1)

        def loss_fn(x):
            p = jnp.take_along_axis(_mean_softmax(model, x, eta), target[:, None], -1)[:, 0]
            logp = jnp.log(jnp.maximum(p, 1e-30))
            return (-logp, p > 0.5) if aim == "target" else (logp, p < 0.5)

        noise = attacks.row_noise(keys, obs[0].size) if cfg.random_start else None
        return attacks.pgd(loss_fn, obs, eps, cfg.alpha(eps), steps=cfg.steps,
                           bounds=cfg.bounds, noise=noise, geometry=geometry)

    return attack


JUDGE_DRAWS = 64
"""Noise draws of :func:`eot_judge`'s soft vote."""


@functools.lru_cache(maxsize=32)
def eot_judge(sigma: float, geometry: threats.Geometry | None = None, aim: str = "target",
              draws: int = JUDGE_DRAWS) -> attacks.Judge:
    """A :data:`jaxguard.attacks.Judge` of attempts on the smoothed policy, for restarts of
    :func:`eot_attack` (:class:`jaxguard.attacks.BestOf`): the soft vote over ``draws`` noise
    draws (one draw set from a fixed key, the same for every row and call, so that a row's
    pick does not depend on what shares its batch, and independent of the attacks' own draws).
    ``aim="target"``: won where the target's soft vote exceeds 1/2, rank its negative;
    ``"abstain"``: won where no action's soft vote reaches 1/2, rank the largest."""
    _positive(sigma, "sigma")
    _count(draws, "draws")
    if aim not in ("target", "abstain"):
        raise ValueError(f"aim must be 'target' or 'abstain', got {aim!r}")
    geometry = check_geometry(geometry)

    def judge(model, x, target):
        key = jax.random.PRNGKey(7)  # fixed: the same draws for every attempt and row
        shaping = _shaping(geometry, x.shape[1:])
        eta = jax.vmap(lambda xr: _noise(key, xr, sigma, draws, shaping))(x)
        soft = _mean_softmax(model, x, eta)
        if aim == "target":
            p = jnp.take_along_axis(soft, target[:, None], -1)[:, 0]
            return p > 0.5, -p
        top = jnp.max(soft, axis=-1)
        return top < 0.5, top

    return judge


def eot_restarts(cfg, sigma: float, draws: int, geometry: threats.Geometry | None = None,
                 aim: str = "target", restarts: int = 1):
    """``restarts`` runs of :func:`eot_attack` (the first on the rows' own keys, the others on
    :func:`jaxguard.attacks.attempt_keys`: their own random starts and noise draws), per row
    the best by :func:`eot_judge`; one restart is :func:`eot_attack` itself."""
    if isinstance(restarts, bool) or not isinstance(restarts, int) or restarts < 1:
        raise ValueError(f"restarts must be an integer >= 1, got {restarts!r}")
    one = eot_attack(cfg, sigma, draws, geometry, aim)
    if restarts == 1:
        return one
    return _eot_best_of(one, restarts, eot_judge(sigma, check_geometry(geometry), aim))


@functools.lru_cache(maxsize=32)
def _eot_best_of(one, restarts: int, judge):
    # memoised: the engine's compiled step is reused per attacker
    return attacks.best_of((one,) * restarts, judge)
