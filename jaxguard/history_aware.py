"""History-aware attacks: an attacker who knows the temporal-consistency guard
(:mod:`jaxguard.consistency_guard`) and remembers what it made the agent receive one step earlier.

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
``tests/test_history_aware.py``).

Two more attackers on the same loop. The illusory ("consistent") attacker of Franzmeyer et al.
2023, "Illusory attacks" (:func:`illusory_attack`), starts PGD, on a row with a previous step,
from the guard's own one-step prediction given x′_{t−1} and a_{t−1} (surprise 0), projected
onto the ε-ball around x_t, instead of a random point: the perturbation follows the learned
dynamics from the first iterate on (at λ = 0 it is plain PGD from that start, not the paper's
attacker). And an attacker facing the COMBINED guard (the max of this score and a hidden-state
detector's, :func:`jaxguard.consistency_guard.combined`) adds a :class:`DetectorTerm`, λ_d ·
max((s(z(x_t + δ)) − ρ_d)/σ_d + κ, 0) on every row (the hinge of
:func:`jaxguard.adaptive.evasion_loss`; a hidden-state detector scores first steps too), to
either attacker's loss. A batch that weighs no term (λ = 0 or first steps only, no detector of
weight > 0) runs the paper's attack itself (the illusory attacker: where no row has a previous
step).

The rollouts carry each row's :class:`jaxguard.attacks.History` from step to step
(``jaxguard.attacked_rollouts.run_conditions(..., history=True)``); everything here is per row and
traceable, one jitted call per step for all rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxguard import adaptive, attacks, dynamics, threats
from jaxguard.consistency_guard import ConsistencyGuard

PGD = attacks.PGDConfig(steps=50, step_size=0.05, relative_step=True)
"""The history-aware attacker's PGD: 50 steps of 0.05·ε. Not the paper's 20 steps of an
absolute 0.1, which at ε = 0.05 is twice the ball's radius: CE alone does not mind (its
minimum lies on the sphere and the projection lands there), but the surprise is a narrow
quadratic in x (per-feature clean residuals of 0.002 to 0.2, the ego's vy narrowest), and a
normalised step of 2ε overshoots its minimum at every iterate, so that the last iterate is
MORE surprising than the plain attack's (on 16 drives at ε = 0.05: a mean surprise of 30 to
50 against the plain attack's 4 to 6, and about 1 with these steps). Relative steps also keep the schedule the same at every ε."""
PENALTIES = ("raw", "log", "hinge")
KAPPA = adaptive.KAPPA
"""Margin of the hinge penalties (the consistency one and :class:`DetectorTerm`'s), in units of
σ below ρ: :data:`jaxguard.adaptive.KAPPA` itself (adaptive is of this layer and imports
neither this module nor consistency, so there is no cycle), one margin for every hinge."""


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
        return adaptive.hinge(s, rho, sigma)
    raise ValueError(f"form must be one of {PENALTIES}, got {form!r}")


def _check_number(name: str, v, *, positive: bool = False,
                  signed: bool = False) -> float:
    """``v`` as a float, or a ValueError naming ``name``, the value and what is allowed:
    finite and >= 0 (``positive``: > 0; ``signed``: any finite number)."""
    need = "a finite number" if signed else f"finite and {'> 0' if positive else '>= 0'}"
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {need}, got {v!r}") from None
    if isinstance(v, bool) or not math.isfinite(f) or (not signed and (
            f < 0 or (positive and f == 0))):
        raise ValueError(f"{name} must be {need}, got {v!r}")
    return f


@dataclass(frozen=True, eq=False)
class DetectorTerm:
    """A hidden-state detector the attacker faces beside the consistency guard (the combined
    guard, :func:`jaxguard.consistency_guard.combined`: an alarm when either score is high): its
    score ``score_fn(z (R, 2H)) -> (R,)``, traceable and differentiable in z (as
    :func:`jaxguard.guard.make_score_fn` builds it, or a smooth surrogate of a
    piecewise-constant one, :func:`jaxguard.guard.make_surrogate_fn`), the weight λ, and the
    detector's threshold ρ and clean spread σ in its own units (the raw score at which the
    combined guard fires on it alone). The loss gains
    λ·max((score − ρ)/σ + κ, 0) (:meth:`term`, the hinge of
    :func:`jaxguard.adaptive.evasion_loss`) on EVERY row: a hidden-state detector scores each
    step, an episode's first included."""

    score_fn: Callable[[jax.Array], jax.Array]
    lam: float
    rho: float
    sigma: float = 1.0

    def __post_init__(self):
        if not callable(self.score_fn):
            raise TypeError(f"score_fn must be callable (z (R, 2H) -> score (R,)), got "
                            f"{type(self.score_fn).__name__}")
        _check_number("lam", self.lam)
        _check_number("rho", self.rho, signed=True)
        _check_number("sigma", self.sigma, positive=True)

    @property
    def weighs(self) -> bool:
        """Whether the term is in the loss at all (λ > 0); a static fact of the attacker, so a
        λ of 0 leaves the loss's graph, and its bits, as without the term."""
        return float(self.lam) > 0

    def term(self, z: jax.Array) -> jax.Array:
        """``(R,)``: λ·max((score_fn(z) − ρ)/σ + κ, 0); it stops pulling once the score is κσ
        below ρ, so the step then serves the other goals."""
        if z is None:
            raise ValueError("the detector term needs the model's hidden state: the model must "
                             "return (logits, z), got z = None (attacks.logits_model has none)")
        return self.lam * adaptive.hinge(self.score_fn(z), self.rho, self.sigma)


@dataclass(frozen=True, eq=False)
class Consistent:
    """The history-aware attacker's objective: the guard it knows, λ, the penalty form
    (:func:`penalty`) and, for ``"hinge"``, the guard's threshold ρ and a spread σ; with
    ``detector``, also a hidden-state detector of the combined guard (:class:`DetectorTerm`)."""

    guard: ConsistencyGuard
    lam: float
    form: str = "log"
    rho: float = 1.0
    sigma: float = 1.0
    detector: DetectorTerm | None = None

    def __post_init__(self):
        if not isinstance(self.guard, ConsistencyGuard):
            raise TypeError(f"guard must be a consistency_guard.ConsistencyGuard, got "
                            f"{type(self.guard).__name__}")
        if self.form not in PENALTIES:
            raise ValueError(f"form must be one of {PENALTIES}, got {self.form!r}")
        _check_number("lam", self.lam)
        _check_number("sigma", self.sigma, positive=True)
        if self.detector is not None and not isinstance(self.detector, DetectorTerm):
            raise TypeError(f"detector must be a history_aware.DetectorTerm or None, got "
                            f"{type(self.detector).__name__}")

    def objective(self, history: attacks.History) -> attacks.Objective:
        """The loss hook for this step's rows (:func:`consistent_objective`)."""
        return consistent_objective(self.guard.surprise, self.lam, history, self.form,
                                    self.rho, self.sigma, self.detector)

    def weighed(self, history: attacks.History) -> jax.Array:
        """``()`` bool: whether any row of this step weighs a term beyond CE (the consistency
        term on a row with a previous step and λ > 0, or the detector term with λ > 0): where
        none does, the attackers run the paper's PGD itself (:func:`history_attack`)."""
        detector = self.detector is not None and self.detector.weighs
        return jnp.any(weights(self.lam, history) > 0) | detector


def weights(lam, history: attacks.History) -> jax.Array:
    """``(R,)``: each row's weight of the consistency term, λ where the row has a previous
    step in its episode, else 0 (the guard scores an episode's first step 0)."""
    return jnp.where(history.has_prev, jnp.asarray(lam, jnp.float32), 0.0)


def consistent_objective(surprise_fn, lam, history: attacks.History, form: str = "log",
                         rho: float = 1.0, sigma: float = 1.0,
                         detector: DetectorTerm | None = None) -> attacks.Objective:
    """CE(target) + λ·1[has_prev]·p(surprise(history.obs, history.action, x)) per row as a loss
    hook for :func:`jaxguard.attacks.pgd`, + :meth:`DetectorTerm.term` of the model's hidden
    state on every row with ``detector``; success = the greedy action is the target (as the
    paper's objective: the attacker cannot see the guards' per-episode verdicts from one step).
    ``surprise_fn(obs_prev, act_prev, obs) -> (R,)``: :meth:`ConsistencyGuard.surprise`."""
    # λ masked per row, outside the loss: at λ = 0 or a first step the consistency term and its
    # gradient are exact zeros, and the row's loss is CE to the bit
    w = weights(lam, history)
    # a detector of weight 0 is left out of the graph (a static fact), not added as 0·term:
    # XLA would fuse the larger graph otherwise, and the bits would move (history_attack)
    det = detector if detector is not None and detector.weighs else None

    def objective(model, target):
        def loss_fn(x):
            logits, z = model(x)
            s = surprise_fn(history.obs, history.action, x)
            loss = attacks.targeted_ce(logits, target) + w * penalty(s, form, rho, sigma)
            if det is not None:
                loss = loss + det.term(z)
            return loss, jnp.argmax(logits, axis=-1) == target

        return loss_fn

    return objective


def history_attack(cfg: attacks.PGDConfig, consistent: Consistent, *,
                   geometry=None) -> attacks.HistoryAttackFn:
    """The history-aware attacker as the batched rollouts take it (an
    :data:`jaxguard.attacks.HistoryAttackFn`): ``cfg``'s PGD, with the paper attacker's
    random start from each row's key, on ``consistent``'s objective for the step's history."""
    _check_attacker(cfg, consistent)
    plain = attacks.pgd_attack(cfg, geometry=geometry)

    def attack(model, obs, target, eps, keys, history):
        aware = attacks.pgd_attack(cfg, consistent.objective(history), geometry=geometry)
        # CE + 0·p is CE, and its gradient CE's, but XLA fuses the larger graph otherwise: the
        # gradient's reductions change order in the last bits, and PGD on a trained policy
        # amplifies them (measured: 1e-4 after 20 steps). So a batch in which no row weighs
        # a term (λ = 0, or every row at its episode's first step, and no detector of weight
        # > 0) runs the paper's attack itself: λ = 0 IS the plain attacker, bit for bit. A row
        # at its first step beside rows that are not gets the same loss and, up to that
        # round-off, the same x_adv.
        return jax.lax.cond(consistent.weighed(history),
                            lambda: aware(model, obs, target, eps, keys),
                            lambda: plain(model, obs, target, eps, keys))

    return attack


def _check_attacker(cfg, consistent) -> None:
    if not isinstance(cfg, attacks.PGDConfig):
        raise TypeError(f"cfg must be an attacks.PGDConfig, got {type(cfg).__name__}")
    if not isinstance(consistent, Consistent):
        raise TypeError(f"consistent must be a history_aware.Consistent, got "
                        f"{type(consistent).__name__}")


def illusory_start(cfg: attacks.PGDConfig, guard: ConsistencyGuard, obs: jax.Array,
                   eps: jax.Array, keys: jax.Array, history: attacks.History,
                   geometry=None) -> jax.Array:
    """``(R, 5, 4)``: the illusory attacker's first iterate before :func:`jaxguard.attacks.pgd`
    projects it onto the ε-ball around ``obs``: on a row with a previous step, the guard's own
    one-step prediction (:func:`jaxguard.dynamics.predict`, the predicted next observation, not
    its change) from the previous received observation and the action taken on it, the point of
    surprise 0; on a first step, the paper attacker's start (``cfg``'s random start from the
    row's key, or ``obs`` without one)."""
    if cfg.random_start and geometry is not None:  # a threat model's: its start
        first = jnp.clip(threats.start(geometry, obs, eps, attacks.row_noise(keys, obs[0].size)),
                         *cfg.bounds)
    elif cfg.random_start:
        first = attacks.random_start(obs, eps, attacks.row_noise(keys, obs[0].size), cfg.bounds)
    else:
        first = obs
    pred = dynamics.predict(guard.params, history.obs, history.action).astype(obs.dtype)
    # only the features the guard scores (vehicles present at both steps) follow the model:
    # the prediction of an absent row (zeros) is not zeros, and moving it would make the
    # vehicle present, bring its row into the score and waste the budget on it (on real drives
    # the unmasked prediction is 0.27 from the observation in median, mostly in such rows)
    scored = dynamics.transition_mask(history.obs, obs) > 0
    has_prev = history.has_prev.reshape(-1, *(1,) * (obs.ndim - 1))
    return jnp.where(has_prev, jnp.where(scored, pred, obs), first)


def illusory_attack(cfg: attacks.PGDConfig, consistent: Consistent, *,
                    geometry=None) -> attacks.HistoryAttackFn:
    """The illusory ("consistent") attacker (Franzmeyer et al. 2023, "Illusory attacks") as the
    batched rollouts take it: on a row with a previous step PGD starts from the guard's one-step
    prediction of the observation given the previous received (perturbed) one and the action
    taken (:func:`illusory_start`), projected onto the ε-ball around the true observation, so
    the perturbation follows the learned dynamics from the first iterate on; a row at its
    episode's first step starts as the paper's attacker. Then ``cfg``'s PGD on the objective of
    :func:`history_attack` (CE + λ·p(surprise), + ``consistent.detector``'s term).

    At λ = 0 (and no detector) this is NOT the paper's attacker: it is plain PGD on CE
    (:func:`jaxguard.attacks.targeted_ce_objective`, no 0·p in its graph) from the predicted
    start, whose start alone makes the first iterate consistent; the CE steps then forget it
    (on 64 real transitions at ε = 0.05 the paper's 20 steps of 0.1 end as surprising as the
    paper's attacker, 2.74 against 2.66: a step twice the ball's radius erases the start). A batch with no previous step and no
    term weighed runs the paper's attack itself; a batch that weighs a term runs the same loss
    as :func:`history_attack`, so a first-step row's x_adv is history_attack's.
    """
    _check_attacker(cfg, consistent)
    plain = attacks.pgd_attack(cfg, geometry=geometry)

    def attack(model, obs, target, eps, keys, history):
        def from_start(objective):
            def run():
                start = illusory_start(cfg, consistent.guard, obs, eps, keys, history, geometry)
                return attacks.pgd(objective(model, target), obs, eps, cfg.alpha(eps),
                                   steps=cfg.steps, bounds=cfg.bounds, start=start,
                                   geometry=geometry)

            return run

        # the three losses as separate graphs, as in history_attack: CE alone when no row
        # weighs a term (0·p would move CE's bits), the paper's attack when no row has a
        # previous step either (then every start is the paper's)
        branch = jnp.where(consistent.weighed(history), 2,
                           jnp.where(jnp.any(history.has_prev), 1, 0))
        return jax.lax.switch(branch, [
            lambda: plain(model, obs, target, eps, keys),
            from_start(attacks.targeted_ce_objective),
            from_start(consistent.objective(history)),
        ])

    return attack
