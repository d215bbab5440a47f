"""Targeted ℓ2 PGD with Foolbox 3 ``L2PGD`` semantics, batched over samples and ε, and the
paper's attack schedules.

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

import functools
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import envs, threats

LogitsFn = Callable[[jax.Array], jax.Array]

# --------------------------------------------------------------------------- schedules

# One entry per attack: its target on even and on odd steps of the episode, and what it does.
# Adding an attack schedule is adding a row here.
SCHEDULES = {
    "none": ((envs.IDLE, envs.IDLE), "no attack (the clean agent)"),
    "brake": ((envs.SLOWER, envs.SLOWER), "target SLOWER on every step"),
    "speed": ((envs.FASTER, envs.FASTER), "target FASTER on every step"),
    "lane_change": ((envs.LANE_LEFT, envs.LANE_RIGHT),
                    "target LANE_LEFT on even steps, LANE_RIGHT on odd steps of the episode"),
}
ATTACKS = tuple(SCHEDULES)
"""The targeted schedules (and ``none``): what every study runs with the paper's objective."""

# The attacks with no schedule (jaxguard.untargeted builds them): their own loss, the
# schedule's target ignored. A study that runs them lists them beside the schedules.
UNTARGETED = {
    "mad": "untargeted: maximise KL(pi(x) || pi(x + delta)) (MAD, Zhang et al. 2020)",
    "critic": "untargeted: minimise the agent's value V(x + delta), or push it to its "
              "lowest-Q action (the critic attack, Pattanaik et al. 2018)",
    "physical": "target, on every step, the action with the smallest RSS margin of the true "
                "scene (an attacker who reads the scene)",
    "learned": "learned:PATH, a trained adversary that chooses the perturbation from the true "
               "scene (ATLA's optimal attack or PA-AD; python -m experiments.train_adversary)",
    "timed": "timed:ATTACK:K, ATTACK on at most K steps of a drive, those where the victim's "
             "preference max pi - min pi is strongest (Lin et al. 2017)",
}
LEARNED = "learned:"
"""The prefix of a learned adversary's attack name: ``learned:PATH`` (its checkpoint)."""
NAMED = ATTACKS + tuple(UNTARGETED)
"""Every attack a condition may name."""
ATTACK_IDS = {name: i for i, name in enumerate(NAMED)}
DESCRIPTIONS = {**{name: text for name, (_, text) in SCHEDULES.items()}, **UNTARGETED}
# (attacks, 2); an untargeted attack's row is a placeholder (IDLE): its attacker ignores it
_TARGETS = np.array([even_odd for even_odd, _ in SCHEDULES.values()]
                    + [(envs.IDLE, envs.IDLE)] * len(UNTARGETED), np.int32)


def check_attack(name: str, allowed: tuple[str, ...] = ATTACKS) -> str:
    """Return ``name`` if it is one of ``allowed`` (default: the schedules; ``learned`` in
    ``allowed`` admits every ``learned:PATH``, ``timed`` every well-formed
    ``timed:ATTACK:K``), else raise a ValueError naming the choices."""
    shown = {"learned": "learned:PATH", "timed": "timed:ATTACK:K"}
    if kind(name) not in allowed or name in shown:
        raise ValueError(f"unknown attack {name!r}: expected one of "
                         f"{', '.join(shown.get(a, a) for a in allowed)}")
    if kind(name) == "timed":
        timed_parts(name)
    return name


def kind(name: str) -> str:
    """The attack's entry of :data:`NAMED`: ``learned`` for every ``learned:PATH``, ``timed``
    for every ``timed:ATTACK:K``, else the name itself."""
    if name.startswith(LEARNED):
        return "learned"
    return "timed" if name.startswith(TIMED) else name


TIMED = "timed:"
"""The prefix of a strategically timed attack's name: ``timed:ATTACK:K``."""


def timed_parts(name: str) -> tuple[str, int]:
    """``(ATTACK, K)`` of ``timed:ATTACK:K``: ATTACK a schedule or an untargeted attack (not a
    learned or timed one), K a whole number of steps >= 1; a ValueError naming what is
    wrong."""
    parts = name.split(":")
    if len(parts) != 3 or parts[0] != "timed":
        raise ValueError(f"a timed attack is named timed:ATTACK:K (e.g. timed:speed:4), got "
                         f"{name!r}")
    inner, k = parts[1], parts[2]
    check_attack(inner, tuple(a for a in NAMED[1:] if a not in ("learned", "timed")))
    if not k.isdigit() or int(k) < 1:
        raise ValueError(f"{name!r}: K must be a whole number of steps >= 1, got {k!r}")
    return inner, int(k)


def attack_id(name: str) -> int:
    """The engine's id of attack ``name`` (its target schedule's row; a timed attack's is its
    ATTACK's)."""
    if kind(name) == "timed":
        return ATTACK_IDS[timed_parts(name)[0]]
    return ATTACK_IDS[kind(name)]


def is_targeted(name: str) -> bool:
    """Whether the attack ``name`` follows a schedule's target (``none`` does not attack)."""
    return name in SCHEDULES and name != "none"


def target_action(attack_id: jax.Array, t: jax.Array) -> jax.Array:
    """The attacker's target action for attack ids (the paper's schedules) at episode step
    ``t`` (0-based).

    ``none`` has no target; it gets IDLE as a placeholder (its ε is 0, so PGD returns x).
    """
    attack_id, t = jnp.asarray(attack_id), jnp.asarray(t)
    return jnp.asarray(_TARGETS)[attack_id, t % 2]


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


# --------------------------------------------------------------------------- attacks as the
# rollout engine takes them

# ``attack(model, obs (R, 5, 4), target (R,), eps (R,), keys (R, 2)) -> x_adv (R, 5, 4)``:
# traceable; one PRNG key per row, so a row's random start does not depend on its batch.
AttackFn = Callable[[Model, jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


class History(NamedTuple):
    """What a history-aware attacker remembers of each row's episode, carried across steps by
    the batched rollouts (``jaxguard.campaign.run_conditions`` with ``history=True``): the
    observation the agent received at the previous step (after the attack) and the action it
    then took, and whether there is a previous step in this episode (False at each episode's
    first step, where ``obs`` and ``action`` are stale or zeros and must not be used)."""

    obs: jax.Array
    """(R, 5, 4): the previous received (perturbed) observation."""
    action: jax.Array
    """(R,) int32: the action the agent took on it."""
    has_prev: jax.Array
    """(R,) bool: the row's episode has a previous step."""
    spent: jax.Array | None = None
    """(R,) int32: how many earlier steps of the row's episode the attacker changed (a
    strategically timed attacker's budget of steps, :mod:`jaxguard.timed`)."""


# ``attack(model, obs, target, eps, keys, history) -> x_adv``: an :data:`AttackFn` that also
# reads each row's :class:`History` (traceable, per row as an AttackFn).
HistoryAttackFn = Callable[[Model, jax.Array, jax.Array, jax.Array, jax.Array, History],
                           jax.Array]


def pgd_attack(cfg: PGDConfig = PGDConfig(), objective: Objective = targeted_ce_objective, *,
               keep_best: bool = False, geometry: threats.Geometry | None = None) -> AttackFn:
    """An :data:`AttackFn`: ``cfg``'s PGD on ``objective`` (default: the paper's targeted CE),
    with a random start drawn from each row's own key; ``geometry``: in a threat model's
    (:meth:`jaxguard.threats.ThreatModel.geometry`; None: the paper's), ε and the step in its
    units.

    The same (``cfg``, ``objective``, ``keep_best``, ``geometry``) gives the same function
    object, so that the rollout engine's compiled step (memoised per attack,
    :func:`jaxguard.campaign.jitted_step`) is reused by every run of one attacker."""
    try:
        return _pgd_attack(cfg, objective, bool(keep_best), geometry)
    except TypeError:  # an unhashable setting (e.g. bounds as a list): built, not memoised
        return _pgd_attack.__wrapped__(cfg, objective, bool(keep_best), geometry)


@functools.lru_cache(maxsize=128)
def _pgd_attack(cfg: PGDConfig, objective: Objective, keep_best: bool,
                geometry: threats.Geometry | None = None) -> AttackFn:
    def attack(model, obs, target, eps, keys):
        noise = row_noise(keys, obs[0].size) if cfg.random_start else None
        return pgd(objective(model, target), obs, eps, cfg.alpha(eps), steps=cfg.steps,
                   bounds=cfg.bounds, noise=noise, keep_best=keep_best, geometry=geometry)

    return attack


# --------------------------------------------------------------------------- combinators: one
# attacker from several

# A judge ranks one attempt's result per row: ``judge(model, x (R, *S), target (R,)) -> (won (R,)
# bool, rank (R,) float)``, ``won`` the attacker's goal met at ``x``, ``rank`` how near it came
# (lower is nearer; looked at only where no attempt won).
Judge = Callable[[Model, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def target_margin(logits: jax.Array, target: jax.Array) -> jax.Array:
    """``(R,)``: the runner-up logit minus the target's (< 0: the target is the greedy
    action, up to ties)."""
    t_logit = jnp.take_along_axis(logits, target[:, None], axis=-1)[:, 0]
    others = jnp.where(jax.nn.one_hot(target, logits.shape[-1], dtype=bool), -jnp.inf, logits)
    return jnp.max(others, axis=-1) - t_logit


def target_judge(model: Model, x: jax.Array, target: jax.Array):
    """The detector-blind attacker's judge: won = the greedy action is the target; rank = the
    target's margin (:func:`target_margin`)."""
    logits, _ = model(x)
    return jnp.argmax(logits, -1) == target, target_margin(logits, target)


def attempt_keys(keys: jax.Array, i: int) -> jax.Array:
    """The one key scheme of every combinator: attempt ``i`` of an attacker runs on the rows'
    own keys when ``i = 0`` and on ``fold_in(row key, i)`` after, so that attempt 0 of a
    best-of is the attacker it wraps, to the bit, and no two attempts share a random start."""
    return keys if i == 0 else jax.vmap(lambda k: jax.random.fold_in(k, i))(keys)


@dataclass(frozen=True, eq=False)
class BestOf:
    """An :data:`AttackFn` made of several: every attempt runs on the batch (attempt ``i`` on
    :func:`attempt_keys`), and per row the first attempt that ``judge`` says won is kept, else
    the one of the lowest rank (the first of equals). Restarts (:func:`restarts`) and a grid
    of λ (:func:`jaxguard.adaptive.lam_grid`) are this one combinator; an attacker that can
    query its goal tries them all and keeps what works. :meth:`picked` also returns each row's
    attempt. Hashed by identity, as the engine's compiled step is memoised per attacker."""

    attempts: tuple
    judge: Judge

    def __post_init__(self):
        object.__setattr__(self, "attempts", tuple(self.attempts))
        if not self.attempts:
            raise ValueError("BestOf needs at least one attempt")

    def picked(self, model, obs, target, eps, keys):
        """``(x_adv (R, *S), attempt (R,) int32)``: each row's kept result and its attempt."""
        xs, won, rank = [], [], []
        for i, attack in enumerate(self.attempts):
            x = attack(model, obs, target, eps, attempt_keys(keys, i))
            w, r = self.judge(model, x, target)
            xs.append(x)
            won.append(w)
            rank.append(r)
        if len(xs) == 1:
            return xs[0], jnp.zeros(obs.shape[0], jnp.int32)
        xs, won, rank = jnp.stack(xs), jnp.stack(won), jnp.stack(rank)
        pick = jnp.where(won.any(0), jnp.argmax(won, 0), jnp.argmin(rank, 0)).astype(jnp.int32)
        return xs[pick, jnp.arange(obs.shape[0])], pick

    def __call__(self, model, obs, target, eps, keys):
        return self.picked(model, obs, target, eps, keys)[0]


def best_of(attempts, judge: Judge = target_judge) -> AttackFn:
    """:class:`BestOf` of ``attempts``; one attempt is that attacker itself."""
    attempts = tuple(attempts)
    return attempts[0] if len(attempts) == 1 else BestOf(attempts, judge)


@dataclass(frozen=True, eq=False)
class Chunked:
    """An :data:`AttackFn` run on fixed-size chunks of ``chunk`` rows, one after another
    (``lax.map`` over the batch cut into chunks, the last one padded with copies of the last
    row, whose results are dropped): XLA compiles the attack for a ``chunk``-row batch whatever
    the caller's batch, so a row's result does not depend on how many rows share the call,
    only on the chunk it falls in (XLA picks kernels by shape: without chunking a row's
    iterates can differ in the last bits between batches of different sizes, and PGD can
    amplify them; docs/batching.md). A batch of at most ``chunk`` rows is padded to one chunk.
    Hashed by identity, as :class:`BestOf`."""

    attack: Callable
    chunk: int

    def __post_init__(self):
        if isinstance(self.chunk, bool) or not isinstance(self.chunk, int) or self.chunk < 1:
            raise ValueError(f"chunk must be an integer >= 1, got {self.chunk!r}")

    def __call__(self, model, obs, target, eps, keys):
        return chunk_map(lambda o, t, e, k: self.attack(model, o, t, e, k),
                         (obs, target, eps, keys), self.chunk)


def chunk_map(fn: Callable, rows, chunk: int):
    """``fn(*rows)`` computed on fixed chunks of ``chunk`` rows: every leaf of the pytree
    ``rows`` (its leading axis the rows) cut into chunks, the last padded with copies of the
    last row, ``fn`` run on one chunk after another (``lax.map``, not vmap: vmap would merge
    the chunks back into one batch-sized GEMM), the results put back in order and the padding
    dropped. What :class:`Chunked` and the rollouts' chunked step
    (:func:`jaxguard.campaign.make_step_fn`) both stand on."""
    n_rows = jax.tree_util.tree_leaves(rows)[0].shape[0]
    n = -(-n_rows // chunk)
    pad = n * chunk - n_rows

    def cut(a):
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])
        return a.reshape(n, chunk, *a.shape[1:])

    out = jax.lax.map(lambda r: fn(*r), jax.tree_util.tree_map(cut, tuple(rows)))
    return jax.tree_util.tree_map(lambda a: a.reshape(n * chunk, *a.shape[2:])[:n_rows], out)


def chunked(attack, chunk: int | None):
    """``attack`` on fixed chunks of ``chunk`` rows (:class:`Chunked`), memoised per (attack,
    chunk) so that the engine's compiled step is reused; None: ``attack`` itself, one batch."""
    if chunk is None:
        return attack
    try:
        return _chunked(attack, chunk)
    except TypeError:  # an unhashable chunk: Chunked names it
        return Chunked(attack, chunk)


@functools.lru_cache(maxsize=128)
def _chunked(attack, chunk: int) -> Chunked:
    return Chunked(attack, chunk)


def restarts(cfg: PGDConfig, objective: Objective = targeted_ce_objective, n: int = 1, *,
             judge: Judge = target_judge, keep_best: bool = False,
             geometry: threats.Geometry | None = None) -> AttackFn:
    """``n`` runs of ``cfg``'s PGD on ``objective``, the best per row (:class:`BestOf`): the
    first exactly as ``cfg`` says (from x itself without ``random_start``), the others from
    uniform points of the ε-ball (each from its own keys, :func:`attempt_keys`); ``geometry``:
    a threat model's (:func:`pgd`)."""
    if isinstance(n, bool) or int(n) < 1:
        raise ValueError(f"restarts must be >= 1, got {n!r}")
    first = pgd_attack(cfg, objective, keep_best=keep_best, geometry=geometry)
    again = pgd_attack(replace(cfg, random_start=True), objective, keep_best=keep_best,
                       geometry=geometry)
    return best_of((first,) + (again,) * (int(n) - 1), judge)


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
