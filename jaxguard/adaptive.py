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

from dataclasses import dataclass
from functools import partial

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


def target_margin(logits: jax.Array, target: jax.Array) -> jax.Array:
    """``(R,)``: the runner-up logit minus the target's (< 0: the target is the greedy
    action, up to ties)."""
    t_logit = jnp.take_along_axis(logits, target[:, None], axis=-1)[:, 0]
    others = jnp.where(jax.nn.one_hot(target, logits.shape[-1], dtype=bool), -jnp.inf, logits)
    return jnp.max(others, axis=-1) - t_logit


def evasion_loss(logits, z, target, score_fn, lam, rho, sigma, loss):
    """Per-row objective of the detector-aware attack (lower is better for the attacker).

    ``"ce"``: CE(target) + λ·(s − ρ)/σ, the direct form. ``"hinge"`` (Carlini–Wagner style):
    max(m + κ, 0) + λ·max((s − ρ)/σ + κ, 0) with m the runner-up logit minus the target's: a
    goal that is met stops pulling, so the normalised step serves the unmet one alone and λ
    matters only while both are unmet; with both met the gradient is 0 and the iterate rests.
    """
    s = (score_fn(z) - rho) / sigma
    if loss == "ce":
        return attacks.targeted_ce(logits, target) + lam * s
    margin = target_margin(logits, target)
    return jax.nn.relu(margin + KAPPA) + lam * jax.nn.relu(s + KAPPA)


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


def evasion_attack(cfg: attacks.PGDConfig, evasion: Evasion) -> attacks.AttackFn:
    """The detector-aware attacker as the batched rollouts take it (an
    :data:`jaxguard.attacks.AttackFn`): ``cfg``'s PGD on ``evasion``'s objective."""
    return attacks.pgd_attack(cfg, evasion.objective(), keep_best=evasion.keep_best)


def strongest_plain_attack(cfg: attacks.PGDConfig, restarts: int,
                           base: attacks.PGDConfig | None = None) -> attacks.AttackFn:
    """The strongest detector-blind attacker the rollouts run (an :data:`jaxguard.attacks.
    AttackFn`), per row the best of ``restarts`` attacks: restart 0 is ``base``'s PGD on the
    paper's CE (default None: the paper's attacker itself, its random start from the row's key), so
    this attacker wins on every row the paper's does; restarts 1, 2, ... run ``cfg``'s PGD on
    the hinge loss max(m + κ, 0) (m: the runner-up logit minus the target's, :func:`
    evasion_loss` with λ = 0), each keeping its first iterate that takes the target, restart 1
    from the observation itself and the others from uniform points of the ε-ball (keys
    ``fold_in(row key, r)``). Per row the first restart that reaches the target wins, else the
    one with the smallest margin. A policy made robust by smoothing its outputs in the ball
    (SA-PPO) is judged against this, not only the paper's 20 steps: a defence that holds only
    against a weak attacker proves nothing."""
    if int(restarts) < 1:
        raise ValueError(f"restarts must be >= 1, got {restarts}")
    restarts = int(restarts)
    paper = attacks.pgd_attack(attacks.PGDConfig() if base is None else base)

    def zero_score(z):
        return jnp.zeros(z.shape[:1], z.dtype)

    objective = evasion_objective(zero_score, 0.0, 0.0, 1.0, "hinge")

    def attack(model, obs, target, eps, keys):
        loss_fn = objective(model, target)
        dim = obs[0].size

        def judged(x):
            logits, _ = model(x)
            return x, target_margin(logits, target), jnp.argmax(logits, -1) == target

        def hinge(r):
            noise = attacks.row_noise(jax.vmap(lambda k: jax.random.fold_in(k, r))(keys), dim)
            scale = jnp.full(obs.shape[:1], jnp.where(r == 1, 0.0, 1.0), obs.dtype)
            return judged(attacks.pgd(loss_fn, obs, eps, cfg.alpha(eps), steps=cfg.steps,
                                      bounds=cfg.bounds, noise=noise, start_scale=scale,
                                      keep_best=True))

        x0, m0, ok0 = judged(paper(model, obs, target, eps, keys))
        if restarts == 1:
            return x0
        # (restarts - 1, R, ...): one hinge restart at a time, in memory
        xs, ms, oks = jax.lax.map(hinge, jnp.arange(1, restarts))
        xs, ms, oks = (jnp.concatenate([a[None], b]) for a, b in ((x0, xs), (m0, ms),
                                                                    (ok0, oks)))
        pick = jnp.where(oks.any(0), jnp.argmax(oks, 0), jnp.argmin(ms, 0))
        return xs[pick, jnp.arange(obs.shape[0])]

    return attack


@partial(jax.jit, static_argnames=("logits_fn", "hidden_fn", "score_fn", "steps", "mode",
                                   "relative_step", "random_start", "restarts", "loss",
                                   "keep_best", "surrogate_fn"))
def _attack(logits_fn, hidden_fn, score_fn, obs, target, eps, lam, rho, sigma, z_ref, key,
            step_size, *, steps, mode, relative_step, random_start, restarts, loss, keep_best,
            surrogate_fn):
    n = obs.shape[0]
    dim = int(np.prod(obs.shape[1:]))
    alpha = attacks.step_sizes(eps, step_size, relative_step)
    if mode == "detector":
        objective = evasion_objective(score_fn, lam, rho, sigma, loss, surrogate_fn)
    else:
        objective = features_objective(z_ref, lam, score_fn, rho)
    loss_fn = objective(lambda x: (logits_fn(x), hidden_fn(x)), target)

    def one(k, r):
        noise = jax.random.normal(k, (n, dim + 2)) if random_start else None
        # restart 0 starts at x itself: a random start near radius ε lands in the detector's
        # alarm region for large ε, and a larger budget must never make the attack weaker
        scale = jnp.full((n,), jnp.where(r == 0, 0.0, 1.0), jnp.float32)
        x = attacks.pgd(loss_fn, obs, eps, alpha, steps=steps, bounds=(-1.0, 1.0), noise=noise,
                        start_scale=scale, keep_best=keep_best)
        ok_t = jnp.argmax(logits_fn(x), -1) == target
        s = score_fn(hidden_fn(x))
        return x, ok_t, s

    xs, ok_t, s = jax.vmap(one)(jax.random.split(key, restarts), jnp.arange(restarts))
    ok = ok_t & (s <= rho)
    # per row: the first restart that succeeds, else the one with the lowest score among
    # those reaching the target, else restart 0
    pick = jnp.where(ok.any(0), jnp.argmax(ok, 0),
                     jnp.where(ok_t.any(0), jnp.argmin(jnp.where(ok_t, s, jnp.inf), 0), 0))
    rows = jnp.arange(n)
    return xs[pick, rows], ok_t[pick, rows], s[pick, rows]


def adaptive_pgd(
    policy,
    score_fn: ScoreFn,
    obs,
    target,
    eps,
    *,
    lam: float = 1.0,
    rho: float,
    sigma: float = 1.0,
    mode: str = "detector",
    z_ref=None,
    steps: int = 100,
    step_size: float = 0.1,
    relative_step: bool = False,
    random_start: bool = True,
    restarts: int = 1,
    loss: str = "ce",
    keep_best: bool = False,
    surrogate_fn: ScoreFn | None = None,
    key: jax.Array | None = None,
):
    """Detector-aware PGD (``mode="detector"``) or feature matching (``mode="features"``,
    needs ``z_ref (N, 2H)``) on rows ``obs (N, 5, 4)`` with per-row ``target`` and ``eps``.

    ``score_fn`` maps hidden states (n, 2H) to the guard's score (include the scaler; see
    :func:`jaxguard.guard.make_score_fn`); ``rho`` is its threshold, ``sigma`` its clean spread.
    ``loss``: ``"ce"`` or ``"hinge"`` (see :func:`evasion_loss`); ``keep_best``: stop each row at
    its first successful iterate (see :func:`jaxguard.attacks.pgd`); ``surrogate_fn``: a smooth stand-in
    of the score for the loss (HBOS, IForest), success still judged by ``score_fn``.
    Returns ``(x_adv, reached_target, score)``; success = ``reached_target & (score <= rho)``.
    Restart 0 starts at ``obs``; restarts 1, 2, ... from uniform points of the ε-ball (with
    ``random_start``). With ``lam = 0``, ``loss="ce"``, no ``keep_best`` and one restart
    (detector mode) this is plain targeted PGD without random start.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    obs = jnp.asarray(obs, jnp.float32)
    target = jnp.asarray(target, jnp.int32)
    n = obs.shape[0]
    eps = jnp.broadcast_to(jnp.asarray(eps, jnp.float32), (n,))
    if np.any(np.asarray(eps) < 0):
        raise ValueError("eps must be >= 0")
    if int(restarts) < 1 or int(steps) < 1:
        raise ValueError(f"restarts and steps must be >= 1, got {restarts}, {steps}")
    if mode == "features":
        if z_ref is None:
            raise ValueError("mode='features' needs z_ref, the clean profile to match")
        z_ref = jnp.asarray(z_ref, jnp.float32)
    else:
        z_ref = jnp.zeros((n, policy.z_dim), jnp.float32)
    if key is None:
        key = jax.random.PRNGKey(0)
    return _attack(policy.logits, policy.hidden, score_fn, obs, target, eps,
                   jnp.float32(lam), jnp.float32(rho), jnp.float32(sigma), z_ref, key,
                   jnp.float32(step_size), steps=int(steps), mode=mode,
                   relative_step=bool(relative_step), random_start=bool(random_start),
                   restarts=int(restarts), loss=loss, keep_best=bool(keep_best),
                   surrogate_fn=surrogate_fn)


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
