"""State-adversarial PPO's smoothness regulariser (Zhang et al. 2020, "Robust Deep RL against
Adversarial Perturbations on State Observations", SA-PPO).

SA-PPO adds to the PPO loss ``κ · mean_x max_{‖δ‖₂ ≤ ε} KL(π(·|x) ‖ π(·|x + δ))``: a policy whose
action distribution barely moves inside the ε-ball around every visited state cannot be steered
by an observation attacker of that budget. Here the inner maximisation is the project's one PGD
loop (:func:`jaxguard.attacks.pgd`) on the loss ``−KL`` (it descends), in the attacks' own units:
the ℓ2 ball in the normalised observation space, clipped to the box (-1, 1).

Two choices follow the SA-PPO reference code (``get_state_kl_bound_sgld``, which detaches the
clean action means and evaluates the network at a detached perturbed state):

* the clean distribution π(·|x) is a fixed target (stop-gradient): the regulariser pulls the
  perturbed output towards it and leaves the clean policy to the PPO loss, so smoothness is not
  bought by flattening π(·|x) itself;
* δ* is found with the parameters stop-gradient'ed and then held fixed: the outer gradient
  flows through π(·|x + δ*) only, never back through the PGD iterations (Danskin's theorem: the
  gradient of a max is the gradient at the maximiser).

The reference maximises with sign-gradient (ℓ∞) SGLD steps; this module keeps the ℓ2 geometry
of the project's attacks, so a policy trained at ε is regularised against the attacker it is
later evaluated on (``geometry``: a threat model's, ε in its units and only its entries moved).
The random start matters: at δ = 0 the KL is at its minimum (0) and its gradient vanishes, so
PGD started at x would not move.

A base policy made for randomized smoothing (:mod:`jaxguard.smoothing`) needs its decision to
hold under the smoothing noise, not only under the worst case in a ball: :func:`noise_regulariser`
is ``E_η KL(sg π(x) ‖ π(x + η))`` with η exactly the smoothing's noise
(:func:`jaxguard.smoothing.draw_noise`: σ in the threat model's units, only on the entries it
may touch), a few draws per state (Gaussian data augmentation, Cohen et al. 2019, as a
consistency loss to the clean output rather than a second PPO batch).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxguard import attacks, smoothing, threats

# ``logits_fn(params, obs (R, 5, 4)) -> logits (R, A)``: the actor, parameters explicit so the
# regulariser can stop their gradient in the inner maximisation and keep it in the outer loss.
ParamLogitsFn = Callable[[Any, jax.Array], jax.Array]


def eps_at(update: int, num_updates: int, eps: float, warmup: float) -> float:
    """ε_train of update ``update`` (0-based) of ``num_updates``: a linear ramp from 0 that
    reaches ``eps`` at the last update of the first ``warmup`` fraction of training and stays
    there (``warmup = 0``: ``eps`` from the first update). Counted from 1 as SA-PPO's scheduler
    does, so no update is spent at ε = 0."""
    ramp = max(1, round(warmup * num_updates))
    return float(eps) * min(1.0, (update + 1) / ramp)


def policy_kl(logits_p: jax.Array, logits_q: jax.Array) -> jax.Array:
    """Per-row KL(softmax(p) ‖ softmax(q)) of logits (R, A) -> (R,)."""
    logp, logq = jax.nn.log_softmax(logits_p), jax.nn.log_softmax(logits_q)
    return jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)


def kl_objective(logits_fn: Callable[[jax.Array], jax.Array],
                 clean_logits: jax.Array) -> attacks.LossFn:
    """The inner maximisation as a PGD loss hook: ``−KL(π(x) ‖ π(x'))`` per row (PGD descends
    it). Its success flag is never set: the maximiser runs all its steps."""

    def loss_fn(x):
        kl = policy_kl(clean_logits, logits_fn(x))
        return -kl, jnp.zeros(kl.shape, bool)

    return loss_fn


def worst_case_obs(logits_fn: Callable[[jax.Array], jax.Array], obs: jax.Array, eps: jax.Array,
                   key: jax.Array, *, steps: int, step_size: float,
                   bounds: tuple[float, float] = (-1.0, 1.0),
                   geometry: threats.Geometry | None = None) -> jax.Array:
    """x + δ* with δ* ≈ argmax_{‖δ‖₂ ≤ ε} KL(π(x) ‖ π(x + δ)), for ``obs (R, 5, 4)`` and one
    scalar ``eps`` (traced: a schedule does not recompile), by :func:`attacks.pgd` from a uniform
    random start in the ball (drawn from ``key``), ``steps`` steps of ``step_size · ε`` each (a
    step relative to ε, so the ramp of ε scales the search with it; at ε = 0 it returns ``obs``
    exactly). ``geometry``: a threat model's (ε in its units, its threat set and steepest
    step); None: the paper's ℓ2 ball in normalised units. Traceable; the caller jits and stops
    gradients."""
    rows = obs.shape[0]
    eps_rows = jnp.full((rows,), eps, jnp.float32)
    clean = logits_fn(obs)
    # pgd's random start takes N(0, I) draws of dimension D + 2 (uniform in the ball)
    noise = jax.random.normal(key, (rows, obs[0].size + 2))
    return attacks.pgd(kl_objective(logits_fn, clean), obs, eps_rows,
                       attacks.step_sizes(eps_rows, step_size, True), steps=steps,
                       bounds=bounds, noise=noise, geometry=geometry)


def regulariser(logits_fn: ParamLogitsFn, params: Any, obs: jax.Array, eps: jax.Array,
                key: jax.Array, *, steps: int, step_size: float,
                bounds: tuple[float, float] = (-1.0, 1.0),
                geometry: threats.Geometry | None = None) -> jax.Array:
    """SA-PPO's per-row regulariser KL(sg π_θ(x) ‖ π_θ(x + δ*)) (R,) with δ* from
    :func:`worst_case_obs` (in ``geometry``) on the stop-gradient'ed parameters, held fixed:
    differentiable in ``params`` through the perturbed branch only (see the module docstring
    for why)."""
    frozen = jax.lax.stop_gradient(params)
    x_adv = jax.lax.stop_gradient(worst_case_obs(
        lambda x: logits_fn(frozen, x), obs, eps, key, steps=steps, step_size=step_size,
        bounds=bounds, geometry=geometry))
    clean = jax.lax.stop_gradient(logits_fn(params, obs))
    return policy_kl(clean, logits_fn(params, x_adv))


def attacked_kl(logits_fn: Callable[[jax.Array], jax.Array], obs: jax.Array, eps: jax.Array,
                key: jax.Array, *, steps: int = 20, step_size: float = 0.25,
                bounds: tuple[float, float] = (-1.0, 1.0),
                geometry: threats.Geometry | None = None) -> tuple[jax.Array, jax.Array]:
    """The measure the regulariser trains down, for evaluating a policy: ``(KL(π(x) ‖ π(x +
    δ*)) (R,), x + δ* (R, 5, 4))`` with δ* from :func:`worst_case_obs` (default: 20 steps,
    twice the training default, so a policy is judged by a stronger search than it trained
    against). Traceable; no gradients intended."""
    x_adv = worst_case_obs(logits_fn, obs, eps, key, steps=steps, step_size=step_size,
                           bounds=bounds, geometry=geometry)
    return policy_kl(logits_fn(obs), logits_fn(x_adv)), x_adv


def noisy_obs(obs: jax.Array, key: jax.Array, sigma, draws: int,
              geometry: threats.Geometry | None = None) -> jax.Array:
    """``(R, draws, 5, 4)``: each row of ``obs (R, 5, 4)`` plus ``draws`` draws of the smoothing
    noise (:func:`jaxguard.smoothing.draw_noise`: σ in ``geometry``'s units on the entries it
    touches at that row, 0 elsewhere; not clipped to the box, as smoothing does not), row i's
    from ``split(key, R)[i]``. Traceable."""
    keys = jax.random.split(key, obs.shape[0])
    eta = jax.vmap(lambda k, x: smoothing.draw_noise(k, x, sigma, draws, geometry))(keys, obs)
    return obs[:, None] + eta


def noise_regulariser(logits_fn: ParamLogitsFn, params: Any, obs: jax.Array, key: jax.Array,
                      *, sigma, draws: int,
                      geometry: threats.Geometry | None = None) -> jax.Array:
    """The noise-stability regulariser per row (R,): ``mean_j KL(sg π_θ(x) ‖ π_θ(x + η_j))``
    over ``draws`` draws η_j of the smoothing noise (:func:`noisy_obs`) at each row of
    ``obs (R, 5, 4)``. The clean distribution is a fixed target, as in :func:`regulariser`: the
    noisy outputs are pulled towards it, so the greedy action the smoothed policy votes with
    holds under the noise its certificate is drawn from. Zero for a policy that ignores the
    touched entries; differentiable in ``params`` through the noisy branch only."""
    rows = obs.shape[0]
    x = noisy_obs(obs, key, sigma, draws, geometry).reshape(rows * draws, *obs.shape[1:])
    clean = jax.lax.stop_gradient(logits_fn(params, obs))
    noisy = logits_fn(params, x).reshape(rows, draws, -1)
    return jnp.mean(policy_kl(clean[:, None], noisy), axis=1)
