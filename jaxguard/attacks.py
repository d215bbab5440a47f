"""The attacks a study names: the paper's schedules and every named attack, and the attack
function the rollouts take.

* the schedules (:data:`SCHEDULES`: a target action on even and on odd steps) and the names of
  every attack a condition may carry (:data:`NAMED`: the schedules, the untargeted, learned and
  timed attacks), with their checks;
* :data:`AttackFn`, the one form the batched rollouts take an attacker in (so they know no
  attacker), the :class:`History` a history-aware attacker reads, and :func:`pgd_attack`, which
  builds an AttackFn from a :class:`PGDConfig` and an objective, with :func:`restarts`.

The PGD loop itself, its losses and its Foolbox front ends are :mod:`jaxguard.pgd`; the
combinators (``BestOf``, ``Chunked``) are :mod:`jaxguard.combinators`. Their names are handed on
here, as every module has always read them (``attacks.pgd``, ``attacks.BestOf``, ...).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import envs, threats
from jaxguard.combinators import (  # noqa: F401 (their home; the names every module reads here)
    BestOf,
    Chunked,
    Judge,
    attempt_keys,
    best_of,
    chunk_map,
    chunked,
    target_judge,
    target_margin,
)
from jaxguard.pgd import (  # noqa: F401 (the loop's home; the names every module reads here)
    PAPER_PGD,
    LogitsFn,
    LossFn,
    Model,
    Objective,
    PGDConfig,
    logits_model,
    pgd,
    pgd_l2,
    pgd_l2_rows,
    random_start,
    row_noise,
    row_norm,
    step_sizes,
    success,
    targeted_ce,
    targeted_ce_objective,
    unit_ball_start,
)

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
SHOWN = {"learned": "learned:PATH", "timed": "timed:ATTACK:K"}
"""How an error message or ``--help`` writes the attacks named by a pattern."""
UNTARGETED_SHOWN = tuple(SHOWN.get(a, a) for a in UNTARGETED)
"""The attacks without a schedule as a message lists them (``mad``, ..., ``learned:PATH``)."""
ATTACK_IDS = {name: i for i, name in enumerate(NAMED)}
DESCRIPTIONS = {**{name: text for name, (_, text) in SCHEDULES.items()}, **UNTARGETED}
# (attacks, 2); an untargeted attack's row is a placeholder (IDLE): its attacker ignores it
_TARGETS = np.array([even_odd for even_odd, _ in SCHEDULES.values()]
                    + [(envs.IDLE, envs.IDLE)] * len(UNTARGETED), np.int32)


def check_attack(name: str, allowed: tuple[str, ...] = ATTACKS) -> str:
    """Return ``name`` if it is one of ``allowed`` (default: the schedules; ``learned`` in
    ``allowed`` admits every ``learned:PATH``, ``timed`` every well-formed
    ``timed:ATTACK:K``), else raise a ValueError naming the choices."""
    if kind(name) not in allowed or name in SHOWN:
        raise ValueError(f"unknown attack {name!r}: expected one of "
                         f"{', '.join(SHOWN.get(a, a) for a in allowed)}")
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


# --------------------------------------------------------------------------- attacks as the
# rollout engine takes them

# ``attack(model, obs (R, 5, 4), target (R,), eps (R,), keys (R, 2)) -> x_adv (R, 5, 4)``:
# traceable; one PRNG key per row, so a row's random start does not depend on its batch.
AttackFn = Callable[[Model, jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


class History(NamedTuple):
    """What a history-aware attacker remembers of each row's episode, carried across steps by
    the batched rollouts (``jaxguard.attacked_rollouts.run_conditions`` with ``history=True``): the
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


def pgd_attack(cfg: PGDConfig = PAPER_PGD, objective: Objective = targeted_ce_objective, *,
               keep_best: bool = False, geometry: threats.Geometry | None = None) -> AttackFn:
    """An :data:`AttackFn`: ``cfg``'s PGD on ``objective`` (default: the paper's targeted CE),
    with a random start drawn from each row's own key; ``geometry``: in a threat model's
    (:meth:`jaxguard.threats.ThreatModel.geometry`; None: the paper's), ε and the step in its
    units.

    The same (``cfg``, ``objective``, ``keep_best``, ``geometry``) gives the same function
    object, so that the rollout engine's compiled step (memoised per attack,
    :func:`jaxguard.attacked_rollouts.jitted_step`) is reused by every run of one attacker."""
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
