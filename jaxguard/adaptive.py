"""Adaptive attacks: an attacker who knows the detector (docs/attacks.md, "Adaptive attacks").

The paper's attacker ignores the detector. A white-box attacker who knows it can instead solve,
under the same ℓ2 budget and box,

    min_δ  CE(logits(x + δ), target) + λ · s̃(z(x + δ))                (detector-aware PGD)

where ``s̃ = (s − ρ) / σ`` is the detector score in units of its clean spread, measured from
its threshold ρ (so λ trades the two goals on a common scale), or

    min_δ  ‖z(x + δ) − z*‖² / dim(z)  (+ CE)                            (feature matching)

with ``z*`` the clean hidden state nearest to z(x) among the clean states whose greedy action
is the target: a benign profile of the action the attacker wants. Success means the target
action is taken **and** the guard stays silent (score ≤ ρ). Both are objectives (loss hooks)
handed to the one PGD loop :func:`jaxguard.attacks.pgd` (Foolbox's normalised-gradient steps,
projection, box), batched over rows; restarts keep, per row, the first successful restart.

Two choices make the attack converge (Tramèr et al. 2020: a weak adaptive attack proves
nothing): the hinge form of the loss (:func:`evasion_loss`), where a goal already met stops
pulling, and ``keep_best``, where each row keeps its first successful iterate instead of the
last one (a fixed-step PGD oscillates around the alarm boundary with amplitude α).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import attacks, detectors

ScoreFn = detectors.ScoreFn

LOSSES = ("ce", "hinge")
MODES = ("detector", "features")
KAPPA = 0.1
"""Margin of the hinge loss, in logits (target over the runner-up) and in units of σ below ρ:
a small safety margin so that a solution found in the loop survives float round-off."""


@dataclass(frozen=True)
class Evasion:
    """The detector-aware attacker's objective: the guard's score function, λ, the guard's
    threshold ρ and clean spread σ, the loss and whether to keep the best iterate
    (:func:`evasion_attack` makes it an attack for the batched rollouts)."""

    score_fn: ScoreFn
    lam: float
    rho: float
    sigma: float = 1.0
    loss: str = "hinge"
    keep_best: bool = True
    surrogate_fn: ScoreFn | None = None
    """a smooth stand-in for a piecewise-constant score (HBOS, IForest): the loss follows it,
    success is judged by ``score_fn``"""

    def objective(self) -> attacks.Objective:
        """This attacker's loss hook (:func:`evasion_objective`)."""
        return evasion_objective(self.score_fn, self.lam, self.rho, self.sigma, self.loss,
                                 self.surrogate_fn)


target_margin = attacks.target_margin


def hinge(score: jax.Array, rho, sigma=1.0) -> jax.Array:
    """The one hinge of every detector term, ``max((score − ρ)/σ + κ, 0)`` per row: it stops
    pulling once the score is κσ below the guard's threshold ρ (:data:`KAPPA`), so the step
    then serves the attacker's other goals. :func:`evasion_loss`, the history-aware attacker's
    :class:`jaxguard.history_aware.DetectorTerm` and its ``"hinge"`` penalty all call it."""
    return jax.nn.relu((score - rho) / sigma + KAPPA)


def evasion_loss(logits, z, target, score_fn, lam, rho, sigma, loss):
    """Per-row objective of the detector-aware attack (lower is better for the attacker).

    ``"ce"``: CE(target) + λ·(s − ρ)/σ, the direct form. ``"hinge"`` (Carlini–Wagner style):
    max(m + κ, 0) + λ·max((s − ρ)/σ + κ, 0) with m the runner-up logit minus the target's: a
    goal that is met stops pulling, so the normalised step serves the unmet one alone and λ
    matters only while both are unmet; with both met the gradient is 0 and the iterate rests.
    """
    score = score_fn(z)
    if loss == "ce":
        return attacks.targeted_ce(logits, target) + lam * ((score - rho) / sigma)
    margin = target_margin(logits, target)
    return jax.nn.relu(margin + KAPPA) + lam * hinge(score, rho, sigma)


def _evaded(logits, z, target, score_fn, rho):
    """Success of an evasion: the target is taken and the guard's real score stays ≤ ρ
    (``stop_gradient``: a piecewise-constant score has no JVP rule, and none is needed)."""
    return (jnp.argmax(logits, -1) == target) & (score_fn(jax.lax.stop_gradient(z)) <= rho)


def evasion_objective(score_fn: ScoreFn, lam, rho, sigma=1.0, loss: str = "hinge",
                      surrogate_fn: ScoreFn | None = None) -> attacks.Objective:
    """The detector-aware objective (:func:`evasion_loss`) as a loss hook for
    :func:`jaxguard.attacks.pgd`: success = target taken and score ≤ ρ. ``surrogate_fn``: the
    loss follows this smooth stand-in of the score, success is still judged by ``score_fn``."""

    def objective(model, target):
        def loss_fn(x):
            logits, z = model(x)
            per_row = evasion_loss(logits, z, target, surrogate_fn or score_fn, lam, rho, sigma,
                                   loss)
            return per_row, _evaded(logits, z, target, score_fn, rho)

        return loss_fn

    return objective


def features_objective(z_ref, lam, score_fn: ScoreFn, rho) -> attacks.Objective:
    """Feature matching as a loss hook: ‖z(x) − z*‖² / dim(z) towards a clean profile ``z_ref
    (R, 2H)`` of the target action, + λ·CE to keep the target in view when the profile is not
    enough; success as for :func:`evasion_objective`."""

    def objective(model, target):
        def loss_fn(x):
            logits, z = model(x)
            per_row = (jnp.sum((z - z_ref) ** 2, axis=-1) / z.shape[-1]
                       + lam * attacks.targeted_ce(logits, target))
            return per_row, _evaded(logits, z, target, score_fn, rho)

        return loss_fn

    return objective


def evasion_judge(score_fn: ScoreFn, rho) -> attacks.Judge:
    """The detector-aware attacker's judge (:data:`jaxguard.attacks.Judge`): won = the target is
    taken and the guard's real score stays ≤ ρ; rank = that score where the target is taken,
    else +∞. A row no attempt wins keeps, of the attempts that reach the target, the one the
    guard finds least anomalous, and the first attempt where none does."""

    def judge(model, x, target):
        logits, z = model(x)
        s = score_fn(z)
        hit = jnp.argmax(logits, -1) == target
        return hit & (s <= rho), jnp.where(hit, s, jnp.inf)

    return judge


def evasion_attack(cfg: attacks.PGDConfig, evasion: Evasion, restarts: int = 1, *,
                   geometry=None) -> attacks.AttackFn:
    """The detector-aware attacker as the batched rollouts take it (an
    :data:`jaxguard.attacks.AttackFn`): ``cfg``'s PGD on ``evasion``'s objective, the best of
    ``restarts`` runs per row (:func:`jaxguard.attacks.restarts`, judged by
    :func:`evasion_judge`: the first from x itself unless ``cfg`` has a random start), in a
    threat model's ``geometry`` (:func:`jaxguard.attacks.pgd`; None: the paper's)."""
    return attacks.restarts(cfg, evasion.objective(), restarts,
                            judge=evasion_judge(evasion.score_fn, evasion.rho),
                            keep_best=evasion.keep_best, geometry=geometry)


def features_attack(cfg: attacks.PGDConfig, z_ref, score_fn: ScoreFn, rho, lam: float = 1.0,
                    restarts: int = 1, keep_best: bool = True, *,
                    geometry=None) -> attacks.AttackFn:
    """Feature matching (:func:`features_objective`, towards the per-row clean profile ``z_ref
    (R, 2H)`` of the rows it attacks, so it runs on those rows only) as an AttackFn, the best of
    ``restarts`` runs per row as :func:`evasion_attack`'s."""
    return attacks.restarts(cfg, features_objective(jnp.asarray(z_ref), lam, score_fn, rho),
                            restarts, judge=evasion_judge(score_fn, rho), keep_best=keep_best,
                            geometry=geometry)


def lam_grid(make, lams, judge: attacks.Judge) -> attacks.AttackFn:
    """One attacker per λ of ``lams`` (``make(λ) -> AttackFn``), the best per row
    (:class:`jaxguard.attacks.BestOf`: the first λ that wins, else the nearest by ``judge``):
    an attacker who can query the detector tries every weighting and keeps what works."""
    lams = tuple(float(v) for v in lams)
    if not lams:
        raise ValueError("lam_grid needs at least one lambda")
    # a BestOf even for one λ, so that each row's kept attempt is always its λ's index (one
    # attempt runs on the rows' own keys: it is that λ's attacker, to the bit)
    return attacks.BestOf(tuple(make(lam) for lam in lams), judge)


def _zero_score(z):
    return jnp.zeros(z.shape[:1], z.dtype)


HINGE = evasion_objective(_zero_score, 0.0, 0.0, 1.0, "hinge")
"""The detector-blind hinge objective, max(m + κ, 0) (:func:`evasion_loss` with λ = 0)."""


def strongest_plain_attack(cfg: attacks.PGDConfig, restarts: int,
                           base: attacks.PGDConfig | None = None, *,
                           geometry=None) -> attacks.AttackFn:
    """The strongest detector-blind attacker the rollouts run (an :data:`jaxguard.attacks.
    AttackFn`), per row the best of ``restarts`` attacks (:class:`jaxguard.attacks.BestOf`,
    judged by the target's margin): restart 0 is ``base``'s PGD on the paper's CE (default
    None: the paper's attacker itself, its random start from the row's key), so this attacker
    wins on every row the paper's does; restarts 1, 2, ... run ``cfg``'s PGD on the hinge loss
    max(m + κ, 0) (:data:`HINGE`), each keeping its first iterate that takes the target,
    restart 1 from the observation itself and the others from uniform points of the ε-ball
    (keys ``fold_in(row key, r)``, :func:`jaxguard.attacks.attempt_keys`). A policy made robust
    by smoothing its outputs in the ball (SA-PPO) is judged against this, not only the paper's
    20 steps: a defence that holds only against a weak attacker proves nothing."""
    if isinstance(restarts, bool) or int(restarts) < 1:
        raise ValueError(f"restarts must be >= 1, got {restarts}")
    paper = attacks.pgd_attack(attacks.PGDConfig() if base is None else base,
                               geometry=geometry)
    if int(restarts) == 1:
        return paper
    hinge = attacks.restarts(replace(cfg, random_start=False), HINGE, int(restarts) - 1,
                             keep_best=True, geometry=geometry)
    rest = hinge.attempts if isinstance(hinge, attacks.BestOf) else (hinge,)
    return attacks.best_of((paper, *rest), attacks.target_judge)


def target_profiles(policy, z_clean: np.ndarray, obs_clean: np.ndarray):
    """Clean hidden states grouped by the agent's greedy action: ``{action: (m, 2H)}``."""
    acts = np.asarray(policy.act(jnp.asarray(obs_clean)))
    return {int(a): np.asarray(z_clean)[acts == a] for a in np.unique(acts)}


def nearest_profile(z: np.ndarray, target: np.ndarray, profiles: dict, fallback) -> np.ndarray:
    """Per row, the nearest clean hidden state whose greedy action is the row's target
    (``fallback`` (2H,) where the agent never takes that action on clean data)."""
    out = np.empty_like(np.asarray(z))
    for a in np.unique(target):
        rows = np.flatnonzero(target == a)
        bank = profiles.get(int(a))
        if bank is None or len(bank) == 0:
            out[rows] = fallback
            continue
        d = ((z[rows, None, :] - bank[None]) ** 2).sum(-1)
        out[rows] = bank[np.argmin(d, 1)]
    return out
