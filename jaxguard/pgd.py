"""Targeted ℓ2 PGD with Foolbox 3 ``L2PGD`` semantics, batched over samples and ε, .

There is ONE PGD loop, :func:`pgd`, and an attack objective is a loss handed to it (Foolbox's
``get_loss_fn``): the paper's targeted cross-entropy here, the detector-aware and
feature-matching objectives in :mod:`jaxguard.adaptive`, any later one alike. One step, per
sample (Foolbox's order, with its 1e-12 floors)::

    g = ∇x loss(x)                        # the paper: CE(logits(x), target)
    x = x − a · g / max(‖g‖₂, 1e-12)      # targeted: descend towards the target action
    x = x0 + (x − x0) · min(1, ε / max(‖x − x0‖₂, 1e-12))    # onto the ε-ball ...
    x = clip(x, lo, hi)                   # ... then the box

from ``x0`` or from the random start ``clip(x0 + ε·u)`` with ``u`` uniform in the unit ℓ2 ball,
for ``steps`` steps, returning the last iterate (the paper's attacker: no early stop) or, with
``keep_best``, each row's first successful iterate.

All rows of a batch are independent, so every condition of an experiment (attack × ε × state)
can share one call: :func:`pgd_l2_rows` takes a per-row ε, step and target; :func:`pgd_l2` is
the public front end (a scalar ε or a vector of K ε values, flattened into K·N rows rather than
vmapped, which on CPU turns K small matrix products into one large one). The batched rollouts
take an attack as an :data:`AttackFn` (:func:`pgd_attack` builds one from a config and an
objective), so they know no attacker.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import threats

LogitsFn = Callable[[jax.Array], jax.Array]

# --------------------------------------------------------------------------- the attacker's settings


@dataclass(frozen=True)
class PGDConfig:
    """The attacker's PGD settings (defaults: the paper's, see docs/attacks.md)."""

    steps: int = 20
    step_size: float = 0.1
    relative_step: bool = False
    random_start: bool = True
    bounds: tuple[float, float] = (-1.0, 1.0)

    def alpha(self, eps: jax.Array) -> jax.Array:
        """The step per row: ``α·ε`` with ``relative_step``, else the absolute ``α``."""
        return step_sizes(eps, self.step_size, self.relative_step)


PAPER_PGD = PGDConfig()
"""The paper's attacker's settings (a default other modules' signatures can name)."""


def step_sizes(eps: jax.Array, step_size, relative: bool) -> jax.Array:
    """PGD's step per row (R,): ``step_size · ε`` (Foolbox ``rel_stepsize``) or the absolute
    ``step_size`` (``abs_stepsize``, the paper's reading)."""
    return step_size * eps if relative else jnp.full_like(eps, step_size)


def row_noise(keys: jax.Array, dim: int) -> jax.Array:
    """The random-start draws ``N(0, I)`` of shape (R, dim + 2), one row per PRNG key
    ``keys (R, 2)``: a row's start does not depend on the batch it sits in."""
    return jax.vmap(lambda k: jax.random.normal(k, (dim + 2,)))(keys)


# --------------------------------------------------------------------------- losses

# A loss hook, as Foolbox's ``get_loss_fn`` hands one to its single gradient-descent loop:
# ``loss_fn(x (R, *S)) -> (per-row loss (R,), success (R,) bool)``. PGD descends the loss; the
# success flag is what ``keep_best`` keeps the first iterate of. Rows are independent.
LossFn = Callable[[jax.Array], tuple[jax.Array, jax.Array]]

# The agent as an attacker sees it: ``x (R, 5, 4) -> (logits (R, A), hidden z1 ‖ z2 (R, 2H))``.
Model = Callable[[jax.Array], tuple[jax.Array, jax.Array]]

# An objective builds the loss hook for a batch of targets: ``objective(model, target) -> LossFn``.
Objective = Callable[[Model, jax.Array], LossFn]


def row_norm(v: jax.Array) -> jax.Array:
    """ℓ2 norm of each row of ``v (R, D)``, kept as (R, 1)."""
    return jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))


def targeted_ce(logits: jax.Array, target: jax.Array) -> jax.Array:
    """Per-row cross-entropy of ``target`` under ``logits``.

    Written op for op as eagerpy's ``crossentropy`` (which Foolbox calls): PGD on a trained
    policy is chaotic once the target's probability rounds to 1 (the normalised gradient is
    then mostly round-off), so even an equivalent formula drifts from Foolbox's iterates.
    """
    logits = logits - jnp.max(logits, axis=-1, keepdims=True)
    picked = jnp.take_along_axis(logits, target[:, None], axis=-1)[:, 0]
    return jnp.log(jnp.sum(jnp.exp(logits), axis=-1)) - picked


def targeted_ce_objective(model: Model, target: jax.Array) -> LossFn:
    """The paper's objective: cross-entropy towards ``target``; success = the greedy action is
    the target (Foolbox's criterion)."""

    def loss_fn(x):
        logits, _ = model(x)
        return targeted_ce(logits, target), jnp.argmax(logits, axis=-1) == target

    return loss_fn


def logits_model(logits_fn: Callable[[jax.Array], jax.Array]) -> Model:
    """A :data:`Model` from a bare logits function (no hidden state: objectives that need one
    cannot run on it)."""
    return lambda x: (logits_fn(x), None)


def unit_ball_start(noise: jax.Array, dim: int) -> jax.Array:
    """Voelker et al.'s uniform sample of the unit ℓ2 ball in R^dim from N(0, I) draws of
    dimension dim + 2 (Foolbox's ``uniform_l2_n_balls``)."""
    return (noise / row_norm(noise))[:, :dim]


# --------------------------------------------------------------------------- the PGD loop


def random_start(x0: jax.Array, eps: jax.Array, noise: jax.Array,
                 bounds: tuple[float, float] = (-1.0, 1.0),
                 start_scale: jax.Array | None = None) -> jax.Array:
    """The paper attacker's random start ``clip(x0 + ε·u)`` (Foolbox's), for rows ``x0 (R, *S)``
    with budgets ``eps (R,)``, ``u`` uniform in the unit ℓ2 ball from ``noise (R, D + 2)``
    (:func:`unit_ball_start`), its radius shrunk per row by ``start_scale (R,)``. The same ops
    :func:`pgd` starts from, so an attacker that mixes starts per row (and hands them to
    :func:`pgd` as ``start``) reproduces this one's bits."""
    rows = x0.shape[0]
    flat0 = x0.reshape(rows, -1)
    eps_c = eps[:, None]
    radius = eps_c if start_scale is None else eps_c * start_scale[:, None]
    lo, hi = bounds
    return jnp.clip(flat0 + radius * unit_ball_start(noise, flat0.shape[1]), lo, hi
                    ).reshape(x0.shape)


def pgd(loss_fn: LossFn, x0: jax.Array, eps: jax.Array, alpha: jax.Array, *, steps: int,
        bounds: tuple[float, float] = (-1.0, 1.0), noise: jax.Array | None = None,
        start_scale: jax.Array | None = None, start: jax.Array | None = None,
        keep_best: bool = False, geometry: threats.Geometry | None = None) -> jax.Array:
    """The one step–project–clip loop (Foolbox's ``gradient_descent_base``), on any loss.

    Rows ``x0 (R, *S)`` with per-row budget ``eps (R,)`` and step ``alpha (R,)``; ``noise
    (R, D + 2)`` draws the random start (:func:`random_start`), ``start_scale (R,)`` shrinks its
    radius per row (0: start at x0); or ``start (R, *S)`` is the first iterate itself (an
    attacker's own guess, e.g. a learned model's prediction), projected onto the ε-ball around
    x0 (a row already inside it is kept as it is, to the bit) and clipped to ``bounds``; with
    neither, PGD starts at x0. Each of ``steps`` steps descends the ℓ2-normalised gradient
    of the per-row loss, projects onto the ε-ball around x0, then clips to ``bounds``. Returns
    the last iterate, or with ``keep_best`` each row's first iterate whose success flag was set
    (an attacker who can query its goal stops when it wins; rows that never succeed keep the
    last iterate). ``geometry``: a threat model's (:class:`jaxguard.threats.Geometry`): ε and
    α are then in its units, the step is its norm's steepest descent, the projection is onto
    its threat set (untouched entries stay x0's) and the random start is drawn there; None
    (the paper's threat model) is the loop above, Foolbox's, to the bit. Traceable; the
    caller jits.
    """
    shape = x0.shape
    rows = shape[0]
    lo, hi = bounds
    if start is not None:
        if noise is not None or start_scale is not None:
            raise ValueError("pass either start (the first iterate) or noise / start_scale (the "
                             "random start), not both")
        if tuple(start.shape) != tuple(shape):
            raise ValueError(f"start must have the shape of x0 {tuple(shape)}, got "
                             f"{tuple(start.shape)}")
    flat0 = x0.reshape(rows, -1)
    eps_c, alpha_c = eps[:, None], alpha[:, None]

    def total(flat):
        # rows are independent, so the gradient of the sum is the per-row gradient
        loss, ok = loss_fn(flat.reshape(shape))
        return jnp.sum(loss), ok

    grad = jax.grad(total, has_aux=True)
    if geometry is not None:
        return _pgd_threat(grad, geometry, x0, eps, alpha, steps, bounds, noise, start_scale,
                           start, keep_best)
    if start is not None:
        s = start.reshape(rows, -1).astype(flat0.dtype)
        d = s - flat0
        n = row_norm(d)
        # inside the ball the start is kept as it is: x0 + (s − x0) is not s to the bit, and an
        # attacker that hands in the paper's random start for some rows must get its iterates
        x = jnp.clip(jnp.where(n <= eps_c, s, flat0 + d * (eps_c / jnp.maximum(n, 1e-12))),
                     lo, hi)
    elif noise is None:
        x = flat0
    else:
        x = random_start(flat0, eps, noise, bounds, start_scale)

    def move(x, g):
        g = g / jnp.maximum(row_norm(g), 1e-12)
        x = x - alpha_c * g
        d = x - flat0
        x = flat0 + d * jnp.minimum(1.0, eps_c / jnp.maximum(row_norm(d), 1e-12))
        return jnp.clip(x, lo, hi)

    if not keep_best:
        x = jax.lax.fori_loop(0, steps, lambda _, x: move(x, grad(x)[0]), x)
        return x.reshape(shape)

    def step(_, carry):
        x, best, found = carry
        g, ok = grad(x)  # ok: does the iterate the gradient is taken at already succeed?
        best = jnp.where((ok & ~found)[:, None], x, best)
        return move(x, g), best, found | ok

    x, best, found = jax.lax.fori_loop(0, steps, step, (x, x, jnp.zeros(rows, bool)))
    return jnp.where(found[:, None], best, x).reshape(shape)


def _pgd_threat(grad, geometry, x0, eps, alpha, steps, bounds, noise, start_scale, start,
                keep_best):
    """:func:`pgd` in a threat model's geometry: step (:func:`jaxguard.threats.step`), project
    onto the threat set (:func:`jaxguard.threats.project`), clip to the box; on the rows'
    own shape (R, V, 4)."""
    shape, rows = x0.shape, x0.shape[0]
    lo, hi = bounds

    def flat_grad(x):
        g, ok = grad(x.reshape(rows, -1))
        return g.reshape(shape), ok

    if start is not None:
        x = jnp.clip(threats.project(geometry, x0, start.astype(x0.dtype), eps), lo, hi)
    elif noise is None:
        x = x0
    else:
        radius = eps if start_scale is None else eps * start_scale
        x = jnp.clip(threats.start(geometry, x0, radius, noise), lo, hi)

    def move(x, g):
        x = x - threats.step(geometry, g, alpha, x0)
        return jnp.clip(threats.project(geometry, x0, x, eps), lo, hi)

    if not keep_best:
        return jax.lax.fori_loop(0, steps, lambda _, x: move(x, flat_grad(x)[0]), x)

    def body(_, carry):
        x, best, found = carry
        g, ok = flat_grad(x)
        best = jnp.where((ok & ~found)[:, None, None], x, best)
        return move(x, g), best, found | ok

    x, best, found = jax.lax.fori_loop(0, steps, body, (x, x, jnp.zeros(rows, bool)))
    return jnp.where(found[:, None, None], best, x)


# --------------------------------------------------------------------------- the Foolbox front ends

def _check_common(obs, target, steps, bounds):
    if obs.ndim < 2:
        raise ValueError(f"obs must be a batch (N, ...), got shape {tuple(obs.shape)}")
    if tuple(target.shape) != (obs.shape[0],):
        raise ValueError(
            f"target must have shape ({obs.shape[0]},) (one action per observation), "
            f"got {tuple(target.shape)}"
        )
    if int(steps) < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    lo, hi = bounds
    if not lo < hi:
        raise ValueError(f"bounds must be (lo, hi) with lo < hi, got {bounds}")
    return float(lo), float(hi)


def _check_eps(eps: np.ndarray) -> None:
    if not np.all(np.isfinite(eps)) or np.any(eps < 0):
        raise ValueError(f"eps must be finite and >= 0, got {eps}")


@partial(jax.jit, static_argnames=("logits_fn", "steps", "relative_step", "random_start", "lo", "hi",
                                   "live"))
def _pgd_eps_list(logits_fn, obs, target, eps, key, step_size, *, steps, relative_step,
                  random_start, lo, hi, live):
    # ``live``: indices of the ε > 0. At ε = 0 PGD returns x exactly (the random start adds
    # 0·u and every projection scales the step by min(1, 0 / ‖d‖) = 0), so those runs are not
    # computed: one less K-th of the work for the paper's grid, with identical results.
    k_all, n = eps.shape[0], obs.shape[0]
    live_idx = jnp.asarray(live, jnp.int32)
    eps = eps[live_idx]
    k = len(live)
    alpha = step_sizes(eps, step_size, relative_step)
    noise = None
    if random_start:
        # Foolbox-JAX (eagerpy) splits its key once per ε and draws N(0, I) of shape (N, D + 2):
        # replaying that order makes the random start identical to Foolbox's for the same key.
        def split(carry, _):
            carry, sub = jax.random.split(carry)
            return carry, sub

        _, subs = jax.lax.scan(split, key, None, length=k_all)
        subs = subs[live_idx]
        dim = int(np.prod(obs.shape[1:]))
        noise = jax.vmap(lambda s: jax.random.normal(s, (n, dim + 2)))(subs).reshape(k * n, dim + 2)
    rows = jnp.broadcast_to(obs, (k, *obs.shape)).reshape(k * n, *obs.shape[1:])
    loss_fn = targeted_ce_objective(logits_model(logits_fn), jnp.tile(target, k))
    x = pgd(loss_fn, rows, jnp.repeat(eps, n), jnp.repeat(alpha, n), steps=steps, bounds=(lo, hi),
            noise=noise)
    out = jnp.broadcast_to(obs, (k_all, *obs.shape))
    return out.at[live_idx].set(x.reshape(k, *obs.shape)) if k else out


def pgd_l2(
    logits_fn: LogitsFn,
    obs,
    target,
    eps,
    *,
    steps: int = 20,
    step_size: float = 0.1,
    relative_step: bool = False,
    random_start: bool = True,
    bounds: tuple[float, float] = (-1.0, 1.0),
    key: jax.Array | None = None,
) -> jax.Array:
    """Targeted ℓ2 PGD (Foolbox 3 ``L2PGD`` semantics, docs/attacks.md).

    Args:
        logits_fn: any JAX-traceable ``obs (N, ...) -> logits (N, A)``. It is a static argument
            of the compiled attack: pass the same function object (e.g. ``policy.logits``) to
            reuse the compilation.
        obs: clean observations (N, ...), inside ``bounds``.
        target: target action per observation (N,).
        eps: a float (→ result (N, ...)) or a vector of K budgets (→ (K, N, ...)); each ε is an
            independent run with its own random start, as in Foolbox.
        steps: gradient steps (the paper: 20).
        step_size: α; absolute (the paper's reading, default) or a fraction of ε.
        relative_step: step ``α·ε`` instead of ``α``.
        random_start: start uniformly in the ε-ball (Foolbox's default) or at ``obs``.
        bounds: the box (the paper: the observation range [-1, 1]).
        key: PRNG key of the random start (default ``PRNGKey(0)``, eagerpy's default); per ε
            the key is split once, exactly as Foolbox-JAX does, so the same key gives Foolbox's
            random start.

    Returns:
        the last iterate, shape (N, ...) for a scalar ε or (K, N, ...) for K values.
    """
    obs = jnp.asarray(obs, jnp.float32)
    target = jnp.asarray(target, jnp.int32)
    lo, hi = _check_common(obs, target, steps, bounds)
    eps_np = np.asarray(eps, np.float32)
    if eps_np.ndim > 1:
        raise ValueError(f"eps must be a float or a 1-D array of budgets, got shape {eps_np.shape}")
    _check_eps(eps_np)
    if key is None:
        key = jax.random.PRNGKey(0)
    live = tuple(int(i) for i in np.flatnonzero(np.atleast_1d(eps_np) > 0))
    out = _pgd_eps_list(logits_fn, obs, target, jnp.atleast_1d(jnp.asarray(eps_np)), key,
                        jnp.float32(step_size), steps=int(steps), relative_step=bool(relative_step),
                        random_start=bool(random_start), lo=lo, hi=hi, live=live)
    return out[0] if eps_np.ndim == 0 else out


@partial(jax.jit, static_argnames=("logits_fn", "steps", "relative_step", "random_start", "lo", "hi"))
def _pgd_rows_jit(logits_fn, obs, target, eps, key, step_size, *, steps, relative_step,
                  random_start, lo, hi):
    alpha = step_sizes(eps, step_size, relative_step)
    noise = None
    if random_start:
        dim = int(np.prod(obs.shape[1:]))
        if key.ndim == 1:  # one key for the batch: Foolbox's single (N, D + 2) draw
            noise = jax.random.normal(jax.random.split(key)[1], (obs.shape[0], dim + 2))
        else:  # one key per row: the row's start does not depend on the rest of the batch
            noise = row_noise(key, dim)
    return pgd(targeted_ce_objective(logits_model(logits_fn), target), obs, eps, alpha,
               steps=steps, bounds=(lo, hi), noise=noise)


def pgd_l2_rows(
    logits_fn: LogitsFn,
    obs,
    target,
    eps,
    *,
    steps: int = 20,
    step_size: float = 0.1,
    relative_step: bool = False,
    random_start: bool = True,
    bounds: tuple[float, float] = (-1.0, 1.0),
    key: jax.Array | None = None,
) -> jax.Array:
    """:func:`pgd_l2` with a budget per observation: ``eps (N,)`` → (N, ...).

    ``key`` is one PRNG key for the batch (split once, as Foolbox does for one ε) or a batch of
    keys (N, 2), one per row, which makes each row's random start independent of the batch it
    sits in (used by the batched rollouts).
    """
    obs = jnp.asarray(obs, jnp.float32)
    target = jnp.asarray(target, jnp.int32)
    lo, hi = _check_common(obs, target, steps, bounds)
    eps_np = np.asarray(eps, np.float32)
    if eps_np.shape != (obs.shape[0],):
        raise ValueError(f"eps must have shape ({obs.shape[0]},) (one per row), got {eps_np.shape}")
    _check_eps(eps_np)
    if key is None:
        key = jax.random.PRNGKey(0)
    key = jnp.asarray(key)
    if key.ndim == 2 and key.shape[0] != obs.shape[0]:
        raise ValueError(f"per-row keys must have shape ({obs.shape[0]}, 2), got {key.shape}")
    return _pgd_rows_jit(logits_fn, obs, target, jnp.asarray(eps_np), key, jnp.float32(step_size),
                         steps=int(steps), relative_step=bool(relative_step),
                         random_start=bool(random_start), lo=lo, hi=hi)


def success(logits_fn: LogitsFn, x_adv, target) -> jax.Array:
    """``argmax logits(x_adv) == target`` (Foolbox's success criterion), any leading axes."""
    return jnp.argmax(logits_fn(x_adv), axis=-1) == jnp.asarray(target)
