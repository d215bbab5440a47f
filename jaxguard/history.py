"""History-aware attacks: an attacker who knows the temporal-consistency guard
(:mod:`jaxguard.consistency`) and remembers what it made the agent receive one step earlier.

The consistency guard scores a received observation x_t by its surprise under the one-step model
given the previous received observation x′_{t−1} and the action a_{t−1} the agent took on it.
The attacker chose x′_{t−1} itself, so at step t it knows every input of that score and can
solve, under the paper's ℓ2 budget and box,

    min_δ  CE(logits(x_t + δ), target) + λ · 1[t > 0] · p(surprise(x′_{t−1}, a_{t−1}, x_t + δ))

with p one of :data:`PENALTIES` (:func:`penalty`). The indicator is the guard's own rule: the
first step of an episode has no predecessor and scores 0, so there is nothing to hide there
(and the row's remembered observation is stale or zeros). It is an objective handed to the one
PGD loop :func:`jaxguard.attacks.pgd` through :func:`jaxguard.attacks.pgd_attack` (Foolbox's
loss hook): the same random start, steps, projection and box as the paper's attacker, so at
λ = 0 it IS the paper's attacker, bit for bit (:func:`history_attack` says how;
``tests/test_history.py``).

The rollouts carry each row's :class:`jaxguard.attacks.History` from step to step
(``jaxguard.campaign.run_conditions(..., history=True)``); everything here is per row and
traceable, one jitted call per step for all rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxguard import attacks
from jaxguard.consistency import ConsistencyGuard

PGD = attacks.PGDConfig(steps=50, step_size=0.05, relative_step=True)
"""The history-aware attacker's PGD: 50 steps of 0.05·ε. Not the paper's 20 steps of an
absolute 0.1, which at ε = 0.05 is twice the ball's radius: CE alone does not mind (its
minimum lies on the sphere and the projection lands there), but the surprise is a narrow
quadratic in x (per-feature clean residuals of 0.002 to 0.2, the ego's vy narrowest), and a
normalised step of 2ε overshoots its minimum at every iterate, so that the last iterate is
MORE surprising than the plain attack's (on 16 drives at ε = 0.05: a mean surprise of 30 to
50 against the plain attack's 4 to 6, and about 1 with these steps). Relative steps also keep the schedule the same at every ε."""
PENALTIES = ("raw", "log", "hinge")
KAPPA = 0.1
"""Margin of the hinge penalty, in units of σ below ρ (as :data:`jaxguard.adaptive.KAPPA`)."""


def penalty(s: jax.Array, form: str, rho: float = 1.0, sigma: float = 1.0) -> jax.Array:
    """The consistency term of the loss for surprises ``s (R,)``.

    ``"raw"``: s itself, the guard's score (about 1 on clean transitions). ``"log"``:
    log(1 + s), a soft standardisation: an attacked observation's surprise runs to hundreds
    (an ε-sized change on features whose clean residual is 1e-3 wide), and in raw units a
    λ that matters at s ≈ 1 swamps the CE term at s ≈ 100; the log puts the surprise on the
    scale of CE (a log-probability) at every size. ``"hinge"``: max((s − ρ)/σ + κ, 0), the
    adaptive attacker's form (:func:`jaxguard.adaptive.evasion_loss`): the term stops pulling
    once the score is κσ below the guard's threshold ρ, so the step then serves the target.
    """
    if form == "raw":
        return s
    if form == "log":
        return jnp.log1p(s)
    if form == "hinge":
        return jax.nn.relu((s - rho) / sigma + KAPPA)
    raise ValueError(f"form must be one of {PENALTIES}, got {form!r}")


@dataclass(frozen=True, eq=False)
class Consistent:
    """The history-aware attacker's objective: the guard it knows, λ, the penalty form
    (:func:`penalty`) and, for ``"hinge"``, the guard's threshold ρ and a spread σ."""

    guard: ConsistencyGuard
    lam: float
    form: str = "log"
    rho: float = 1.0
    sigma: float = 1.0

    def __post_init__(self):
        if not isinstance(self.guard, ConsistencyGuard):
            raise TypeError(f"guard must be a consistency.ConsistencyGuard, got "
                            f"{type(self.guard).__name__}")
        if self.form not in PENALTIES:
            raise ValueError(f"form must be one of {PENALTIES}, got {self.form!r}")
        for name in ("lam", "sigma"):
            v = float(getattr(self, name))
            if not (v >= 0 and v < float("inf")) or (name == "sigma" and v == 0):
                raise ValueError(f"{name} must be finite and {'> 0' if name == 'sigma' else '>= 0'}"
                                 f", got {getattr(self, name)!r}")

    def objective(self, history: attacks.History) -> attacks.Objective:
        """The loss hook for this step's rows (:func:`consistent_objective`)."""
        return consistent_objective(self.guard.surprise, self.lam, history, self.form,
                                    self.rho, self.sigma)


def weights(lam, history: attacks.History) -> jax.Array:
    """``(R,)``: each row's weight of the consistency term, λ where the row has a previous
    step in its episode, else 0 (the guard scores an episode's first step 0)."""
    return jnp.where(history.has_prev, jnp.asarray(lam, jnp.float32), 0.0)


def consistent_objective(surprise_fn, lam, history: attacks.History, form: str = "log",
                         rho: float = 1.0, sigma: float = 1.0) -> attacks.Objective:
    """CE(target) + λ·1[has_prev]·p(surprise(history.obs, history.action, x)) per row as a loss
    hook for :func:`jaxguard.attacks.pgd`; success = the greedy action is the target (as the
    paper's objective: the attacker cannot see the guard's per-episode verdict from one step).
    ``surprise_fn(obs_prev, act_prev, obs) -> (R,)``: :meth:`ConsistencyGuard.surprise`."""
    # λ masked per row, outside the loss: at λ = 0 or a first step the consistency term and its
    # gradient are exact zeros, and the row's loss is CE to the bit
    w = weights(lam, history)

    def objective(model, target):
        def loss_fn(x):
            logits, _ = model(x)
            s = surprise_fn(history.obs, history.action, x)
            return (attacks.targeted_ce(logits, target) + w * penalty(s, form, rho, sigma),
                    jnp.argmax(logits, axis=-1) == target)

        return loss_fn

    return objective


def history_attack(cfg: attacks.PGDConfig, consistent: Consistent) -> attacks.HistoryAttackFn:
    """The history-aware attacker as the batched rollouts take it (an
    :data:`jaxguard.attacks.HistoryAttackFn`): ``cfg``'s PGD, with the paper attacker's
    random start from each row's key, on ``consistent``'s objective for the step's history."""
    if not isinstance(consistent, Consistent):
        raise TypeError(f"consistent must be a history.Consistent, got "
                        f"{type(consistent).__name__}")

    plain = attacks.pgd_attack(cfg)

    def attack(model, obs, target, eps, keys, history):
        aware = attacks.pgd_attack(cfg, consistent.objective(history))
        # CE + 0·p is CE, and its gradient CE's, but XLA fuses the larger graph otherwise: the
        # gradient's reductions change order in the last bits, and PGD on a trained policy
        # amplifies them (measured: 1e-4 after 20 steps). So a batch in which no row weighs
        # the term (λ = 0, or every row at its episode's first step) runs the paper's attack
        # itself: λ = 0 IS the plain attacker, bit for bit. A row at its first step beside
        # rows that are not gets the same loss and, up to that round-off, the same x_adv.
        return jax.lax.cond(jnp.any(weights(consistent.lam, history) > 0),
                            lambda: aware(model, obs, target, eps, keys),
                            lambda: plain(model, obs, target, eps, keys))

    return attack
