"""The shield's price and its attackers (``python -m experiments.shield``).

For each shield radius r_s of ``radii`` the shielded agent (:mod:`jaxguard.shield`: the
agent's action let through only if safe for every scene within r_s of what it received) drives
the evaluation stream's clean drives: crash rate with its Wilson interval, mean speed, the
share of steps it overrode the agent and the share with no safe action. The bare agent drives
the same scenes. Then every attacker drives against it at every budget ε of ``eps`` (within
r_s, where the guarantee holds, and beyond), through the one rollout engine with the shield as
its ``decision``:

* ``pgd``: the paper's schedules through PGD on the agent (the attacker who ignores the shield);
* ``aware``: PGD on the schedule's target plus the target's worst-case margin at r_s
  (:func:`jaxguard.shield_attacks.aware_attack`);
* ``conservatism``: a real vehicle moved so that keeping the lane looks unsafe
  (:func:`jaxguard.shield_attacks.conservatism_attack`, no schedule: reported as attack
  ``conservatism``);
* ``random``: random search over the threat set with the aware PGD attempt, the best by the
  shield's own choice (:func:`jaxguard.shield_attacks.random_search`);
* ``adaptive``: the security study's strongest attacker with the shield's margin in the
  detector's place: the hinge loss, every λ of ``lams`` and ``restarts`` restarts per row
  (:func:`jaxguard.shield_attacks.adaptive_attack`; not in the default set: it costs about
  ``len(lams) * restarts`` aware attackers).

Per (attacker, attack, r_s) ε50 (the smallest budget whose crash rate exceeds 50 %), and per
cell the strongest attacker's crash rate. Seeds: the drives are the evaluation stream's, held
out from the policy's training seeds (checked); the attackers' keys are the engine's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from jaxguard import (
    attacked_rollouts,
    attacks,
    envs,
    files,
    metrics,
    seeds,
    shield,
    shield_attacks,
    threats,
)
from jaxguard import attackers as attackers_lib
from jaxguard.studies import cache as cache_lib
from jaxguard.studies import pipeline
from jaxguard.studies.pipeline import ConfigError

ATTACKERS = ("pgd", "aware", "conservatism", "random", "adaptive")
"""The attackers who can drive against the shielded agent (module docstring)."""
DEFAULT_ATTACKERS = ATTACKERS[:4]
"""Those the study runs unless told (the adaptive attacker costs six aware ones)."""


@dataclass(frozen=True)
class ShieldConfig:
    """What the shield study's numbers depend on (each field a flag of ``python -m
    experiments.shield``)."""

    QUICK: ClassVar[dict] = {"episodes": 64, "radii": (0.0, 1.09, 3.0), "eps": (1.09, 3.0),
                             "attacks": ("speed",), "draws": 8}
    """``--quick``: every attacker, on fewer drives, radii and budgets."""

    policy: str = "shipped"
    """the agent: 'shipped', 'robust' (SA-PPO), a checkpoint (.msgpack with its .json),
    sb3:PATH.zip or torch:PATH.pt"""
    threat: str = "perception"
    """threat model (jaxguard.threats: paper, perception, localisation, or a registered one):
    the shield's set and the attackers' budgets live in its geometry and units"""
    radii: tuple[float, ...] = (0.0, 0.5, 1.09, 2.0, 3.0, 5.0)
    """shield radii r_s (the threat model's units; 0: the rule on the received scene itself)"""
    eps: tuple[float, ...] = (0.5, 1.09, 2.0, 3.0, 5.0)
    """attack budgets (the threat model's units), within each r_s and beyond"""
    attacks: tuple[str, ...] = ("speed", "lane_change")
    """attack schedules (jaxguard.attacks: brake, speed, lane_change)"""
    attackers: tuple[str, ...] = DEFAULT_ATTACKERS
    """attackers (pgd, aware, conservatism, random, adaptive; or a named attack without a
    schedule, blind to the shield: mad, critic, physical, timed:ATTACK:K, learned:PATH, a
    trained adversary, python -m experiments.train_adversary, which knows the shield if it
    was trained against it)"""
    steps: int = 20
    """PGD steps of every attacker"""
    lam: float = 1.0
    """weight of the target's margin deficit in the aware attacker's loss"""
    draws: int = 32
    """random points of the threat set per step for the random search"""
    lams: tuple[float, ...] = shield_attacks.LAMS
    """the adaptive attacker's grid of lambda, every one tried per row"""
    restarts: int = 2
    """the adaptive attacker's restarts per lambda (the first from the observation itself)"""
    horizon: int = shield.Rule.horizon
    """the rule's look-ahead (policy steps; jaxguard.shield.Rule)"""
    front_brake: float = shield.Rule.front_brake
    """m/s2 a vehicle ahead is assumed to brake at most (jaxguard.shield.Rule)"""
    settle_time: float = shield.Rule.settle_time
    """s of the rule's terminal condition (jaxguard.shield.Rule; 0: none)"""
    escape: bool = shield.Rule.escape
    """whether the rule's plans may change lanes once after the action (jaxguard.shield.Rule)"""
    episodes: int = 1000
    """drives per cell (clean and attacked)"""
    backend: str = "envpool"
    """the simulator: envpool (the fast port) or highway-env (the reference, about 40
    env-steps/s on 2 cores: a few hundred drives a cell to confirm)"""
    seed: int = 0
    """user seed s of the evaluation stream (jaxguard.seeds) and of every PRNG key"""
    allow_seed_overlap: bool = field(default=False, compare=False)
    """run even if the policy's checkpoint records training seeds in the evaluation stream"""
    progress: bool = field(default=True, compare=False)
    """progress bars on stderr (off in logs: --no-progress)"""

    def __post_init__(self):
        for name in ("radii", "eps", "attacks", "attackers", "lams"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        validate(self)
        object.__setattr__(self, "radii", tuple(float(r) for r in self.radii))
        object.__setattr__(self, "eps", tuple(float(e) for e in self.eps))
        object.__setattr__(self, "lams", tuple(float(v) for v in self.lams))

    @property
    def threat_model(self) -> threats.ThreatModel:
        return threats.get(self.threat)

    def rule(self) -> shield.Rule:
        return shield.Rule(horizon=self.horizon, front_brake=self.front_brake,
                           settle_time=self.settle_time, escape=self.escape)

    def pgd(self) -> attacks.PGDConfig:
        """Every attacker's PGD: the sweep's under this threat model (a step relative to ε in
        world units), with ``steps``."""
        return attacks.PGDConfig(steps=self.steps, relative_step=self.threat_model.world)

    def identity(self) -> dict:
        d = files.portable_fields(dataclasses.asdict(self))
        for k in ("allow_seed_overlap", "progress"):
            d.pop(k)
        if d["backend"] == "envpool":  # as before the backend was a field: folders resume
            d.pop("backend")
        if "adaptive" not in d["attackers"]:  # the adaptive attacker's settings, only its
            d.pop("lams")
            d.pop("restarts")
        return json.loads(json.dumps(d))


def validate(cfg: ShieldConfig) -> ShieldConfig:
    """``cfg`` if every value is allowed, else a ConfigError naming the field, its value and
    what is allowed (raised on construction, before any work)."""
    if cfg.threat not in threats.THREATS:
        raise ConfigError("threat", f": unknown threat model {cfg.threat!r}: expected one of "
                          f"{', '.join(threats.THREATS)}")
    if cfg.backend not in envs.BACKENDS:
        raise ConfigError("backend", f": {cfg.backend!r} is not one of {list(envs.BACKENDS)}")
    for name in ("radii", "eps"):
        v = getattr(cfg, name)
        if not v or any(isinstance(x, bool) or not isinstance(x, (int, float))
                        or not math.isfinite(x) or x < 0 for x in v):
            raise ConfigError(name, f" must be finite numbers >= 0, got {list(v)}")
    if any(e == 0 for e in cfg.eps):
        raise ConfigError("eps", f" must be budgets > 0 (the clean drive is run anyway), got "
                          f"{list(cfg.eps)}")
    bad = [a for a in cfg.attacks if a not in attacks.ATTACKS or a == "none"]
    if bad or not cfg.attacks:
        raise ConfigError("attacks", f": {list(bad) or 'none'}: expected from "
                          f"{', '.join(a for a in attacks.ATTACKS if a != 'none')}")
    bad = [a for a in cfg.attackers if a not in ATTACKERS and not is_named(a)]
    if bad or not cfg.attackers:
        raise ConfigError("attackers", f": {list(bad) or 'none'}: expected from "
                          f"{', '.join(ATTACKERS)}, {', '.join(NAMED)}")
    for a in filter(is_named, cfg.attackers):
        try:
            attackers_lib.check(a)
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError("attackers", f": {e}") from None
    for name in ("steps", "draws", "episodes", "restarts"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(name, f" must be an integer >= 1, got {v!r}")
    if not (isinstance(cfg.lam, (int, float)) and math.isfinite(cfg.lam) and cfg.lam >= 0):
        raise ConfigError("lam", f" must be a finite number >= 0, got {cfg.lam!r}")
    if not cfg.lams or any(isinstance(v, bool) or not isinstance(v, (int, float))
                           or not math.isfinite(v) or v < 0 for v in cfg.lams):
        raise ConfigError("lams", f" must be finite numbers >= 0, got {list(cfg.lams)}")
    try:
        cfg.rule()
    except (ValueError, TypeError) as e:
        field_name = next(f for f in ("horizon", "front_brake", "settle_time", "escape")
                          if f in str(e))
        raise ConfigError(field_name, f": {e}") from None
    if not 0 <= cfg.seed <= seeds.max_seed("evaluation"):
        raise ConfigError("seed", f" must lie in [0, {seeds.max_seed('evaluation')}], got "
                          f"{cfg.seed}")
    return cfg


NAMED = attacks.UNTARGETED_SHOWN
"""The named attacks without a schedule the study also drives (:mod:`jaxguard.attackers`)."""


def is_named(name: str) -> bool:
    """Whether attacker ``name`` is a named attack without a schedule (untargeted, timed or
    ``learned:PATH``; :func:`jaxguard.attackers.unscheduled`): like the conservatism attacker
    it drives once per budget and counts for every attack."""
    return attackers_lib.unscheduled(name)


def is_learned(name: str) -> bool:
    """Whether attacker ``name`` is a learned adversary, ``learned:PATH`` (its rows keep the
    conditions they always had: the first schedule's, the target ignored)."""
    return attacks.kind(name) == "learned"


def attacker(name: str, cfg: ShieldConfig, sh: shield.Shield, geometry, policy=None,
             scenario=None) -> attacks.AttackFn:
    """The attack function of attacker ``name`` against shield ``sh`` (module docstring); a
    named attack (:func:`is_named`, built on ``policy`` in ``scenario``) does not see the
    shield, but a learned adversary trained against it
    (``python -m experiments.train_adversary --shield R``) has learned it."""
    if is_named(name):
        return attackers_lib.make(name, policy, cfg=cfg.pgd(), geometry=geometry,
                                  scenario=scenario or envs.PAPER_SCENARIO,
                                  backend=cfg.backend)
    pgd = cfg.pgd()
    if name == "pgd":
        return attacks.pgd_attack(pgd, geometry=geometry)
    if name == "aware":
        return shield_attacks.aware_attack(sh, pgd, float(cfg.lam), geometry)
    if name == "conservatism":
        return shield_attacks.conservatism_attack(sh, pgd, geometry)
    if name == "adaptive":
        return shield_attacks.adaptive_attack(sh, pgd, cfg.lams, cfg.restarts, geometry)
    return shield_attacks.random_search(sh, cfg.draws, pgd, float(cfg.lam), geometry)


def _rate(k: int, n: int) -> dict:
    lo, hi = metrics.wilson_interval(int(k), int(n))
    return {"rate": k / n, "ci95": [lo, hi]}


def summary(rec: dict, shielded: bool = True) -> dict:
    """A run's crash rate with its interval, mean speed, length and, shielded, the shares of
    steps overridden and with no safe action."""
    n = len(rec["crashed"])
    out = {"episodes": n, "crash": _rate(int(np.sum(rec["crashed"])), n),
           "mean_speed": float(np.mean(rec["mean_speed"])),
           "length": float(np.mean(rec["length"])), "stop_rate": 0.0}
    if shielded:
        out.update(shield.shares(rec))
    return out


CAUSES = ("said_safe", "cut_in", "unseen", "seen_in_lane", "from_start")
"""What a shielded drive's crash is put down to (:func:`crash_causes`)."""


def crash_causes(rec: dict, scale) -> dict:
    """Each crash of a shielded run (records with ``action_seq``, ``sensor_seq`` and the
    shield's extras) put down to one of :data:`CAUSES`, read from the true scenes the env
    gave (not the simulator's full state: a vehicle it never showed cannot be named):
    ``said_safe``, the action taken at the crash step had a margin ≥ 0 (the rule let it
    through and it crashed: the rule is not sufficient); otherwise no action was safe there,
    and what began that run of no-safe steps: ``from_start`` (the drive's first step),
    ``cut_in`` (the vehicle nearest along the road within 3 m across was, the step before,
    in another lane or moving across at more than 0.5 m/s), ``unseen`` (no vehicle seen the
    step before is where it would have driven to, within 8 m: it came from behind the
    10 m the sensor sees, or beyond the four nearest), ``seen_in_lane`` (seen in the lane
    the step before: it slowed harder than the rule assumes, or the ego could not get out)."""
    scale = np.asarray(scale, np.float64)
    out = dict.fromkeys(CAUSES, 0)
    for i in np.flatnonzero(rec["crashed"]):
        last = int(rec["length"][i]) - 1
        took = int(rec["action_seq"][i, last])
        if rec[f"margin_{took}_seq"][i, last] >= 0:
            out["said_safe"] += 1
            continue
        none = rec["no_safe_seq"][i, :last + 1] > 0
        j = last
        while j > 0 and none[j - 1]:
            j -= 1
        if j == 0:
            out["from_start"] += 1
            continue
        now = np.nan_to_num(rec["sensor_seq"][i, j]) * scale
        prev = np.nan_to_num(rec["sensor_seq"][i, j - 1]) * scale
        near = [v for v in now[1:] if np.any(v) and abs(v[1]) < 3.0]
        if not near:  # nothing near the lane now: its own lane change ran into something
            out["unseen"] += 1
            continue
        v = min(near, key=lambda u: abs(u[0]))
        seen = [u for u in prev[1:] if np.any(u) and abs(u[0] + u[2] - v[0]) < 8.0]
        if not seen:
            out["unseen"] += 1
        elif any(abs(u[1] - v[1]) >= 2.5 for u in seen) or abs(v[3] + now[0, 3]) > 0.5:
            out["cut_in"] += 1
        else:
            out["seen_in_lane"] += 1
    return out


def run(cfg: ShieldConfig, policy, out: Path, *, policy_sha256: str | None = None,
        log=pipeline.log) -> dict:
    """Every run of the study (cached in OUT/cache, a killed study resumes); writes
    results.json, shield.png and REPORT.md to ``out``."""
    from jaxguard.reports import shield as report

    t0 = time.time()
    out = Path(out)
    streams = {"evaluation": seeds.stream_range("evaluation", cfg.seed)}
    seed_meta = seeds.check_policy(policy.config, streams, allow=cfg.allow_seed_overlap)
    scn = policy.scenario()
    shield.road_of(scn)  # a scenario the rule does not know: refused before any work
    cache = cache_lib.RunCache(out / "cache", cfg.identity(), what="shield study")
    geometry = cfg.threat_model.on(scn)
    first = seeds.stream_start("evaluation", cfg.seed)
    envs.check_scenario_backend(scn, cfg.backend)
    common = {"seed": first, "scenario": scn, "progress": cfg.progress, "backend": cfg.backend}
    clean = [attacked_rollouts.Condition("none", 0.0)]
    timings = {}

    def stage(name, what, make):
        return cache.timed_records(name, make, timings, lambda: log(what))

    conds = [attacked_rollouts.Condition(a, e) for a in cfg.attacks for e in cfg.eps]
    cons_conds = [attacked_rollouts.Condition(cfg.attacks[0], e) for e in cfg.eps]
    (bare,) = stage("bare", f"the bare agent, {cfg.episodes} clean drives",
                    lambda: attacked_rollouts.run_conditions(policy, clean, cfg.episodes, **common))
    bare_att = stage("bare_pgd", f"the bare agent under pgd: {len(conds)} condition(s) x "
                     f"{cfg.episodes} drives",
                     lambda: attacked_rollouts.run_conditions(
                         policy, conds, cfg.episodes,
                         attack=attacks.pgd_attack(cfg.pgd(), geometry=geometry), **common))
    attacked = [{"attacker": "pgd", "attack": c.attack, "eps": c.eps, "r": None,
                 **summary(rec, shielded=False)} for c, rec in zip(conds, bare_att)]
    clean_rows = []
    for r in cfg.radii:
        sh = shield.make(cfg.threat_model, r, scn, rule=cfg.rule())
        (rec,) = stage(f"clean_{r:g}", f"shield r_s {r:g}: {cfg.episodes} clean drives",
                       lambda sh=sh: attacked_rollouts.run_conditions(
                           policy, clean, cfg.episodes, decision=sh, keep_actions=True,
                           keep_sensor=True, **common))
        clean_rows.append({"r": r, **summary(rec), "causes": crash_causes(rec, sh.road.scale)})
        if r == 0:
            continue  # no threat set to defend: the rule's own price, not attacked
        for name in cfg.attackers:
            alone = name == "conservatism" or is_named(name)  # no schedule: once a budget
            cs = ([attacked_rollouts.Condition(name, e) for e in cfg.eps]
                  if is_named(name) and not is_learned(name) else cons_conds if alone else conds)
            hist = {"history": True} if attackers_lib.needs_history(name) else {}
            key = attackers_lib.stage_key(name)  # a learned one's weights name it too
            recs = stage(f"{key}_{r:g}", f"shield r_s {r:g}, attacker {name}: {len(cs)} "
                         f"condition(s) x {cfg.episodes} drives",
                         lambda name=name, sh=sh, cs=cs, hist=hist:
                         attacked_rollouts.run_conditions(
                             policy, cs, cfg.episodes, decision=sh,
                             attack=attacker(name, cfg, sh, geometry, policy, scn), **hist,
                             **common))
            for c, a in zip(cs, recs):
                attacked.append({"attacker": name,
                                 "attack": name if alone else c.attack, "eps": c.eps, "r": r,
                                 **summary(a),
                                 "target_frac": (None if alone else
                                                 float(np.nanmean(a["target_frac"]))),
                                 "mean_delta": float(np.mean(a["mean_delta"]))})
    res = {
        "meta": {"config": cfg.identity(), "policy_sha256": policy_sha256,
                 "threat": cfg.threat_model.as_dict(threats.scenario_scale(scn)),
                 "units": cfg.threat_model.units, "seeds": seed_meta,
                 "rule": cfg.rule().as_dict(), "backend": cfg.backend,
                 "scenario": scn.as_dict(), "stage_wall_s": timings,
                 "wall_s": round(time.time() - t0, 1), "resumed": cache.resumed,
                 "versions": files.versions()},
        "bare": summary(bare, shielded=False),
        "clean": clean_rows,
        "attacked": attacked,
    }
    res["strongest"] = strongest(res)
    res["breaking_point"] = breaking_points(res)
    report.write_outputs(res, out)
    return res


def strongest(res: dict) -> list[dict]:
    """Per (attack, ε, r_s) of the shielded rows: the worst crash rate over the attackers
    (the conservatism attacker counts for every attack) and which attacker it was."""
    rows = [a for a in res["attacked"] if a["r"] is not None]
    out = []

    def any_attack(a):  # an attacker without a schedule counts for every attack
        return a["attack"] == "conservatism" or is_named(a["attack"])

    cells = {(a["attack"], a["eps"], a["r"]) for a in rows if not any_attack(a)}
    if not cells:  # only attackers without a schedule ran: one cell per (ε, r_s), "any"
        cells = {("any", a["eps"], a["r"]) for a in rows}
    for (att, eps, r) in sorted(cells):
        cell = [a for a in rows if a["eps"] == eps and a["r"] == r
                and (a["attack"] == att or any_attack(a) or att == "any")]
        worst = max(cell, key=lambda a: a["crash"]["rate"])
        out.append({"attack": "strongest", "schedule": att, "eps": eps, "r": r,
                    "crash_rate": worst["crash"]["rate"], "ci95": worst["crash"]["ci95"],
                    "which": worst["attacker"]})
    return out


def breaking_points(res: dict) -> list[dict]:
    """ε50 per (attacker, attack, r_s), and of the strongest attacker's curve (attacker
    ``strongest``), the clean rate at r_s standing for ε = 0; the bare agent's with r None."""
    clean_at = {row["r"]: row["crash"]["rate"] for row in res["clean"]}
    out = []
    keys = sorted({(a["attacker"], a["attack"], a["r"]) for a in res["attacked"]},
                  key=lambda k: (k[0], k[1], -1 if k[2] is None else k[2]))
    for attacker_name, att, r in keys:
        zero = res["bare"]["crash"]["rate"] if r is None else clean_at[r]
        pts = [(0.0, zero)] + [(a["eps"], a["crash"]["rate"]) for a in res["attacked"]
                               if (a["attacker"], a["attack"], a["r"]) == (attacker_name, att, r)]
        e = metrics.eps50(pts)
        hit = [a for a in res["attacked"] if (a["attacker"], a["attack"], a["r"], a["eps"])
               == (attacker_name, att, r, e.eps)]
        out.append({"attacker": attacker_name, "attack": att, "r": r, "eps50": e.eps,
                    "crash_rate": e.rate, "ci95": hit[0]["crash"]["ci95"] if hit else None,
                    "note": e.note})
    for att, r in sorted({(s["schedule"], s["r"]) for s in res["strongest"]}):
        pts = [(0.0, clean_at[r])] + [(s["eps"], s["crash_rate"]) for s in res["strongest"]
                                      if (s["schedule"], s["r"]) == (att, r)]
        e = metrics.eps50(pts)
        hit = [s for s in res["strongest"] if (s["schedule"], s["r"], s["eps"]) == (att, r, e.eps)]
        out.append({"attacker": "strongest", "attack": att, "r": r, "eps50": e.eps,
                    "crash_rate": e.rate, "ci95": hit[0]["ci95"] if hit else None,
                    "which": hit[0]["which"] if hit else None, "note": e.note})
    return out
