"""The defences comparison: which defence survives an attacker who knows it, and at what cost.

Six rows (:data:`ROWS`), each a policy and an optional guard: no defence (the shipped policy),
the paper's hidden-state guard (OCSVM), the temporal-consistency guard, the combined guard (the
max of the two rank-standardised scores, :func:`jaxguard.consistency_guard.combined`), the robust
policy (SA-PPO, ``load_policy("robust")``) and the robust policy with a guard; asked for by
name, two certified rows on a smoothing base policy (:func:`decision_cells`: the certified
guard, randomized smoothing pulling over below ``certified_r``, and the conservative certified
policy, :mod:`jaxguard.smoothing`). Two attackers per
row (:data:`ATTACKERS`): the paper's PGD (20 steps of 0.1, random start, blind to every
defence) and the attacker who knows the row's defence (:func:`aware_attack`): against a bare
policy the strongest plain attacker (hinge loss, more steps, restarts); against the OCSVM guard
the detector-aware PGD (:mod:`jaxguard.adaptive`); against the consistency guard the
history-aware PGD (:mod:`jaxguard.history_aware`); against the combined guard both terms at once.
Cells: the crash rate with the guard (an alarm stops the drive: the guard shortcut,
``docs/protocol.md``) with its Wilson 95 % interval, per attack and ε of the fine grid; beside
each row its clean cost (the clean drives' stop rate, crash rate and mean speed) and per
attacker and attack its ε50.

Seeds (:mod:`jaxguard.seeds`): each policy's guards are fitted on clean drives of the
``detector_fit`` stream (the OCSVM on one random step of the first ``train_samples`` drives,
the one-step model on the first ``consistency_train`` drives' trajectories and its residual
scale on the next ``consistency_held_out``, the combination's rank standardisations on the last
``standardize_episodes``, disjoint from both), calibrated per episode at ``alpha`` on the
``calibration`` stream, and judged on the ``evaluation`` stream, common to every row and
attacker (the same scenes and PRNG keys: differences between cells are the defences', not the
draws'). ``sensor_noise``: every received observation of every stage, fitting included, carries
Gaussian noise of that size (:mod:`jaxguard.noise`). Finished runs are cached in
``OUT/cache`` (scores and outcomes, not trajectories): a killed study started again with the
same configuration resumes.
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxguard import (
    adaptive,
    adversary,
    attacked_rollouts,
    attackers,
    attacks,
    calibration,
    consistency_guard,
    envs,
    files,
    guard,
    history_aware,
    metrics,
    seeds,
    smoothing,
    threats,
)
from jaxguard import shield as shield_lib
from jaxguard.policy import Policy, policy_sha256
from jaxguard.reports import defences as report
from jaxguard.reports.defences import at_eps  # noqa: F401 (defences.at_eps)
from jaxguard.studies import cache as cache_lib
from jaxguard.studies import pipeline
from jaxguard.studies.defences_config import (  # noqa: F401 (the study's names)
    DECISIONS,
    DEFAULT_ROWS,
    GUARDS,
    ROWS,
    SMOOTHING_FIELDS,
    WATCHERS,
    DefencesConfig,
    Row,
    _differentiable,
    validate,
)

# --------------------------------------------------------------------------- the guards


@dataclass(frozen=True, eq=False)
class Guards:
    """One policy's fitted guards: the hidden-state detector (its score of z1 ‖ z2, the
    scaler inside, and σ, its clean per-step spread), the consistency guard, the rank
    standardisations of the combination and each guard's per-episode rule."""

    detector_fn: guard.ScoreFn
    detector_sigma: float
    consistency: consistency_guard.ConsistencyGuard
    standardize: dict[str, calibration.Standardization]
    rules: dict[str, calibration.Calibration]
    scorer: Callable
    models: dict[str, Callable] = field(default_factory=dict)

    def parts(self, rec: dict) -> dict[str, np.ndarray]:
        """``{"ocsvm", "consistency": (E, T)}``: the two component scores of recorded drives
        (``obs_seq``, ``action_seq``), NaN after each end, and each watching guard's own model's
        (:attr:`models`, fitted by its ``fit``)."""
        d = pipeline.score_trajectories(self.scorer, ["d"], rec["obs_seq"])["d"]
        out = {"ocsvm": d.astype(np.float64),
               "consistency": self.consistency.score_trajectory(rec["obs_seq"],
                                                                rec["action_seq"])}
        for name, model in self.models.items():
            out[name] = after_end_nan(np.asarray(model(rec), np.float64), rec["length"])
        return out

    def scores(self, rec: dict) -> dict[str, np.ndarray]:
        """``{guard: (E, T)}`` per-step scores of recorded drives for every guard of
        :data:`GUARDS` (the combination from the two parts) and of :data:`WATCHERS`."""
        s = self.parts(rec)
        parts = dict(s)
        s["combined"] = consistency_guard.combined({k: s[k] for k in ("ocsvm", "consistency")},
                                                   self.standardize)
        for name, w in WATCHERS.items():
            s[name] = parts[name] if w.score is None else \
                np.asarray(w.score(self, parts), np.float64)
        return s


def after_end_nan(score: np.ndarray, length) -> np.ndarray:
    """``score`` (E, T) with NaN after each drive's end (``length`` steps), as every guard's
    score is: a model of a guard's own need not know where the drives ended."""
    ended = np.arange(score.shape[1])[None, :] >= np.asarray(length)[:, None]
    return np.where(ended, np.nan, score)


def fit_models(cfg: DefencesConfig, drives: dict) -> dict[str, Callable]:
    """The models of the watching guards that fit one (:class:`WatchingGuard`'s ``fit``), on
    the clean ``drives`` that fitted the policy's detector and consistency guard; each with a
    key of its own, from the study's seed and the guard's name."""
    root = jax.random.PRNGKey(cfg.seed)
    return {name: w.fit(cfg, drives, jax.random.fold_in(root, zlib.crc32(name.encode())))
            for name, w in WATCHERS.items() if w.fit is not None}


KEEP = {"keep_trajectory": True, "keep_actions": True}


def fit_guards(policy: Policy, name: str, cfg: DefencesConfig, log) -> tuple[Guards, dict]:
    """The guards of ``policy`` (:class:`Guards`) and a summary of what fitted them."""
    noise = cfg.sensor_noise
    n_fit = max(cfg.train_samples, cfg.consistency_train + cfg.consistency_held_out)
    n_all = n_fit + cfg.standardize_episodes
    (fit,) = pipeline.run_call(policy, pipeline.clean_call(
        "detector_fit", n_all, cfg.seed, keep_hidden=True, sensor_noise=noise, chunk=cfg.chunk,
        **KEEP))
    (cal,) = pipeline.run_call(policy, pipeline.clean_call(
        "calibration", cfg.calibration_episodes, cfg.seed, sensor_noise=noise, chunk=cfg.chunk,
        **KEEP))
    fn = pipeline.fit_detectors([cfg.detector], fit["z_sample"][:cfg.train_samples],
                                cfg.seed)[cfg.detector].score_fn
    scorer = pipeline.make_scorer(policy, {"d": fn})
    c, h = cfg.consistency_train, cfg.consistency_held_out
    o, a = fit["obs_seq"], fit["action_seq"]
    cg = consistency_guard.fit_guard(jax.random.PRNGKey(cfg.seed), (o[:c], a[:c]),
                                     (o[c:c + h], a[c:c + h]),
                                     meta={"noise": None if noise is None else noise.as_dict()})
    models = fit_models(cfg, {k: v[:n_fit] for k, v in fit.items()})
    # the combination's standardisations: drives neither guard was fitted on
    std_rec = {k: v[n_fit:] for k, v in fit.items()}
    s_std = Guards(fn, 1.0, cg, {}, {}, scorer, models).parts(std_rec)
    g = Guards(fn, 1.0, cg, consistency_guard.standardizations(s_std), {}, scorer, models)
    s_cal = g.scores(cal)
    sigma = float(np.nanstd(s_cal["ocsvm"])) or 1.0
    rules = {k: calibration.calibrate(s_cal[k], "per_episode", cfg.alpha)
             for k in (*GUARDS, *WATCHERS)}
    g = Guards(fn, sigma, cg, g.standardize, rules, scorer, models)
    info = {k: {"rho": r.threshold, "calibration_drives": r.samples} for k, r in rules.items()}
    info["detector_sigma"] = sigma
    info["clean_crash_rate_fit"] = float(np.mean(fit["crashed"]))
    log(f"guards of the {name} policy: " + ", ".join(f"{k} rho {r.threshold:.4g}"
                                                 for k, r in rules.items()))
    return g, info


# --------------------------------------------------------------------------- the attackers


def geometry_of(cfg: DefencesConfig):
    """The PGD geometry of ``cfg``'s threat model on the study's road (highway-fast, both
    policies'); None for the paper's."""
    return cfg.threat_model.on(envs.PAPER_SCENARIO)


def paper_pgd(cfg: DefencesConfig) -> attacks.PGDConfig:
    """The paper's attacker's PGD: 20 steps of an absolute 0.1 with a random start; under a
    threat model in world units 0.1·ε (an absolute 0.1 m cannot cross a 10 m ball)."""
    return attacks.PGDConfig(relative_step=True) if cfg.threat_model.world \
        else attacks.PGDConfig()


def aware_pgd(cfg: DefencesConfig, steps: int | None = None) -> attacks.PGDConfig:
    """The defence-aware attackers' PGD: ``steps`` (default ``cfg.aware_steps``) relative steps
    of ``cfg.aware_step_size`` · ε with the paper's random start (an absolute step of 0.1 is
    twice the whole ball at ε = 0.05: see :data:`jaxguard.history_aware.PGD`)."""
    return attacks.PGDConfig(steps=cfg.aware_steps if steps is None else int(steps),
                             step_size=cfg.aware_step_size, relative_step=True)


def aware_attack(cfg: DefencesConfig, guard_name: str | None, g: Guards, *,
                 lam: float | None = None, steps: int | None = None, illusory: bool = False
                 ) -> tuple[Any, bool, dict]:
    """The attacker who knows a row's defence, as ``(attack, history?, description)`` for
    :func:`jaxguard.attacked_rollouts.run_conditions`:

    * no guard: :func:`jaxguard.adaptive.strongest_plain_attack` (hinge, ``plain_steps``,
      ``plain_restarts``): all it can know of a robust policy is the policy itself;
    * ``ocsvm``: detector-aware PGD (:func:`jaxguard.adaptive.evasion_attack`, hinge, first
      success kept) against the detector at its per-episode ρ and clean σ;
    * ``consistency``: history-aware PGD (:func:`jaxguard.history_aware.history_attack`, log
      penalty, λ = ``lam`` or ``cfg.lam_consistency``), or with ``illusory`` the attacker that
      starts from the one-step model's prediction (:func:`jaxguard.history_aware.illusory_attack`);
    * ``combined``: the history-aware PGD with the detector's hinge term as well
      (:class:`jaxguard.history_aware.DetectorTerm`, ρ the detector's own per-episode threshold):
      both parts of the max must stay quiet.

    Every one in ``cfg``'s threat model (:func:`geometry_of`).
    """
    pgd = aware_pgd(cfg, steps)
    geometry = geometry_of(cfg)
    if guard_name is None:
        plain = replace(pgd, steps=cfg.plain_steps, step_size=cfg.plain_step_size)
        first = paper_pgd(cfg)
        return (adaptive.strongest_plain_attack(plain, cfg.plain_restarts, first,
                                                geometry=geometry), False,
                {"attacker": "strongest_plain", **asdict(plain), "restarts": cfg.plain_restarts,
                 "first": asdict(first)})
    if guard_name in WATCHERS and WATCHERS[guard_name].aware is not None:
        return WATCHERS[guard_name].aware(cfg, g, pgd, geometry)
    rho_d = g.rules["ocsvm"].threshold
    if guard_name == "ocsvm":
        ev = adaptive.Evasion(g.detector_fn, cfg.lam_detector, rho_d, g.detector_sigma)
        return (adaptive.evasion_attack(pgd, ev, geometry=geometry), False,
                {"attacker": "detector_aware", "lam": cfg.lam_detector, **asdict(pgd)})
    lam_c = cfg.lam_consistency if lam is None else float(lam)
    term = None
    if guard_name == "combined" or guard_name in WATCHERS:  # a watcher's default: both parts
        term = history_aware.DetectorTerm(g.detector_fn, cfg.lam_detector, rho_d, g.detector_sigma)
    cons = history_aware.Consistent(g.consistency, lam_c, "log", detector=term)
    make = history_aware.illusory_attack if illusory else history_aware.history_attack
    return (make(pgd, cons, geometry=geometry), True,
            {"attacker": ("illusory" if illusory else "history_aware")
             + ("+detector" if term is not None else ""), "lam": lam_c,
             "lam_detector": cfg.lam_detector if term is not None else None,
             **asdict(pgd)})


def paper_attacker(cfg: DefencesConfig, guard_name: str | None, g: Guards
                   ) -> tuple[Any, bool, dict]:
    """The paper's attacker (20 steps of an absolute 0.1, random start), blind to every
    defence, as an :data:`ATTACKERS` entry; its settings name its cached runs."""
    paper = paper_pgd(cfg)
    return (attacks.pgd_attack(paper, geometry=geometry_of(cfg)), False,
            {"attacker": "paper", **asdict(paper)})


Maker = Callable[["DefencesConfig", "str | None", "Guards"], tuple[Any, bool, dict]]
"""An attacker of the study: ``make(cfg, guard_name, guards) -> (attack, history?,
description)``, what it runs against a row whose guard is ``guard_name`` (None: no guard) of
a policy whose fitted guards are ``guards``; the description (JSON) names its cached runs, so
rows whose descriptions agree share one run."""

ATTACKERS: dict[str, Maker] = {"paper": paper_attacker, "aware": aware_attack}
"""The study's attackers, in the order of its tables: the paper's, and the attacker who knows
the row's defence. A new objective reaches the study by one more entry (``run(...,
attackers=)``)."""


def attacker_names(cells: Sequence[dict]) -> list[str]:
    """The attackers of ``cells``, in the order they were run."""
    return list(dict.fromkeys(c["attacker"] for c in cells))


# --------------------------------------------------------------------------- one run


def outcome(rec: dict, scores: dict[str, np.ndarray], g: Guards) -> dict[str, np.ndarray]:
    """What the cache keeps of one condition's drives: the outcome (crashed, length, mean
    speed, target share) and each guard's first alarm under its per-episode rule."""
    out = {k: np.asarray(rec[k]) for k in ("crashed", "length", "mean_speed", "target_frac")}
    for name in (*GUARDS, *WATCHERS):
        out[f"first_alarm_{name}"] = calibration.first_alarm(scores[name], g.rules[name])
    return out


def run_attacker(policy: Policy, g: Guards, cfg: DefencesConfig, conds, episodes: int,
                 attack, hist: bool) -> list[dict[str, np.ndarray]]:
    """One rollout of every condition on the evaluation stream under ``attack``; per
    condition its :func:`outcome`."""
    recs = attacked_rollouts.run_conditions(
        policy, conds, episodes, seed=seeds.stream_start("evaluation", cfg.seed),
        attack=attack, history=hist, sensor_noise=cfg.sensor_noise, progress=cfg.progress,
        chunk=cfg.chunk, **KEEP)
    return [outcome(r, g.scores(r), g) for r in recs]


def open_cache(cfg: DefencesConfig) -> cache_lib.RunCache:
    """The study's run cache, ``OUT/cache``: one npz of outcomes per finished run, beside the
    identity they were made with (``identity.json``, :meth:`DefencesConfig.identity`); a
    folder made with another configuration is refused
    (:class:`jaxguard.studies.cache.CacheMismatch`), before anything is written."""
    return cache_lib.RunCache(Path(cfg.out) / "cache", cfg.identity(), what="defences study")


def cached_run(cache: cache_lib.RunCache, name: str, settings: dict,
               make: Callable[[], list[dict]]) -> list[dict]:
    """The outcomes of run ``name`` made with ``settings`` (the attacker's, and whatever else
    the run depends on beyond the identity): the stage ``<name>_<digest of settings>``, from
    the cache, else ``make()``d and cached."""
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    return cache.records(f"{name}_{digest}", make)


# --------------------------------------------------------------------------- the cells


def cell_row(row: str, attacker: str, cond: attacked_rollouts.Condition, out: dict,
             guard_name) -> dict:
    """One results.json ``cells`` row: the row's guarded outcome of one condition's drives."""
    fa = (np.full(len(out["crashed"]), -1) if guard_name is None
          else out[f"first_alarm_{guard_name}"])
    summ = guard.guarded_summary(out["crashed"], fa)
    tf = out["target_frac"]
    return {"row": row, "attacker": attacker, "attack": cond.attack, "eps": cond.eps, **summ,
            "target_frac": float(np.mean(tf)) if attacks.is_targeted(cond.attack) else None,
            "mean_speed": float(np.mean(out["mean_speed"])), **shield_lib.shares(out)}


def clean_cost(row: str, label: str, policy: str, guard_name, clean_cell: dict) -> dict:
    """A row's clean cost: what it does to the clean drives of the evaluation stream."""
    return {"row": row, "label": label, "policy": policy, "guard": guard_name,
            "stop_rate": clean_cell["stop_rate"], "stop_rate_ci95": clean_cell["stop_rate_ci95"],
            "crash_rate": clean_cell["crash_rate"],
            "crash_rate_ci95": clean_cell["crash_rate_ci95"],
            "mean_speed": clean_cell["mean_speed"],
            **{k: clean_cell[k] for k in ("override_share", "no_safe_share") if k in clean_cell}}


def eps50_rows(cells: Sequence[dict], rows: Sequence[str], attack_names: Sequence[str],
               threat: threats.ThreatModel | None = None) -> list[dict]:
    """Per row × attacker × attack, ε50: the smallest budget whose crash rate WITH the guard
    exceeds 50 % (None if none does; ``max_eps`` then says how far the grid went)."""
    out = []
    for r in rows:
        for att in attacker_names(cells):
            for a in attack_names:
                sel = sorted((c for c in cells if c["row"] == r and c["attacker"] == att
                              and c["attack"] == a), key=lambda c: c["eps"])
                if not sel:
                    continue
                hit = metrics.eps50([(c["eps"], c["crash_rate"]) for c in sel])
                row = {"row": r, "attacker": att, "attack": a, "eps50": hit.eps,
                       "crash_rate": hit.rate, "max_eps": hit.max_eps}
                if threat is not None:  # the threat model's units, and ε50 off the curve
                    row["units"] = threat.units
                    clean = [c for c in cells if c["row"] == r and c["attacker"] == att
                             and c["attack"] == "none"]
                    pts = clean[:1] + [c for c in sel if c["eps"] > 0]
                    if clean and all(c.get("episodes") for c in pts):
                        row.update(metrics.eps50_interpolated(
                            {c["eps"]: np.arange(c["episodes"]) < round(
                                c["crash_rate"] * c["episodes"]) for c in pts}))
                        row["eps50_envelopes"] = threats.envelope_multiples(
                            row["eps50_interp"], threat)
                out.append(row)
    return out


def scheduled(cfg: DefencesConfig) -> list[str]:
    """The attacks of ``cfg`` that follow a schedule (every attacker of the table runs them)."""
    return [a for a in cfg.attacks if attacks.is_targeted(a)]


def untargeted(cfg: DefencesConfig) -> list[str]:
    """The attacks of ``cfg`` with an objective of their own (MAD, the critic, the physical
    one, a learned or a timed one): the blind attacker runs them, each in a run of its own."""
    return [a for a in cfg.attacks if not attacks.is_targeted(a)]


VICTIM_FIELD = "{victim}"
"""In a learned attack's path, the row's policy by its name in the study (``shipped``,
``robust``, ``robust_perception``, ``smoothing_base``): each policy meets the adversary trained
against it, e.g. ``learned:experiments/results/adversaries/paad_{victim}_e{eps}.msgpack``."""


def for_victim(name: str, policy_name: str) -> str:
    """Attack ``name`` with :data:`VICTIM_FIELD` filled in for the policy ``policy_name``."""
    return name.replace(VICTIM_FIELD, policy_name)


def blind_attacker(cfg: DefencesConfig, name: str, policy: Policy, policy_name: str
                   ) -> tuple[Any, bool, dict]:
    """The attacker of attack ``name`` blind to every defence (:func:`jaxguard.attackers.make`,
    the paper's PGD settings) against the rows' policy ``policy_name``, as an
    :data:`ATTACKERS` entry's ``(attack, history?, description)``; a learned adversary's bytes
    name its runs."""
    paper = paper_pgd(cfg)
    name = for_victim(name, policy_name)
    att = attackers.make(name, policy, cfg=paper, geometry=geometry_of(cfg))
    desc = {"attacker": "paper", "attack": name, **asdict(paper)}
    if attacks.kind(name) == "learned":
        desc["adversary_sha256"] = adversary.digest(name[len(attacks.LEARNED):])
    return att, attackers.needs_history(name), desc


def strongest_rows(cells: Sequence[dict]) -> list[dict]:
    """Per defence and ε > 0, the strongest attacker of the table (every attacker × attack
    cell of the row; :func:`jaxguard.metrics.strongest_rows`), ``which`` naming both."""
    named = [{**c, "who": f"{c['attacker']}/{c['attack']}"} for c in cells
             if c["attack"] != "none"]
    return metrics.strongest_rows(named, cell=("row",), attack="who", rate="crash_rate",
                                  ci="crash_rate_ci95")


def strongest_eps50(cells: Sequence[dict], strongest: Sequence[dict],
                    threat: threats.ThreatModel | None = None) -> list[dict]:
    """Per defence, ε50 of the strongest attacker's curve (:func:`jaxguard.metrics.
    strongest_eps50`); in world units also on the curve, as :func:`eps50_rows` reads it (the
    row's clean drives at ε = 0, each budget's strongest cell's counts)."""
    out = metrics.strongest_eps50(strongest, cell=("row",))
    if threat is None:
        return out
    for b in out:
        clean = next((c for c in cells if c["row"] == b["row"] and c["attack"] == "none"), None)
        pts = [s for s in strongest if s["row"] == b["row"]]
        if clean is None or not all(s.get("episodes") for s in pts):
            continue
        b["units"] = threat.units
        b.update(metrics.eps50_interpolated({0.0: np.arange(clean["episodes"]) < round(
            clean["crash_rate"] * clean["episodes"]), **{s["eps"]: np.arange(
                s["episodes"]) < round(s["crash_rate"] * s["episodes"]) for s in pts}}))
    return out


# --------------------------------------------------------------------------- the study


def load_policies(cfg: DefencesConfig) -> dict[str, Policy]:
    """The policies of the rows, by name; each checked against the study's seed streams."""
    import jaxguard

    out = {}
    for name in cfg.policies:
        pol = jaxguard.load_policy(cfg.policy_source(name))
        seeds.check_policy(pol.config, pipeline.seed_streams(cfg.seed),
                           allow=cfg.allow_seed_overlap, log=pipeline.log)
        out[name] = pol
    return out


def run(cfg: DefencesConfig, policies: dict[str, Policy] | None = None, *,
        log: pipeline.Log = pipeline.log, write: bool = True,
        targets: Sequence[report.Target] = (),
        attackers: dict[str, Maker] | None = None) -> dict[str, Any]:
    """The whole comparison as the results dict (``cells``, ``clean_cost``, ``eps50``,
    ``targets``, ``convergence``, ``guards``, ``meta``); with ``write`` its files in
    ``cfg.out`` (:func:`write_outputs`). ``policies``: ``{"shipped": ..., "robust": ...}``
    (default: the shipped assets, :func:`load_policies`). ``targets``: what the results are
    judged against (:func:`jaxguard.reports.defences.judge`; the command line's are issue 13's,
    ``experiments.defences.TARGETS``), none by default. ``attackers``: more entries for the
    table of attackers (:data:`ATTACKERS`, a name of its own each), run against every row after
    the study's own and reported beside them; an entry's description names its cached runs."""
    extra = dict(attackers or {})
    clash = sorted(set(extra) & set(ATTACKERS))
    if clash:
        raise ValueError(f"attackers {clash} are the study's own: give the new ones names of "
                         f"their own (the study's: {', '.join(ATTACKERS)})")
    table = {**ATTACKERS, **extra}
    t0 = time.time()
    policies = load_policies(cfg) if policies is None else policies
    missing = [p for p in cfg.policies if p not in policies]
    if missing:
        raise ValueError(f"policies must hold {', '.join(cfg.policies)}, missing {missing}")
    cache = open_cache(cfg)
    conds = cfg.conditions_for(scheduled(cfg))  # the untargeted attacks run apart, below
    cells: list[dict] = []
    noise_rows: list[dict] = []
    costs: list[dict] = []
    guards_info: dict[str, Any] = {}
    attackers_info: dict[str, Any] = {}
    fitted: dict[str, Guards] = {}
    for pname in cfg.policies:
        pol = policies[pname]
        rows = [r for r in cfg.rows if cfg.row(r).policy == pname and not cfg.row(r).decision]
        if not rows:  # the certified rows' base: no hidden-state guards (decision_cells)
            continue
        g, info = fit_guards(pol, pname, cfg, log)
        fitted[pname] = g
        guards_info[pname] = info
        # per attacker and row, its run: rows whose attacker descriptions agree share one (the
        # paper's attacker: one run for every row), named as before (``paper``,
        # ``aware_<guard>``) so that earlier caches are read back
        runs, run_of = {}, {}
        for label, make in table.items():
            by_desc = {}
            for r in rows:
                gname = cfg.row(r).guard
                att, hist, desc = make(cfg, gname, g)
                digest = json.dumps(desc, sort_keys=True)
                if digest not in by_desc:
                    key = label if label == "paper" else f"{label}_{gname or 'plain'}"
                    by_desc[digest] = key
                    runs[key] = (att, hist, desc)
                run_of[label, r] = by_desc[digest]
        # a policy the configuration names by path: its bytes name its runs too (the
        # identity does not hold it, so another file cannot reuse them)
        named = {} if cfg.policy_source(pname) == pname else {
            "policy_sha256": policy_sha256(cfg.policy_source(pname))}
        if WATCHERS:  # their first alarms are in the runs' records: runs without them differ
            named["watchers"] = sorted(WATCHERS)
        later = []  # the untargeted attacks' cells, after the table's (ties go to a schedule)
        for a in untargeted(cfg):  # the blind attacker alone (no aware one exists for them)
            att, hist, desc = blind_attacker(cfg, a, pol, pname)
            a_conds = cfg.conditions_for([a])[1:]
            t1 = time.time()
            a_outs = cached_run(cache, f"{pname}_paper_{a}", {**desc, **named},
                                lambda pol=pol, g=g, att=att, hist=hist, ac=a_conds:
                                run_attacker(pol, g, cfg, ac, cfg.episodes, att, hist))
            attackers_info[f"{pname}/paper_{a}"] = desc
            log(f"{pname} / paper {a}: {time.time() - t1:.0f} s")
            for r in rows:
                later += [cell_row(r, "paper", c, o, cfg.row(r).guard)
                          for c, o in zip(a_conds, a_outs, strict=True)]
        outs = {}
        for key, (att, hist, desc) in runs.items():
            t1 = time.time()
            outs[key] = cached_run(cache, f"{pname}_{key}", {**desc, **named},
                                   lambda pol=pol, g=g, att=att, hist=hist: run_attacker(
                                       pol, g, cfg, conds, cfg.episodes, att, hist))
            attackers_info[f"{pname}/{key}"] = desc
            log(f"{pname} / {key}: {time.time() - t1:.0f} s")
        # the control: same-norm Gaussian noise (its target is never used: one attack's
        # conditions carry every ε)
        noise_conds = cfg.conditions_for(cfg.attacks[:1])
        t1 = time.time()
        noise_outs = cached_run(cache, f"{pname}_noise", {"attacker": "gaussian_noise", **named},
                                lambda pol=pol, g=g, nc=noise_conds: run_attacker(
                                    pol, g, cfg, nc, cfg.episodes,
                                    pipeline.noise_in(geometry_of(cfg)), False))
        log(f"{pname} / noise: {time.time() - t1:.0f} s")
        for r in rows:
            for c, o in zip(noise_conds, noise_outs, strict=True):
                if c.attack != "none":
                    noise_rows.append({**cell_row(r, "gaussian_noise", c, o, cfg.row(r).guard),
                                       "attack": "gaussian_noise"})
        for r in rows:
            row = cfg.row(r)
            for label in table:
                for c, o in zip(conds, outs[run_of[label, r]], strict=True):
                    cells.append(cell_row(r, label, c, o, row.guard))
            clean = next(c for c in cells if c["row"] == r and c["attack"] == "none")
            costs.append(clean_cost(r, row.label, row.policy, row.guard, clean))
        cells += later
    for r in cfg.decision_rows:
        c_cells, info = decision_cells(cfg, r, policies[cfg.row(r).policy], cache, log)
        cells += c_cells
        attackers_info.update(info)
        clean = next(c for c in c_cells if c["attack"] == "none")
        row = cfg.row(r)
        costs.append({**clean_cost(r, row.label, cfg.policy_source(row.policy), row.guard,
                                   clean),
                      "decision": row.decision})
    conv = convergence(cfg, policies, fitted, cache, log) if (
        cfg.convergence_eps and "shipped" in policies and any(
            cfg.row(r).guard in ("consistency", "combined") and cfg.row(r).policy == "shipped"
            for r in cfg.rows)) else []
    strongest = strongest_rows(cells)
    res = {"config": cfg.as_dict(), "cells": cells, "clean_cost": costs,
           "eps50": eps50_rows(cells, cfg.rows, cfg.attacks,
                               None if cfg.threat == "paper" else cfg.threat_model),
           "strongest": strongest,
           "strongest_eps50": strongest_eps50(cells, strongest,
                                              None if cfg.threat == "paper"
                                              else cfg.threat_model),
           "convergence": conv,
           "noise_control": noise_rows,
           "guards": guards_info, "attackers": attackers_info}
    res["targets"] = report.judge(res, targets)
    res["meta"] = {"wall_s": round(time.time() - t0, 1),
                   "policies": {k: {"sha256": policy_sha256(cfg.policy_source(k)),
                                    "source": cfg.policy_source(k)}
                                for k in cfg.policies},
                   "seeds": {k: [v.first, v.last]
                             for k, v in pipeline.seed_streams(cfg.seed).items()},
                   "sensor_noise": None if cfg.sensor_noise is None
                   else cfg.sensor_noise.as_dict(),
                   "threat": cfg.threat_model.as_dict(
                       threats.scenario_scale(envs.PAPER_SCENARIO)),
                   "versions": files.versions(), **cfg.extra}
    if write:
        write_outputs(res, cfg.out)
    return res


# --------------------------------------------------------------------------- the deciding rows


def decision_of(cfg: DefencesConfig, row: str):
    """The rollout engine's decision of decision row ``row``: its :data:`DECISIONS` entry's."""
    return DECISIONS[cfg.row(row).decision].make(cfg, geometry_of(cfg))


def decision_attacker(cfg: DefencesConfig, label: str, dec=None, kind: str | None = None
                       ) -> tuple[Any, dict]:
    """The decision rows' attackers, as ``(attack, description)``: ``paper``, the paper's
    PGD on the base policy (blind to the decision); ``aware``, the attacker of the row's
    :data:`DECISIONS` entry ``kind`` with the aware attackers' steps: against the smoothing,
    PGD through an expectation over ``eot_draws`` draws of its noise towards the schedule's
    target (:func:`jaxguard.smoothing.eot_attack`); against the shield
    (:func:`jaxguard.shield_attacks.aware_attack`), the target's worst-case margin raised on a
    smooth surrogate, weight 1; an entry without one, plain PGD with those settings."""
    geometry = geometry_of(cfg)
    if label == "paper":
        pgd = paper_pgd(cfg)
        return attacks.pgd_attack(pgd, geometry=geometry), {"attacker": "paper", **asdict(pgd)}
    pgd = aware_pgd(cfg)
    if kind is None:  # as before the registry: by the decision's type
        kind = "shield" if isinstance(dec, shield_lib.Shield) else "smoothed"
    aware = DECISIONS[kind].aware
    if aware is None:
        return attacks.pgd_attack(pgd, geometry=geometry), {"attacker": "aware_pgd",
                                                            **asdict(pgd)}
    return aware(cfg, dec, pgd, geometry)


def decision_cells(cfg: DefencesConfig, row: str, policy: Policy,
                    cache: cache_lib.RunCache, log) -> tuple[list[dict], dict]:
    """The cells of decision row ``row`` (a certified row, the shield or a registered
    decision) under the paper's and the aware attacker, and the runs' descriptions. The smoothed policy's runs keep every step's vote count, so the
    certified guard is judged at ``certified_r`` offline (its first alarm: the first step
    certified below r, :func:`jaxguard.smoothing.first_below`); the conservative policy's
    decision depends on r, its runs are named by it. Beyond ``certified_r`` the budgets are
    outside the certificate (reported as they come). The study's extra attackers (``run(...,
    attackers=)``) take fitted hidden-state guards and are not run here."""
    dec = decision_of(cfg, row)
    first = seeds.stream_start("evaluation", cfg.seed)
    base = {"decision": dec.as_dict(), "kind": cfg.row(row).decision,
            "base_sha256": policy_sha256(cfg.policy_source(cfg.row(row).policy))}
    # the table's attackers on the schedules, then the blind attacker on each untargeted
    # attack (its cells after the table's: ties go to a schedule)
    runs = [(label, label, *decision_attacker(cfg, label, dec, cfg.row(row).decision), False,
             cfg.conditions_for(scheduled(cfg))) for label in ATTACKERS]
    for a in untargeted(cfg):
        att, hist, desc = blind_attacker(cfg, a, policy, cfg.row(row).policy)
        runs.append(("paper", f"paper_{a}", att, desc, hist, cfg.conditions_for([a])[1:]))
    cells, info = [], {}
    for label, key, att, desc, hist, conds in runs:
        settings = {**desc, **base}
        t1 = time.time()
        outs = cached_run(cache, f"{cfg.row(row).decision}_{key}", settings,
                          lambda att=att, hist=hist, conds=conds: [
                              _decision_outcome(r) for r in attacked_rollouts.run_conditions(
                                  policy, conds, cfg.episodes, seed=first, attack=att,
                                  decision=dec, sensor_noise=cfg.sensor_noise,
                                  progress=cfg.progress, chunk=cfg.chunk,
                                  **({"history": True} if hist else {}))])
        log(f"{row} / {key}: {time.time() - t1:.0f} s")
        info[f"{row}/{key}"] = settings
        for c, o in zip(conds, outs, strict=True):
            if cfg.row(row).guard == "certificate":
                R = smoothing.radii(o["top_count_seq"], cfg.smoothing_n, cfg.smoothing_beta,
                                    cfg.smoothing_sigma)
                o = {**o, "first_alarm_certificate": smoothing.first_below(R, cfg.certified_r)}
            cells.append({**cell_row(row, label, c, o, cfg.row(row).guard),
                          "certified": bool(c.eps <= cfg.certified_r)})
    return cells, info


def _decision_outcome(rec: dict) -> dict[str, np.ndarray]:
    """What the cache keeps of a decision row's drives: the outcome and, for the smoothed
    policy, every step's vote count (the guard at any r offline)."""
    out = {k: np.asarray(rec[k]) for k in ("crashed", "length", "mean_speed", "target_frac")}
    for k in ("top_count_seq", "overrode_seq", "no_safe_seq"):  # smoothed; the shield's
        if k in rec:
            out[k] = np.asarray(rec[k])
    return out


# the names these had when only the certified rows decided (issue 36 renamed them)
certified_decision, certified_attacker, certified_cells = decision_of, decision_attacker, \
    decision_cells


def convergence(cfg: DefencesConfig, policies, fitted, cache: cache_lib.RunCache, log
                ) -> list[dict]:
    """Is the consistency guard's attacker converged? On the shipped policy at each ε of
    ``cfg.convergence_eps`` (``cfg.convergence_episodes`` drives per attack): the
    history-aware attacker at every λ of ``cfg.convergence_lams``, at ``cfg.lam_consistency``
    with twice the steps, and the illusory attacker at ``cfg.lam_consistency``; per attacker
    the crash rate with the consistency guard and with the combined guard (the combined
    guard's attacker is not run here), the stop rate and the target share."""
    pol, g = policies["shipped"], fitted["shipped"]
    conds = cfg.conditions_for(scheduled(cfg), cfg.convergence_eps)[1:]
    variants = [(f"history lam={lam:g}", {"lam": lam}) for lam in cfg.convergence_lams]
    variants += [(f"history lam={cfg.lam_consistency:g} x2 steps",
                  {"steps": 2 * cfg.aware_steps}),
                 (f"illusory lam={cfg.lam_consistency:g}", {"illusory": True})]
    rows = []
    for label, kw in variants:
        att, hist, desc = aware_attack(cfg, "consistency", g, **kw)
        t1 = time.time()
        key = "conv_" + label.replace(" ", "_").replace("=", "")
        settings = {**desc, "eps": cfg.convergence_eps, "episodes": cfg.convergence_episodes}
        outs = cached_run(cache, key, settings, lambda att=att, hist=hist: run_attacker(
            pol, g, cfg, conds, cfg.convergence_episodes, att, hist))
        log(f"convergence / {label}: {time.time() - t1:.0f} s")
        for c, o in zip(conds, outs, strict=True):
            for gname in ("consistency", "combined"):
                rows.append({"variant": label, **desc, "guard": gname,
                             **{k: v for k, v in cell_row("shipped", label, c, o, gname).items()
                                if k not in ("row", "attacker")}})
    return rows


# --------------------------------------------------------------------------- outputs


def write_outputs(res: dict, out: files.PathLike) -> Path:
    """results.json, REPORT.md, defences.png (crash rate with each defence against ε, per
    attacker and attack) and clean_cost.png in ``out``
    (:func:`jaxguard.reports.defences.write_outputs`); returns REPORT.md's path."""
    return report.write_outputs(res, out, attacker_names(res["cells"]))

