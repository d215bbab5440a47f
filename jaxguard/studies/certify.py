"""The certified guard: randomized smoothing with abstention to the failsafe, driven in closed
loop and judged against attackers who know it (``python -m experiments.certify``).

At each step the smoothed policy (:class:`jaxguard.smoothing.Smoothed`) takes the action most
of ``n0`` noise draws of the base policy vote for, on the observation it received, and ``n``
further draws count that action; the one-sided Clopper–Pearson bound at 1 − β on its share
gives the step's certified radius R = σ·Φ⁻¹(p_A) in the threat model's geometry (Cohen et al.
2019, with the noise shaped by the threat model: σ in its units, only on the entries it may
touch). The guard at radius r pulls over (the paper's failsafe, the episode ends as a stop) at
the first step whose R is below r. Certified at the received x' = x + δ, ‖δ‖ ≤ r: where
R(x') ≥ r the action is the smoothed policy's on the clean observation (up to β per step), so
an attacker inside r can force stops but, up to β, no action the clean smoothed policy would
not take.

One clean run of the smoothed policy records every step's count, so the guard is judged at
every r of ``radii`` from it offline: per r the clean stop rate (per drive) with its Wilson
interval, and the guarded crash rate; beside it the base policy's own clean drive and the
smoothed policy without a guard. Each attacker then drives against the smoothed policy at every
budget ε of ``eps``, and the guard defends r = ε: the crash and stop rates per attack, and how
far the crashes rise above the clean guarded rate (the certificate says: by at most β per
step; a rise beyond that is a hole to explain). The attackers:

* ``plain``: the sweep's PGD on the base policy (the attacker who ignores the smoothing);
* ``eot``: PGD on the smoothed policy's soft vote through an expectation over its noise,
  towards the schedule's target (:func:`jaxguard.smoothing.eot_attack`);
* ``abstain``: the same, aimed at the certificate: it lowers the clean action's soft vote to
  force stops;
* a named attack without a schedule (``mad``, ``critic``, ``physical``, ``timed:ATTACK:K``,
  ``learned:PATH``; :mod:`jaxguard.attackers`) on the base policy, once per budget: a learned
  adversary trained against this guard (``python -m experiments.train_adversary --certified
  R``) has learned its stops.

With ``conservative`` the study also drives :class:`jaxguard.smoothing.Conservative`, a
certificate of what matters that never pulls over: at each r = ε the car changes lanes only
where that change is certified at r and otherwise keeps its lane at the most cautious speed
command the votes' bound allows, so that under any attacker inside r it changes lanes only as
the clean smoothed policy would and commands no more speed than its median (up to β per step).
Its clean drives and every attacker are run at each ε (the decision depends on r); reported
are the crash rate and speed, how often it was more cautious than the votes' majority, and the
rise of the crashes above its own clean rate.

Seeds: the drives are the evaluation stream's (held out from the policy's training and
selection seeds, checked); every noise draw comes from the row's step key.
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

from jaxguard import attacked_rollouts, attacks, files, metrics, seeds, smoothing, threats
from jaxguard import attackers as attackers_lib
from jaxguard.studies import cache as cache_lib
from jaxguard.studies import pipeline
from jaxguard.studies.pipeline import ConfigError

ATTACKERS = ("plain", "eot", "abstain")
"""The attackers who drive against the smoothed policy (module docstring)."""


@dataclass(frozen=True)
class CertifyConfig:
    """What the certified guard's numbers depend on (each field a flag of ``python -m
    experiments.certify``)."""

    QUICK: ClassVar[dict] = {"episodes": 64, "attack_episodes": 64, "eot_draws": 8,
                             "eps": (1.0,)}
    """``--quick``: every run and attacker, on fewer drives and draws (under 3 minutes)."""

    policy: str = "shipped"
    """the base policy: 'shipped', 'robust' (SA-PPO), a checkpoint (.msgpack with its .json),
    sb3:PATH.zip or torch:PATH.pt"""
    threat: str = "perception"
    """threat model (jaxguard.threats: paper, perception, localisation; an l2 norm): the noise
    and the certificate live in its geometry and units"""
    sigma: float = 0.5
    """smoothing noise σ, in the threat model's units (metres and m/s for perception)"""
    n0: int = 64
    """noise draws per step that pick the action (CERTIFY's selection sample)"""
    n: int = 1024
    """noise draws per step that count it (the certificate's sample)"""
    beta: float = 0.001
    """the certificate's failure probability per step (one-sided Clopper-Pearson at 1 - beta)"""
    radii: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0)
    """radii r the guard defends, for the clean stop curve (the threat model's units)"""
    eps: tuple[float, ...] = (0.5, 1.0)
    """attack budgets (the threat model's units); at each the guard defends r = eps"""
    attacks: tuple[str, ...] = ("speed", "lane_change")
    """attack schedules (jaxguard.attacks: brake, speed, lane_change)"""
    attackers: tuple[str, ...] = ATTACKERS
    """attackers (plain, eot, abstain; or a named attack without a schedule on the base
    policy: mad, critic, physical, timed:ATTACK:K, learned:PATH)"""
    steps: int = 20
    """PGD steps of every attacker"""
    eot_draws: int = 32
    """noise draws of the EOT attackers' expectation"""
    restarts: int = 1
    """runs per row of each EOT attacker (its own random start and noise draws each), the best
    kept by the soft vote over 64 fixed draws (jaxguard.smoothing.eot_restarts); the plain
    attacker runs once"""
    conservative: bool = False
    """also drive the conservative certified policy (certified lane changes, a bound on the
    speed, no stops; jaxguard.smoothing.Conservative) at each eps, against every attacker"""
    episodes: int = 1000
    """clean drives (the base policy's and the smoothed policy's)"""
    attack_episodes: int = 1000
    """drives per attack x eps x attacker"""
    seed: int = 0
    """user seed s of the evaluation stream (jaxguard.seeds) and of every PRNG key"""
    allow_seed_overlap: bool = field(default=False, compare=False)
    """run even if the policy's checkpoint records training seeds in the evaluation stream"""
    progress: bool = field(default=True, compare=False)
    """progress bars on stderr (off in logs: --no-progress)"""

    def __post_init__(self):
        for name in ("radii", "eps", "attacks", "attackers"):
            v = getattr(self, name)
            object.__setattr__(self, name, tuple(v))
        object.__setattr__(self, "radii", tuple(float(r) for r in self.radii))
        object.__setattr__(self, "eps", tuple(float(e) for e in self.eps))
        validate(self)

    @property
    def threat_model(self) -> threats.ThreatModel:
        return threats.get(self.threat)

    def pgd(self) -> attacks.PGDConfig:
        """Every attacker's PGD: the sweep's under this threat model (a step relative to ε in
        world units), with ``steps``."""
        return attacks.PGDConfig(steps=self.steps, relative_step=self.threat_model.world)

    def identity(self) -> dict:
        """What the cached runs depend on (not the overlap permission or the bars)."""
        d = files.portable_fields(dataclasses.asdict(self))
        for k in ("allow_seed_overlap", "progress"):
            d.pop(k)
        if d["restarts"] == 1:  # as before restarts: earlier folders resume
            d.pop("restarts")
        return json.loads(json.dumps(d))


def validate(cfg: CertifyConfig) -> CertifyConfig:
    """``cfg`` if every value is allowed, else a ConfigError naming the field, its value and
    what is allowed (raised on construction, before any work)."""
    if cfg.threat not in threats.THREATS:
        raise ConfigError("threat", f": unknown threat model {cfg.threat!r}: expected one of "
                          f"{', '.join(threats.THREATS)}")
    if threats.get(cfg.threat).norm != "l2":
        raise ConfigError("threat", f": {cfg.threat!r} measures budgets in the "
                          f"{threats.get(cfg.threat).norm!r} norm; smoothing certifies l2 balls")
    if not (isinstance(cfg.sigma, (int, float)) and math.isfinite(cfg.sigma) and cfg.sigma > 0):
        raise ConfigError("sigma", f" must be a finite number > 0, got {cfg.sigma!r}")
    for name in ("n0", "n", "steps", "eot_draws", "restarts", "episodes", "attack_episodes"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(name, f" must be an integer >= 1, got {v!r}")
    if not (isinstance(cfg.beta, float) and 0 < cfg.beta < 1):
        raise ConfigError("beta", f" must lie in (0, 1), got {cfg.beta!r}")
    if not isinstance(cfg.conservative, bool):
        raise ConfigError("conservative", f" must be True or False, got {cfg.conservative!r}")
    for name in ("radii", "eps"):
        v = getattr(cfg, name)
        if not v or any(not math.isfinite(x) or x <= 0 for x in v):
            raise ConfigError(name, f" must be finite budgets > 0, got {list(v)}")
    bad = [a for a in cfg.attacks if a not in attacks.ATTACKS or a == "none"]
    if bad or not cfg.attacks:
        raise ConfigError("attacks", f": {list(bad) or 'none'}: expected from "
                          f"{', '.join(a for a in attacks.ATTACKS if a != 'none')}")
    bad = [a for a in cfg.attackers if a not in ATTACKERS and not attackers_lib.unscheduled(a)]
    if bad or not cfg.attackers:
        raise ConfigError("attackers", f": {list(bad) or 'none'}: expected from "
                          f"{', '.join((*ATTACKERS, *attacks.UNTARGETED_SHOWN))}")
    for a in filter(attackers_lib.unscheduled, cfg.attackers):
        try:
            attackers_lib.check(a)
        except (ValueError, FileNotFoundError) as e:
            raise ConfigError("attackers", f": {e}") from None
    if not 0 <= cfg.seed <= seeds.max_seed("evaluation"):
        raise ConfigError("seed", f" must lie in [0, {seeds.max_seed('evaluation')}], got "
                          f"{cfg.seed}")
    return cfg


def attacker(name: str, cfg: CertifyConfig, geometry, policy=None,
             scenario=None) -> attacks.AttackFn:
    """The attack function of attacker ``name`` (module docstring); a named one is built on
    ``policy`` (the base policy) in ``scenario``."""
    if attackers_lib.unscheduled(name):
        return attackers_lib.make(name, policy, cfg=cfg.pgd(), geometry=geometry,
                                  **({} if scenario is None else {"scenario": scenario}))
    if name == "plain":
        return attacks.pgd_attack(cfg.pgd(), geometry=geometry)
    aim = "target" if name == "eot" else "abstain"
    return smoothing.eot_restarts(cfg.pgd(), cfg.sigma, cfg.eot_draws, geometry, aim,
                                  cfg.restarts)


# --------------------------------------------------------------------------- offline judging


def _rate(k: int, n: int) -> dict:
    lo, hi = metrics.wilson_interval(int(k), int(n))
    return {"rate": k / n, "ci95": [lo, hi]}


def guarded(rec: dict, radius_seq: np.ndarray, r: float) -> dict:
    """The guard at radius ``r`` on recorded drives: it pulls over at the first step whose
    certified radius is below r (before that step's action), so a drive crashes guarded only
    if it crashed with no such step; stop and crash rates per drive with Wilson intervals."""
    stop_at = smoothing.first_below(radius_seq, r)
    stopped = stop_at >= 0
    crashed = np.asarray(rec["crashed"], bool) & ~stopped
    n = len(crashed)
    return {"r": r, "stop": _rate(int(stopped.sum()), n), "crash": _rate(int(crashed.sum()), n),
            "steps_to_stop": (float(np.mean(stop_at[stopped])) if stopped.any() else None)}


def radius_summary(radius_seq: np.ndarray, radii) -> dict:
    """Per-step certified radii: the share of steps that abstain, quantiles of R, and per r
    the share of steps certified at r."""
    R = np.asarray(radius_seq)[~np.isnan(radius_seq)]
    fin = R[np.isfinite(R)]
    return {"steps": int(R.size), "abstain_share": float(np.mean(np.isneginf(R))),
            # None where the quantile is an abstention (R = −inf)
            "quantiles": {str(q): (None if not R.size or np.isneginf(v := np.quantile(
                R, q, method="inverted_cdf")) else float(v)) for q in (0.01, 0.05, 0.1, 0.5)},
            "max": float(fin.max()) if fin.size else None,
            "certified_share": {f"{r:g}": float(np.mean(R >= r)) for r in radii}}


def drive_summary(rec: dict) -> dict:
    n = len(rec["crashed"])
    return {"episodes": n, "crash": _rate(int(np.sum(rec["crashed"])), n),
            "mean_speed": float(np.mean(rec["mean_speed"])),
            "length": float(np.mean(rec["length"]))}


# --------------------------------------------------------------------------- the study


def run(cfg: CertifyConfig, policy, out: Path, *, policy_sha256: str | None = None,
        log=pipeline.log) -> dict:
    """Every run of the study (cached in OUT/cache, a killed study resumes), judged offline;
    writes results.json, certify.png and REPORT.md to ``out``."""
    from jaxguard.reports import certify as report

    t0 = time.time()
    out = Path(out)
    streams = {"evaluation": seeds.stream_range("evaluation", cfg.seed)}
    seed_meta = seeds.check_policy(policy.config, streams, allow=cfg.allow_seed_overlap)
    cache = cache_lib.RunCache(out / "cache", cfg.identity(), what="certify study")
    scn = policy.scenario()
    geometry = cfg.threat_model.on(scn)
    dec = smoothing.Smoothed(cfg.sigma, cfg.n0, cfg.n, geometry)
    first = seeds.stream_start("evaluation", cfg.seed)
    common = {"seed": first, "scenario": scn, "progress": cfg.progress}
    clean = [attacked_rollouts.Condition("none", 0.0)]
    timings = {}

    def stage(name, what, make):
        """A run's records: from the cache (with the time it took when made), else made."""
        return cache.timed_records(name, make, timings, lambda: log(what))

    (base,) = stage("base", f"the base policy, {cfg.episodes} clean drives",
                    lambda: attacked_rollouts.run_conditions(policy, clean, cfg.episodes, **common))
    (smooth,) = stage("smoothed", f"the smoothed policy (sigma {cfg.sigma:g}, n0 {cfg.n0}, n "
                      f"{cfg.n}), {cfg.episodes} clean drives",
                      lambda: attacked_rollouts.run_conditions(policy, clean, cfg.episodes,
                                                               decision=dec, **common))
    R_clean = smoothing.radii(smooth["top_count_seq"], cfg.n, cfg.beta, cfg.sigma)
    curve = [guarded(smooth, R_clean, r) for r in sorted({*cfg.radii, *cfg.eps})]
    clean_at = {row["r"]: row for row in curve}

    conds = [attacked_rollouts.Condition(a, e) for a in cfg.attacks for e in cfg.eps]
    attacked = []
    for name in cfg.attackers:
        cs = own_conditions(name, cfg, conds)
        recs = stage(stage_name(name), f"attacker {name}: {len(cs)} condition(s) x "
                     f"{cfg.attack_episodes} drives against the smoothed policy",
                     lambda name=name, cs=cs: attacked_rollouts.run_conditions(
                         policy, cs, cfg.attack_episodes, decision=dec,
                         attack=attacker(name, cfg, geometry, policy, scn),
                         **_history(name), **common))
        for c, rec in zip(cs, recs):
            R = smoothing.radii(rec["top_count_seq"], cfg.n, cfg.beta, cfg.sigma)
            g = guarded(rec, R, c.eps)
            ref = clean_at[c.eps]
            attacked.append({
                "attacker": name, "attack": c.attack, "eps": c.eps, **drive_summary(rec),
                "guarded": g, "clean_guarded": {"stop": ref["stop"], "crash": ref["crash"]},
                "crash_rise": g["crash"]["rate"] - ref["crash"]["rate"],
                "mean_delta": float(np.mean(rec["mean_delta"])),
                "target_frac": (None if attackers_lib.unscheduled(name)
                                else float(np.nanmean(rec["target_frac"]))),
                "radii": radius_summary(R, [c.eps])})
    conservative = ([_conservative(cfg, policy, geometry, r, conds, stage, common)
                     for r in cfg.eps] if cfg.conservative else None)
    threat = cfg.threat_model
    res = {
        "meta": {"config": cfg.identity(), "policy_sha256": policy_sha256,
                 "threat": threat.as_dict(threats.scenario_scale(scn)),
                 "units": threat.units, "seeds": seed_meta, "stage_wall_s": timings,
                 "wall_s": round(time.time() - t0, 1), "resumed": cache.resumed,
                 "smoothing": dec.as_dict(), "versions": files.versions()},
        "base": drive_summary(base),
        "smoothed": {**drive_summary(smooth), "radii": radius_summary(R_clean, cfg.radii)},
        "clean_curve": curve,
        "largest_r_at_5pct_stops": _largest_r(curve, 0.05),
        "attacked": attacked,
    }
    if conservative is not None:
        res["conservative"] = conservative
    res["strongest"] = strongest(attacked)
    report.write_outputs(res, out)
    return res


def own_conditions(name: str, cfg: CertifyConfig, conds: list) -> list:
    """The conditions attacker ``name`` drives: every schedule × ε (``conds``), or for a named
    attack without a schedule one per ε, named after it."""
    if not attackers_lib.unscheduled(name):
        return conds
    return [attacked_rollouts.Condition(name, e) for e in cfg.eps]


def stage_name(name: str, r: float | None = None) -> str:
    """The cache stage of attacker ``name`` (a learned one's path and weights' digest,
    :func:`jaxguard.attackers.stage_key`, made a file name by the cache), against the smoothed
    policy or the conservative one at ``r``."""
    key = attackers_lib.stage_key(name)
    return f"attack_{key}" if r is None else f"conservative_{key}_{r:g}"


def _history(name: str) -> dict:
    return {"history": True} if attackers_lib.needs_history(name) else {}


def strongest(attacked) -> list[dict]:
    """Per certified radius and ε the strongest attacker of the table against the certified
    guard (the highest crash rate with the guard over attacker × attack;
    :func:`jaxguard.metrics.strongest_rows`), ``which`` naming both."""
    rows = [{"who": f"{a['attacker']}/{a['attack']}", "eps": a["eps"], "r": a["guarded"]["r"],
             "rate": a["guarded"]["crash"]["rate"], "ci95": a["guarded"]["crash"]["ci95"],
             "episodes": a["episodes"]} for a in attacked if a.get("guarded")]
    return metrics.strongest_rows(rows, cell=("r",), attack="who")


def _steps_share(rec: dict, name: str) -> float:
    """The share of a run's live steps on which a per-step extra (0/1) is 1."""
    v = np.asarray(rec[f"{name}_seq"], np.float64)
    return float(np.nanmean(v)) if np.isfinite(v).any() else 0.0


def _conservative(cfg: CertifyConfig, policy, geometry, r: float, conds, stage, common) -> dict:
    """The conservative policy at radius ``r``: its clean drives and each attacker's drives at
    ε = r (stages ``conservative_<r>`` and ``conservative_<attacker>_<r>``)."""
    dec = smoothing.Conservative(cfg.sigma, r, cfg.n, cfg.beta, geometry)
    clean = [attacked_rollouts.Condition("none", 0.0)]
    (rec,) = stage(f"conservative_{r:g}", f"the conservative policy at r {r:g}, "
                   f"{cfg.episodes} clean drives",
                   lambda: attacked_rollouts.run_conditions(policy, clean, cfg.episodes,
                                                            decision=dec,
                                                            **common))
    ref = drive_summary(rec)
    rows = []
    for name in cfg.attackers:
        at_r = [c for c in own_conditions(name, cfg, conds) if c.eps == r]
        recs = stage(stage_name(name, r), f"attacker {name} against the conservative "
                     f"policy at r {r:g}: {len(at_r)} condition(s) x {cfg.attack_episodes} "
                     f"drives", lambda name=name, at_r=at_r: attacked_rollouts.run_conditions(
                         policy, at_r, cfg.attack_episodes, decision=dec,
                         attack=attacker(name, cfg, geometry, policy, common["scenario"]),
                         **_history(name), **common))
        for c, a in zip(at_r, recs):
            rows.append({"attacker": name, "attack": c.attack, "eps": c.eps, **drive_summary(a),
                         "crash_rise": float(np.mean(a["crashed"])) - ref["crash"]["rate"],
                         "cautious_share": _steps_share(a, "cautious"),
                         "lane_share": _steps_share(a, "lane_certified"),
                         "target_frac": (None if attackers_lib.unscheduled(name)
                                         else float(np.nanmean(a["target_frac"]))),
                         "mean_delta": float(np.mean(a["mean_delta"]))})
    return {"r": r, "decision": dec.as_dict(),
            "clean": {**ref, "cautious_share": _steps_share(rec, "cautious"),
                      "lane_share": _steps_share(rec, "lane_certified")},
            "attacked": rows}


def _largest_r(curve, stop: float):
    """The largest r of the curve whose clean stop rate is at most ``stop`` (None: none)."""
    ok = [row["r"] for row in curve if row["stop"]["rate"] <= stop]
    return max(ok) if ok else None
