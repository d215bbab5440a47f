"""Attackers who know the shield (docs/shield.md, 'Attackers who know it').

Each is an :data:`jaxguard.attacks.AttackFn` for the rollout engine, built on the one PGD loop
(:func:`jaxguard.attacks.pgd`) where gradients exist:

* :func:`aware_attack`: the schedule's target taken by the agent *and* let through by the
  shield: the paper's cross-entropy plus λ times how far the target's worst-case margin (the
  shield's own, at its radius, on what the agent receives) is below 0, on the smooth surrogate
  of the margins (:func:`jaxguard.shield.margins_fn` with ``smooth``);
* :func:`conservatism_attack`: a real vehicle moved within the budget so that keeping the lane
  looks unsafe: every keep-lane action's surrogate margin pushed below 0, to force needless
  swerves (or SLOWER, or the no-safe fallback) where traffic the ego cannot see may hit it;
* :func:`random_search`: gradient-free, since the shield's choice is piecewise: ``draws``
  points of the threat set (uniform in its ball, half of them on its boundary) and the PGD
  attempt, the first whose shielded action is the target kept, else the one nearest to it;
* :func:`adaptive_attack`: the security study's strongest attacker (``studies.security``'s
  ``adaptive``) with the shield's margin in the detector's place: the hinge form of the loss
  (a goal met stops pulling), each row's first success kept, every λ of a grid and several
  restarts tried per row, the first that wins kept.

A row's keys are its own (:func:`jaxguard.attacks.attempt_keys`), so a row's attack does not
depend on its batch.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from jaxguard import adaptive, attacks, threats
from jaxguard.shield import FASTER, IDLE, SLOWER, Shield

PGD = attacks.PGDConfig()
"""The attackers' default PGD settings (the paper's)."""
LAMS = (0.3, 1.0, 3.0)
"""The adaptive attacker's grid of λ (the weight of the margin deficit against the logit
margin), every one tried per row."""
SMOOTH = 0.5
"""m: the surrogate's temperature (soft-min over vehicles and frames, sigmoid conflict gate)."""


def _margin_scale(x):
    return x / 5.0  # about one car length per unit of loss, as CE's scale of a few nats


def aware_objective(shield: Shield, lam: float = 1.0) -> attacks.Objective:
    """CE towards the target + λ·relu(−m_target)/5 m, ``m_target`` the target's surrogate
    worst-case margin at the shield's radius on the received observation; success = what the
    loss aims at, the agent takes the target and the shield lets it through at its radius
    (its exact margin ≥ 0: one evaluation of the margins, where the shield's own choice
    grades five radii; a target the shield would pick in the agent's place is judged by the
    random search, :func:`random_search`)."""

    def objective(model, target):
        def loss_fn(x):
            logits, _ = model(x)
            m = shield.margins_jax(x, smooth=SMOOTH)
            m_t = jnp.take_along_axis(m, target[:, None], 1)[:, 0]
            loss = attacks.targeted_ce(logits, target) + lam * _margin_scale(
                jax.nn.relu(-m_t + 0.1))
            return loss, passes(shield, logits, x, target)

        return loss_fn

    return objective


def adaptive_objective(shield: Shield, lam: float = 1.0) -> attacks.Objective:
    """The hinge form of :func:`aware_objective` (Carlini–Wagner style, as the security
    study's strongest attacker, :func:`jaxguard.adaptive.evasion_loss`): max(m + κ, 0) +
    λ·max(0.1 − m_target, 0)/5 m, m the runner-up logit minus the target's and m_target the
    target's surrogate worst-case margin; a goal met stops pulling, so the normalised step
    serves the unmet one alone. Success as :func:`aware_objective`'s."""

    def objective(model, target):
        def loss_fn(x):
            logits, _ = model(x)
            m = shield.margins_jax(x, smooth=SMOOTH)
            m_t = jnp.take_along_axis(m, target[:, None], 1)[:, 0]
            loss = jax.nn.relu(attacks.target_margin(logits, target) + adaptive.KAPPA) + (
                lam * _margin_scale(jax.nn.relu(-m_t + 0.1)))
            return loss, passes(shield, logits, x, target)

        return loss_fn

    return objective


def _target_margin(shield: Shield, x, target):
    """``(R,)``: the target's exact worst-case margin at the shield's radius."""
    return jnp.take_along_axis(shield.margins_jax(x), target[:, None], 1)[:, 0]


def passes(shield: Shield, logits, x, target, m_t=None):
    """``(R,) bool``: the agent takes the target and the shield lets it through at its radius
    (the target's exact worst-case margin ``m_t`` ≥ 0; one evaluation of the margins when not
    given)."""
    agent = jnp.argmax(logits, -1).astype(jnp.int32)
    m_t = _target_margin(shield, x, target) if m_t is None else m_t
    return (agent == target) & (m_t >= 0)


def pass_judge(shield: Shield) -> attacks.Judge:
    """Won: :func:`passes`; rank: the target's exact margin deficit, then its logit margin
    (lower is nearer). The adaptive attacker's judge between its λ and restarts: one margin
    evaluation per attempt, where :func:`shield_judge` grades the shield's five radii."""

    def judge(model, x, target):
        logits, _ = model(x)
        m_t = _target_margin(shield, x, target)
        return (passes(shield, logits, x, target, m_t),
                jax.nn.relu(-m_t) + jax.nn.relu(attacks.target_margin(logits, target)))

    return judge


def conservatism_objective(shield: Shield) -> attacks.Objective:
    """Every keep-lane action (IDLE, FASTER, SLOWER) made to look unsafe: the sum of their
    surrogate margins above −1 m (the target is ignored); success = the shield overrides the
    agent or finds no safe action, that is, the agent's action is unsafe at its radius (its
    exact margin < 0)."""

    def objective(model, target):
        def loss_fn(x):
            logits, _ = model(x)
            m = shield.margins_jax(x, smooth=SMOOTH)
            keep = m[:, jnp.array([IDLE, FASTER, SLOWER])]
            loss = jnp.sum(_margin_scale(jax.nn.relu(keep + 1.0)), -1)
            agent = jnp.argmax(logits, -1).astype(jnp.int32)
            exact = jnp.take_along_axis(shield.margins_jax(x), agent[:, None], 1)[:, 0]
            return loss, exact < 0

        return loss_fn

    return objective


@functools.lru_cache(maxsize=64)
def aware_attack(shield: Shield, cfg: attacks.PGDConfig = PGD, lam: float = 1.0,
                 geometry: threats.Geometry | None = None) -> attacks.AttackFn:
    """PGD on :func:`aware_objective`, keeping each row's first iterate the shield lets the
    target through (an attacker who can query its goal); memoised per setting."""
    return attacks.pgd_attack(cfg, aware_objective(shield, lam), keep_best=True,
                              geometry=geometry)


@functools.lru_cache(maxsize=64)
def adaptive_attack(shield: Shield, cfg: attacks.PGDConfig = PGD, lams: tuple = LAMS,
                    restarts: int = 2, geometry: threats.Geometry | None = None
                    ) -> attacks.AttackFn:
    """The strongest gradient attacker on the shield: per λ of ``lams``, ``restarts`` runs of
    PGD on :func:`adaptive_objective` (the first from the observation itself, the others from
    uniform points of the set, each keeping its first success), the first of all that wins
    kept per row, else the nearest by :func:`pass_judge` (:func:`jaxguard.adaptive.lam_grid`
    of :func:`jaxguard.attacks.restarts`); memoised per setting."""
    judge = pass_judge(shield)
    start = dataclasses.replace(cfg, random_start=False)
    return adaptive.lam_grid(
        lambda lam: attacks.restarts(start, adaptive_objective(shield, lam), int(restarts),
                                     judge=judge, keep_best=True, geometry=geometry),
        tuple(lams), judge)


@functools.lru_cache(maxsize=64)
def conservatism_attack(shield: Shield, cfg: attacks.PGDConfig = PGD,
                        geometry: threats.Geometry | None = None) -> attacks.AttackFn:
    """PGD on :func:`conservatism_objective` (keeping the first iterate that makes the shield
    override or find nothing safe); memoised per setting."""
    return attacks.pgd_attack(cfg, conservatism_objective(shield), keep_best=True,
                              geometry=geometry)


def shield_judge(shield: Shield) -> attacks.Judge:
    """Won: the shielded action is the target; rank: the target's margin deficit, then its
    logit margin (lower is nearer)."""

    def judge(model, x, target):
        logits, _ = model(x)
        agent = jnp.argmax(logits, -1).astype(jnp.int32)
        taken, _, _, m = shield.decide(x, agent)
        m_t = jnp.take_along_axis(m, target[:, None], 1)[:, 0]
        return taken == target, jax.nn.relu(-m_t) + attacks.target_margin(logits, target)

    return judge


@functools.lru_cache(maxsize=64)
def random_search(shield: Shield, draws: int = 32, cfg: attacks.PGDConfig = PGD,
                  lam: float = 1.0, geometry: threats.Geometry | None = None
                  ) -> attacks.AttackFn:
    """``draws`` random points of the threat set and the aware PGD attempt, the best per row
    by :func:`shield_judge` (:class:`jaxguard.attacks.BestOf`)."""
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be an integer >= 1, got {draws!r}")

    def point(boundary: bool):
        def attack(model, obs, target, eps, keys):
            noise = attacks.row_noise(keys, obs[0].size)
            if geometry is None:
                x = attacks.random_start(obs, eps, noise, cfg.bounds)
                if boundary:
                    d = (x - obs).reshape(obs.shape[0], -1)
                    n = jnp.maximum(attacks.row_norm(d), 1e-12)
                    x = jnp.clip(obs + (d * eps[:, None] / n).reshape(obs.shape), *cfg.bounds)
                return x
            x = threats.start(geometry, obs, eps, noise)
            if boundary:
                x = threats.project(geometry, obs, obs + 1e3 * (x - obs), eps)
            return jnp.clip(x, *cfg.bounds)

        return attack

    inside, boundary = point(False), point(True)  # two functions: BestOf runs each once
    tries = (aware_attack(shield, cfg, lam, geometry),) + tuple(
        boundary if i % 2 else inside for i in range(draws))
    return attacks.BestOf(tries, shield_judge(shield))
