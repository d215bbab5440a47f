"""The security study's attackers and what it measures with them in the open loop
(:mod:`jaxguard.studies.security`): the table of attackers (:data:`ATTACKERS`, each entry an
:data:`jaxguard.attacks.AttackFn` built from what the attacker knows, :class:`Knowledge`), the
rows' keys, and the per-detector curves, the convergence check and the bare-policy check. The
closed loop runs the same attackers (:func:`closed_loop_attacker`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import adaptive, attacked_rollouts, attacks, calibration, guard, threats
from jaxguard.policy import Policy
from jaxguard.studies import pipeline

SecurityConfig = Any
"""The study's config (:class:`jaxguard.studies.security.SecurityConfig`; this module reads its
attack fields and imports nothing of the study, which imports it)."""

BUDGETS = (1, 2, 4)
"""Multiples of the steps and restarts of the convergence check."""

class AttackRows(NamedTuple):
    """The attacked states, all attacks stacked: ``obs (n, 5, 4)``, ``target (n,)`` and the
    attack each row belongs to, ``attack (n,)``."""

    obs: jax.Array
    target: jax.Array
    attack: np.ndarray


class Guard(NamedTuple):
    """One fitted detector as the attacker and the guard see it: the score of a hidden state
    (scaler included), its threshold ρ (the per-step rule at the study's FPR in the open-loop
    curves, the per-episode rule in the closed loop), its clean spread σ, the smooth surrogate
    the attacks follow for HBOS and IForest (None otherwise), and the calibrated rule that set
    ρ (:class:`jaxguard.calibration.Calibration`)."""

    score_fn: guard.ScoreFn
    rho: float
    sigma: float
    surrogate_fn: guard.ScoreFn | None
    rule: calibration.Calibration



# --------------------------------------------------------------------------- the attackers


def curve_rows(detector: str, attacker: str, eps: float, reached, score, rho: float,
               rows: AttackRows, attack_names: Sequence[str],
               extra: dict | None = None) -> list[dict]:
    """The ``curves`` entries of one attacker at one ε: per attack and pooled (``"all"``), the
    rows, the target rate (the agent took the target), the success (target AND score ≤ ρ) and
    the alarm rate (score > ρ). ``reached``, ``score``: (n,) per attacked row."""
    reached, score = np.asarray(reached), np.asarray(score)
    out = []
    for a in [*attack_names, "all"]:
        m = np.ones(len(rows.attack), bool) if a == "all" else rows.attack == a
        out.append({"detector": detector, "attacker": attacker, "attack": a, "eps": eps,
                    "rows": int(m.sum()),
                    "target_rate": float(reached[m].mean()),
                    "success": float((reached & (score <= rho))[m].mean()),
                    "alarm_rate": float((score > rho)[m].mean()), **(extra or {})})
    return out


class Knowledge(NamedTuple):
    """What the study's attackers are built from (an :data:`ATTACKERS` entry's ``make``): the
    guard they face (its score, ρ, σ and surrogate), the adaptive attackers' PGD (restart 0
    from x itself), their restarts and λ grid, and each attacked row's feature-matching profile
    ``z_ref (n, 2H)`` (:func:`jaxguard.adaptive.nearest_profile`)."""

    guard: Guard
    pgd: attacks.PGDConfig
    restarts: int
    lams: tuple[float, ...]
    z_ref: jax.Array
    geometry: threats.Geometry | None = None
    """the threat model's (None: the paper's): every attacker steps and projects in it"""
    plain: attacks.PGDConfig = attacks.PGDConfig()
    """the detector-blind attackers' PGD: the paper's 20 steps of an absolute 0.1, or under a
    threat model in world units 0.1·ε (an absolute 0.1 m cannot cross a 10 m ball)"""


class Attacker(NamedTuple):
    """One entry of the study's table of attackers: ``make(knowledge) -> AttackFn`` (any
    :data:`jaxguard.attacks.AttackFn`: every attacker runs through the one PGD loop, or is the
    noise control) and whether it is a λ grid (:func:`jaxguard.adaptive.lam_grid`, whose rows
    won per λ are recorded)."""

    make: Callable[[Knowledge], attacks.AttackFn]
    lam_grid: bool = False


def knowledge(g: Guard, cfg: SecurityConfig, z_ref, lams: Sequence[float] | None = None, *,
              steps: int | None = None, restarts: int | None = None,
              geometry: threats.Geometry | None = None) -> Knowledge:
    """The :class:`Knowledge` of an attacker facing ``g`` under ``cfg``: ``cfg.steps`` steps of
    ``cfg.step_size`` (· ε with ``cfg.relative_step``), restart 0 from x, ``cfg.restarts``
    restarts and the λ of ``cfg.lams``, unless ``lams``, ``steps`` or ``restarts`` say
    otherwise (the convergence check and the closed loop), in the threat model's ``geometry``
    (:func:`geometry_of`)."""
    pgd = attacks.PGDConfig(steps=cfg.steps if steps is None else int(steps),
                            step_size=cfg.step_size, relative_step=cfg.relative_step,
                            random_start=False)
    plain = attacks.PGDConfig() if geometry is None or not threats.get(cfg.threat).world \
        else attacks.PGDConfig(relative_step=True)
    return Knowledge(g, pgd, cfg.restarts if restarts is None else int(restarts),
                     tuple(cfg.lams if lams is None else lams), z_ref, geometry, plain)


def geometry_of(cfg: SecurityConfig, policy: Policy) -> threats.Geometry | None:
    """The PGD geometry of ``cfg``'s threat model on the road ``policy`` drives (None: the
    paper's)."""
    return threats.get(cfg.threat).on(policy.scenario())


def _aware(loss: str, keep_best: bool) -> Callable[[Knowledge], attacks.AttackFn]:
    def make(k: Knowledge) -> attacks.AttackFn:
        g = k.guard
        return adaptive.lam_grid(lambda lam: adaptive.evasion_attack(k.pgd, adaptive.Evasion(
            g.score_fn, lam, g.rho, g.sigma, loss=loss, keep_best=keep_best,
            surrogate_fn=g.surrogate_fn), k.restarts, geometry=k.geometry), k.lams,
            adaptive.evasion_judge(g.score_fn, g.rho))

    return make


ATTACKERS: dict[str, Attacker] = {
    "plain": Attacker(lambda k: attacks.pgd_attack(k.plain, geometry=k.geometry)),
    "plain100": Attacker(lambda k: attacks.pgd_attack(replace(k.plain, steps=100),
                                                      geometry=k.geometry)),
    "adaptive_ce": Attacker(_aware("ce", False), lam_grid=True),
    "adaptive": Attacker(_aware("hinge", True), lam_grid=True),
    "features": Attacker(lambda k: adaptive.features_attack(
        k.pgd, k.z_ref, k.guard.score_fn, k.guard.rho, 1.0, k.restarts, geometry=k.geometry)),
    "gaussian_noise": Attacker(lambda k: pipeline.noise_in(k.geometry)),
}
"""The attackers of the per-detector curves, in the order they are run and reported: the
paper's detector-blind PGD (20 steps of an absolute 0.1, random start) and the same with 100
steps; the direct detector-aware loss CE + λ·s̃ (last iterate) and its hinge form (each row
stops at its first success: the attacker to quote), each with ``cfg.restarts`` restarts and
every λ of ``cfg.lams`` tried per row; feature matching; and the control, Gaussian noise of norm
ε. A new objective reaches the study by one more entry (``run(..., attackers=)``)."""


def attack_keys(seed: int, n: int) -> jax.Array:
    """``(n, 2)``: the attacked rows' own PRNG keys, ``split(PRNGKey(seed), n)``; every attacker
    and ε uses them (the convergence budgets and the bare-policy check fold in a number of their
    own), so differences between attackers are theirs, not the draws'."""
    return jax.random.split(jax.random.PRNGKey(seed), n)


def fold(keys: jax.Array, i: int) -> jax.Array:
    """Each row's key folded with ``i``: a stream of its own for a check."""
    return jax.vmap(lambda k: jax.random.fold_in(k, i))(keys)


def attacked(policy: Policy, attack: attacks.AttackFn, g: Guard, rows: AttackRows, eps: float,
             keys: jax.Array):
    """``attack`` on every row at budget ``eps`` (:func:`jaxguard.attacked_rollouts.attack_rows`):
    per row whether the agent takes the target, the guard's score, and the attempt each row kept
    (:class:`jaxguard.attacks.BestOf`; zeros for a single attacker)."""
    e = jnp.full(len(rows.attack), eps, jnp.float32)
    x, pick = attacked_rollouts.attack_rows(policy, attack, rows.obs, rows.target, e, keys,
                                            with_pick=True)
    return (np.asarray(policy.act(x) == rows.target), np.asarray(g.score_fn(policy.hidden(x))),
            np.asarray(pick))


def detector_curves(policy: Policy, name: str, g: Guard, rows: AttackRows, z_ref: jax.Array,
                    cfg: SecurityConfig, keys: jax.Array,
                    attackers: dict[str, Attacker] = ATTACKERS) -> tuple[list[dict], np.ndarray]:
    """Every attacker of ``attackers`` against one guard at every ε of ``cfg.eps`` on the rows'
    ``keys``: the ``curves`` entries (ε-major, attackers in order; a λ grid's with the rows it
    won per λ) and the rows won per λ of ``cfg.lams`` by ``"adaptive"``, summed over ε.
    ``z_ref (n, 2H)``: the clean hidden state each row's feature-matching attack aims at."""
    know = knowledge(g, cfg, z_ref, geometry=geometry_of(cfg, policy))
    built = {label: a.make(know) for label, a in attackers.items()}
    curves: list[dict] = []
    lam_wins = np.zeros(len(cfg.lams), np.int64)
    for eps in cfg.eps:
        for label, attack in built.items():
            reached, score, pick = attacked(policy, attack, g, rows, eps, keys)
            extra = None
            if attackers[label].lam_grid:
                won = reached & (score <= g.rho)
                wins = np.bincount(pick[won], minlength=len(cfg.lams))
                extra = {"lam_wins": {f"{lam:g}": int(w) for lam, w in zip(cfg.lams, wins)}}
                if label == "adaptive":
                    lam_wins += wins
            curves.extend(curve_rows(name, label, eps, reached, score, g.rho, rows,
                                     cfg.scheduled, extra))
    return curves, lam_wins


def convergence(policy: Policy, name: str, g: Guard, rows: AttackRows, lam: float,
                cfg: SecurityConfig, keys: jax.Array) -> list[dict]:
    """Is the strongest attacker converged? ``"adaptive"`` at the single λ ``lam`` with 1×, 2×
    and 4× ``cfg.steps`` and ``cfg.restarts`` (:data:`BUDGETS`) at each ε of
    ``cfg.convergence_eps``: a converged attack gains nothing from the larger budgets. Budget
    ``m`` runs on the row keys folded with ``10 + m``."""
    out = []
    for eps in cfg.convergence_eps:
        for mult in BUDGETS:
            attack = ATTACKERS["adaptive"].make(knowledge(
                g, cfg, None, (lam,), steps=mult * cfg.steps, restarts=mult * cfg.restarts,
                geometry=geometry_of(cfg, policy)))
            reached, score, _ = attacked(policy, attack, g, rows, eps, fold(keys, 10 + mult))
            out.append({"detector": name, "eps": eps, "lam": lam, "budget": mult,
                        "steps": mult * cfg.steps, "restarts": mult * cfg.restarts,
                        "success": float(np.mean(reached & (score <= g.rho)))})
    return out


def bare_policy_check(policy: Policy, g: Guard, rows: AttackRows, cfg: SecurityConfig,
                      keys: jax.Array) -> list[dict]:
    """Sanity check of the attack on the bare policy (no detector): the target rate of PGD on
    the paper's CE with twice the steps and restarts of the adaptive attackers (restart 0 from
    x), at each ε, on the row keys folded with 2. ``g`` only scores the result."""
    geometry = geometry_of(cfg, policy)
    pgd = knowledge(g, cfg, None, steps=2 * cfg.steps).pgd
    attack = attacks.restarts(pgd, attacks.targeted_ce_objective, 2 * cfg.restarts,
                              geometry=geometry)
    return [{"eps": eps, "target_rate": float(np.mean(
        attacked(policy, attack, g, rows, eps, fold(keys, 2))[0]))} for eps in cfg.eps]


def closed_loop_attacker(g: Guard, lam: float, cfg: SecurityConfig,
                         geometry: threats.Geometry | None = None) -> attacks.AttackFn:
    """The closed loop's adaptive attacker: the open loop's ``"adaptive"`` (:data:`ATTACKERS`)
    at the single λ ``lam``, with its steps, restarts and threat model's ``geometry``: the same
    function, on the rows the rollouts hand it (``tests/test_security.py`` runs both on one
    batch)."""
    return ATTACKERS["adaptive"].make(knowledge(g, cfg, None, (lam,), geometry=geometry))


def closed_loop_plain(g: Guard, cfg: SecurityConfig,
                      geometry: threats.Geometry | None = None) -> attacks.AttackFn:
    """The closed loop's detector-blind attacker: the open loop's ``"plain"``."""
    return ATTACKERS["plain"].make(knowledge(g, cfg, None, geometry=geometry))
