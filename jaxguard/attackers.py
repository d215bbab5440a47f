"""Every named attacker, in one place: the attack a study's ``--attacks`` names, as the
:data:`jaxguard.attacks.AttackFn` its rollouts run.

* the schedules (``brake``, ``speed``, ``lane_change``; :data:`jaxguard.attacks.SCHEDULES`):
  targeted PGD towards the schedule's action on each step (the paper's, or an attacker a study
  is handed in its place, e.g. a detector-aware one), the target coming from the engine;
* the untargeted attacks (``mad``, ``critic``, ``physical``; :mod:`jaxguard.untargeted`): their
  own loss in the same loop, the schedule's target ignored;
* a learned adversary, ``learned:PATH`` (:mod:`jaxguard.adversary`): its policy's perturbation
  of the true scene, at each row's ε;
* a strategically timed attack, ``timed:ATTACK:K`` (:mod:`jaxguard.timed`): ATTACK on at most K
  steps of a drive, the victim's most decided ones; it reads the drive's history
  (:func:`needs_history`).

A study runs each attack's conditions in their own rollout call (its own vector env), so each
call has one attacker and the schedules' calls are what they always were.
"""

from __future__ import annotations

from jaxguard import attacks, envs, threats, untargeted


def make(name: str, policy, *, cfg: attacks.PGDConfig = attacks.PAPER_PGD,
         geometry: threats.Geometry | None = None,
         scenario: envs.Scenario = envs.PAPER_SCENARIO,
         targeted: attacks.AttackFn | None = None, backend: str = "envpool"):
    """The attacker of attack ``name`` (one of :data:`jaxguard.attacks.NAMED` but ``none``) on
    ``policy``: ``cfg``'s PGD in ``geometry`` (None: the paper's threat model) on the schedule
    (or ``targeted`` in its place, for the schedules only), or the untargeted attack's own; a
    timed one is a :data:`jaxguard.attacks.HistoryAttackFn` whose threshold is set on clean
    drives of ``backend``."""
    attacks.check_attack(name, attacks.NAMED[1:])
    if attacks.kind(name) == "timed":
        from jaxguard import timed

        inner, k = attacks.timed_parts(name)
        return timed.timed_attack(
            make(inner, policy, cfg=cfg, geometry=geometry, scenario=scenario,
                 targeted=targeted), k, timed.threshold(policy, k, scenario, backend))
    if attacks.kind(name) == "learned":
        from jaxguard import adversary  # flax checkpoints: only where one is named

        return adversary.learned_attack(name[len(attacks.LEARNED):], geometry)
    if name in attacks.UNTARGETED:
        return untargeted.make(name, policy, cfg=cfg, geometry=geometry, scenario=scenario)
    return attacks.pgd_attack(cfg, geometry=geometry) if targeted is None else targeted


def unscheduled(name: str) -> bool:
    """Whether ``name`` is a named attack with no schedule of its own (an untargeted, learned
    or timed one, :data:`jaxguard.attacks.UNTARGETED`): a study that also runs its own
    attackers (the shield's, the certified guard's) drives it once per budget beside them, and
    counts it for every schedule."""
    return attacks.kind(name) in attacks.UNTARGETED


def stage_key(name: str) -> str:
    """What a study's cached stage of attack ``name`` is named by: the name, and for a learned
    adversary its weights' sha256 too (``learned:PATH#<12 hex>``), so that a checkpoint
    retrained under the same path runs again instead of being read back stale."""
    if attacks.kind(name) != "learned":
        return name
    from jaxguard import adversary

    return f"{name}#{adversary.digest(name[len(attacks.LEARNED):])[:12]}"


def needs_history(name: str) -> bool:
    """Whether the attacker of ``name`` reads the drive's history (the rollouts' ``history``)."""
    return attacks.kind(name) == "timed"


def split_by_attacker(conditions) -> list[list]:
    """Conditions grouped so that each group runs with one attacker: every schedule together
    (they share the targeted attacker, the target per row), each untargeted attack alone; in
    the order of their first condition."""
    groups: dict[str, list] = {}
    for c in conditions:
        key = "schedules" if attacks.is_targeted(c.attack) else c.attack
        groups.setdefault(key, []).append(c)
    return list(groups.values())


def check(name: str) -> str:
    """``name`` if it is an attack a study can run (:data:`jaxguard.attacks.NAMED` but
    ``none``; a ``learned:PATH`` whose checkpoint exists), else a ValueError or
    FileNotFoundError saying what is wrong; no attacker is built."""
    attacks.check_attack(name, attacks.NAMED[1:])
    if attacks.kind(name) == "learned":
        from jaxguard import adversary

        adversary.check(name[len(attacks.LEARNED):])
    return name
