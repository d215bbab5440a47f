"""The security study: does a detector survive an attacker who knows it?

Clean driving states (one random step of each clean episode) are attacked towards each
attack's target action; success = the agent takes the target AND the guard (score > ρ, ρ set at
a per-step FPR on clean data) stays silent. Per detector, success against ε of six attackers
(:data:`ATTACKERS`, a table a new objective joins by one entry): the paper's detector-blind
PGD with 20 and with 100 steps, the direct detector-aware loss and the strongest attacker (its
hinge form, each row stops at its first success: the one to quote), both with every λ and
restart tried per row (:class:`jaxguard.attacks.BestOf`), feature matching, and, as a control,
the alarm rate of Gaussian sensor noise of the same norm. Every attacker is an
:data:`jaxguard.attacks.AttackFn` on the rows' own keys, and the closed loop runs the same ones.
Then a convergence check (the strongest attacker with 2× and 4× the budget), a sanity check on
the bare policy (no detector), and the closed loop: the guarded agent driving under the plain
and the strongest attacker. Per detector and attacker, the breaking point ε50 (the smallest
budget of the grid where the success exceeds 50 %, :func:`breaking_points`) beside the bare
policy's; the default grid is the operating points' fine one
(:data:`jaxguard.studies.pipeline.FINE_EPS`), and the
adaptive attackers' step is scaled to the budget. ``python -m experiments.adaptive`` is the
command line;
:func:`run` the whole study, :func:`write_report` its files (results.json, curves.csv,
security_curves.png, REPORT.md).

Seeds (:mod:`jaxguard.seeds`): the detectors' training states come from the ``detector_fit``
stream; ρ and σ from every step of the clean drives of the ``calibration`` stream (the per-step ρ
of the open-loop curves at ``fpr``, and the closed-loop guard's per-episode ρ at
``closed_loop_alpha``, split-conformal on the drives' maximum scores, as the sweep's per_episode
guard); the attacked states and the closed loop from the ``evaluation`` stream. A policy whose
checkpoint records training or selection seeds there is refused unless ``allow_seed_overlap``.
results.json's ``meta.seeds`` gives every range.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxguard import (
    adaptive,
    attacked_rollouts,
    attackers,
    attacks,
    calibration,
    executors,
    files,
    guard,
    metrics,
    seeds,
    threats,
)
from jaxguard.policy import Policy, policy_sha256
from jaxguard.reports import security as report
from jaxguard.studies import cache as cache_lib
from jaxguard.studies import pipeline
from jaxguard.studies.security_attacks import (  # noqa: F401 (the study's names)
    ATTACKERS,
    BUDGETS,
    Attacker,
    AttackRows,
    Guard,
    Knowledge,
    attack_keys,
    attacked,
    bare_policy_check,
    closed_loop_attacker,
    closed_loop_plain,
    convergence,
    curve_rows,
    detector_curves,
    fold,
    geometry_of,
    knowledge,
)
from jaxguard.studies.security_config import (  # noqa: F401 (the study's names)
    OLD_GRID_FLAGS,
    SecurityConfig,
    _attackable,
    _surrogate,
    validate,
)


def check_seeds(cfg: SecurityConfig, policy: Policy) -> dict:
    """``meta.seeds`` of the study, after checking its streams against the policy's training
    and selection seeds (:func:`jaxguard.seeds.check_policy`: a :class:`jaxguard.seeds.
    SeedOverlap` unless ``cfg.allow_seed_overlap``; warnings on stderr)."""
    return seeds.check_policy(policy.config, pipeline.seed_streams(cfg.seed),
                              allow=cfg.allow_seed_overlap, log=pipeline.log)


# --------------------------------------------------------------------------- the states


class CleanStates(NamedTuple):
    """One state per clean episode, split by episode: detector training and held-out states."""

    z_train: np.ndarray  # (T, 2H) hidden states the detectors are fitted on
    obs_train: np.ndarray  # (T, 5, 4) their observations
    z_test: np.ndarray  # (E - T, 2H) held-out clean states
    obs_test: np.ndarray  # (E - T, 5, 4) their observations (the candidate attack states)
    t_test: np.ndarray  # (E - T,) the episode step of each held-out state


def clean_states(clean: dict, train_samples: int, seed: int) -> CleanStates:
    """One uniformly random step of each clean episode of the records ``clean`` (a
    :func:`jaxguard.studies.pipeline.clean_call` with ``keep_hidden``), split by a permutation
    of the episodes seeded ``seed`` into the first ``train_samples`` and the rest, as the sweep
    does (``train_samples = 0``: every state is held out)."""
    episodes = len(clean["length"])
    order = np.random.default_rng(seed).permutation(episodes)
    tr, te = order[:train_samples], order[train_samples:]
    return CleanStates(clean["z_sample"][tr], clean["obs_sample"][tr], clean["z_sample"][te],
                       clean["obs_sample"][te], clean["sample_t"][te])


def attack_states(policy: Policy, obs: np.ndarray, t: np.ndarray, attack_names: Sequence[str],
                  rows: int, seed: int) -> AttackRows:
    """Per attack, up to ``rows`` of the clean states ``obs (M, 5, 4)`` (at episode steps
    ``t (M,)``) drawn without replacement among those whose clean action is not already the
    attack's target at that step (else the attack would succeed with ε = 0). One generator
    seeded ``seed + 1`` draws for every attack in turn."""
    rng = np.random.default_rng(seed + 1)
    clean_act = np.asarray(policy.act(jnp.asarray(obs)))
    rows_obs, rows_tgt, rows_att = [], [], []
    for a in attack_names:
        aid = attacks.ATTACK_IDS[a]
        tgt = np.asarray(attacks.target_action(jnp.full(len(obs), aid), jnp.asarray(t)))
        cand = np.flatnonzero(clean_act != tgt)
        pick = rng.choice(cand, size=min(rows, len(cand)), replace=False)
        rows_obs.append(obs[pick])
        rows_tgt.append(tgt[pick])
        rows_att += [a] * len(pick)
    return AttackRows(jnp.asarray(np.concatenate(rows_obs)),
                      jnp.asarray(np.concatenate(rows_tgt), jnp.int32), np.array(rows_att))


def make_guard(scaler, detector, calib_scores: np.ndarray, fpr: float, surrogate: bool,
               temperature: float) -> Guard:
    """The open-loop guard of a fitted detector: ρ at per-step ``fpr``
    (:func:`jaxguard.calibration.per_step`) and σ from every step of the clean calibration
    drives ``calib_scores (E, T)``; with ``surrogate``, the smooth stand-in of the score at
    ``temperature``."""
    sfn = guard.make_score_fn(scaler, detector)
    afn = guard.make_surrogate_fn(scaler, detector, temperature) if surrogate else None
    rule = calibration.calibrate(calib_scores, "per_step", fpr)
    sigma = float(np.nanstd(calib_scores)) or 1.0
    return Guard(sfn, rule.threshold, sigma, afn, rule)


def episode_guard(g: Guard, calib_scores: np.ndarray, alpha: float) -> Guard:
    """``g`` with ρ calibrated per episode (:func:`jaxguard.calibration.per_episode` on the
    maximum score of each clean calibration drive of ``calib_scores (E, T)``): the closed-loop
    guard, which stops a clean drive with probability ≤ ``alpha``. σ stays the per-step one."""
    rule = calibration.calibrate(calib_scores, "per_episode", alpha)
    return g._replace(rho=rule.threshold, rule=rule)


# --------------------------------------------------------------------------- the closed loop


def closed_loop_conditions(cfg: SecurityConfig) -> list[attacked_rollouts.Condition]:
    """The clean run, then every schedule × ε of ``cfg.closed_loop_eps`` (the untargeted
    attacks run apart, :func:`untargeted_calls`)."""
    return pipeline.CLEAN + [attacked_rollouts.Condition(a, float(e)) for a in cfg.scheduled
                             for e in cfg.closed_loop_eps]


def closed_loop_calls(name: str, g: Guard, lam: float, cfg: SecurityConfig,
                      geometry: threats.Geometry | None = None
                      ) -> list[tuple[str, float | None, executors.Call]]:
    """The guarded agent's runs, ``[(attacker, λ recorded, call)]``: under the paper's attacker
    and under the detector-aware one (hinge loss, first success kept, ``lam``, ``cfg.steps``
    steps from the clean observation), over the first ``cfg.closed_loop_episodes`` episodes
    of the evaluation stream of ``cfg.seed``, every step scored by the guard ``g`` (the
    per-episode one, :func:`episode_guard`)."""
    attackers = {  # label: (attack, λ recorded)
        "plain": (closed_loop_plain(g, cfg, geometry), None),
        "adaptive": (closed_loop_attacker(g, lam, cfg, geometry), lam),
    }
    monitors = {"guard": (g.score_fn, np.array([g.rho], np.float32))}
    first = pipeline.seed_streams(cfg.seed)["evaluation"].first
    return [(label, lam_used, executors.Call(
        closed_loop_conditions(cfg), cfg.closed_loop_episodes,
        {"seed": first, "attack": attack, "monitors": monitors, **cfg.engine}))
        for label, (attack, lam_used) in attackers.items()]


def untargeted_calls(g: Guard, cfg: SecurityConfig, policy: Policy
                     ) -> list[tuple[str, executors.Call]]:
    """The guarded agent's runs under each untargeted attack of ``cfg`` (MAD, the critic, the
    physical one, a learned or a timed one; :func:`jaxguard.attackers.make` with the paper's
    PGD settings), blind to the guard, over the closed loop's episodes and budgets: ``[(attack,
    call)]``."""
    first = pipeline.seed_streams(cfg.seed)["evaluation"].first
    threat = threats.get(cfg.threat)
    monitors = {"guard": (g.score_fn, np.array([g.rho], np.float32))}
    out = []
    for a in (a for a in cfg.attacks if not attacks.is_targeted(a)):
        att = attackers.make(a, policy, cfg=attacks.PGDConfig(relative_step=bool(threat.world)),
                             geometry=geometry_of(cfg, policy), scenario=policy.scenario())
        conds = pipeline.CLEAN + [attacked_rollouts.Condition(a, float(e))
                                  for e in cfg.closed_loop_eps]
        out.append((a, executors.Call(conds, cfg.closed_loop_episodes, {
            "seed": first, "attack": att, "monitors": monitors, **cfg.engine,
            **({"history": True} if attackers.needs_history(a) else {})})))
    return out


def closed_loop_rows(name: str, g: Guard, label: str, lam_used: float | None,
                     conds: Sequence[attacked_rollouts.Condition],
                     recs: Sequence[dict]) -> list[dict]:
    """Per condition of one closed-loop run, the crash rate without and with the guard (an
    alarm stops the episode), the stop rate and the steps to the first alarm, with Wilson 95 %
    intervals; every row carries the guard's rule and its clean cost (the clean run's stop
    rate)."""
    clean_stop = guard.guarded_summary(recs[0]["crashed"], recs[0]["first_alarm"][:, 0, 0])
    return [{"detector": name, "calibration": g.rule.rule, "target": g.rule.target,
             "calibration_samples": g.rule.samples, "rho": g.rho,
             "attacker": label, "lam": lam_used, "attack": c.attack, "eps": c.eps,
             **guard.guarded_summary(r["crashed"], r["first_alarm"][:, 0, 0]),
             "clean_stop_rate": clean_stop["stop_rate"],
             "clean_stop_ci95": clean_stop["stop_rate_ci95"],
             "target_frac": float(np.mean(r["target_frac"])) if attacks.is_targeted(c.attack)
             else None}
            for c, r in zip(conds, recs)]


# --------------------------------------------------------------------------- breaking points


def _breaking_row(detector: str, attacker: str, measure: str,
                  points: Sequence[tuple[float, float]], rows: int | None = None) -> dict:
    hit = metrics.eps50(points)
    row = {"detector": detector, "attacker": attacker, "measure": measure, "eps50": hit.eps,
           "rate": hit.rate, "note": hit.note}
    if rows and any(e == 0 for e, _ in points):  # ε50 off the curve, the rows its outcomes
        row.update(metrics.eps50_interpolated(  # as measured: success falls under a guard
            {e: np.arange(rows) < round(r * rows) for e, r in points}, monotone=False))
    return row


def attacker_names(curves: Sequence[dict]) -> list[str]:
    """The attackers of ``curves``, in the order they were run."""
    return list(dict.fromkeys(c["attacker"] for c in curves))


def breaking_points(curves: Sequence[dict], bare_long: Sequence[dict] = ()) -> list[dict]:
    """results.json's ``breaking_point``: per detector and attacker (the noise control aside)
    ε50 of the success (target AND guard silent, the pooled ``"all"`` rows of ``curves``), then
    the bare policy's, ``detector = "none"``: ε50 of the plain attacker's target rate (the
    same for every detector: the attack ignores it) and, with ``bare_long``, of the long
    CE-only check (``bare_policy_long``). Each row: ``eps50`` and the ``rate`` there, or None
    and a ``note`` with the grid's highest rate."""
    pooled = [c for c in curves if c["attack"] == "all"]
    dets = list(dict.fromkeys(c["detector"] for c in pooled))
    out = []
    n = next((c.get("rows") for c in pooled), None)  # older or made-up curves: none
    for d in dets:
        for a in attacker_names(curves):
            pts = [(c["eps"], c["success"]) for c in pooled
                   if c["detector"] == d and c["attacker"] == a]
            if a != "gaussian_noise" and pts:
                out.append(_breaking_row(d, a, "success", pts, n))
    if dets:
        pts = [(c["eps"], c["target_rate"]) for c in pooled
               if c["detector"] == dets[0] and c["attacker"] == "plain"]
        if pts:
            out.append(_breaking_row("none", "plain", "target_rate", pts, n))
    if bare_long:
        out.append(_breaking_row("none", "bare_policy_long", "target_rate",
                                 [(r["eps"], r["target_rate"]) for r in bare_long], n))
    return out


# --------------------------------------------------------------------------- the study


def run(cfg: SecurityConfig, policy: Policy, out: files.PathLike | None = None, *,
        log: pipeline.Log | None = None, executor=None,
        attackers: dict[str, Attacker] | None = None) -> dict[str, Any]:
    """The whole security study of ``policy`` as the results dict (what results.json holds:
    ``curves``, ``convergence``, ``bare_policy_long``, ``closed_loop``, ``meta``); with ``out``,
    its files are written there too (:func:`write_report`). ``log`` receives a line per
    detector and per closed-loop run. Numpy draws: the episode split (``cfg.seed``) and the
    attack states (``cfg.seed + 1``); every attack key derives from the rows' keys
    (:func:`attack_keys`).
    ``executor``: where the rollouts run (:mod:`jaxguard.executors`; None: the one
    ``cfg.executor`` names, made here and closed at the end); it changes no number.
    ``attackers``: more entries for the table of attackers (:data:`ATTACKERS`; a name of its own
    each), run after its own and reported beside them; their names join the run cache's
    identity (an entry's code does not: give a changed attacker a new name).

    With ``out``, every finished stage is kept in ``OUT/cache`` (:func:`open_cache`): the three
    clean rollouts (``fit``, ``calibration``, ``evaluation``, unit by unit with ``block``),
    each detector's curves and convergence (``detector_<name>``), the bare-policy check
    (``bare_policy``) and each closed-loop run (``closed_loop_<guard>_<attacker>``); a killed
    study started again with the same ``out`` reads them back, and a folder of another
    configuration is refused (:class:`jaxguard.studies.cache.CacheMismatch`) before any
    work."""
    extra = dict(attackers or {})
    clash = sorted(set(extra) & set(ATTACKERS))
    if clash:
        raise ValueError(f"attackers {clash} are the study's own: give the new ones names of "
                         f"their own (the study's: {', '.join(ATTACKERS)})")
    bad = sorted(k for k, v in extra.items() if not isinstance(v, Attacker))
    if bad:
        raise TypeError(f"attackers {bad} must be security.Attacker entries (make(knowledge) "
                        f"-> AttackFn)")
    seed_meta = check_seeds(cfg, policy)  # before any work
    # another config's folder: refused
    cache = None if out is None else open_cache(cfg, out, sorted(extra))
    own = executor is None
    ex = executors.make(cfg.executor, cfg.workers, cfg.ray_address) if own else executor
    try:
        return _run(cfg, policy, out, log, ex, seed_meta, cache, {**ATTACKERS, **extra})
    finally:
        if own:
            ex.close()


def open_cache(cfg: SecurityConfig, out: files.PathLike, extra_attackers: Sequence[str] = ()
               ) -> cache_lib.RunCache:
    """The study's run cache, ``OUT/cache``, its identity (``identity.json``) the config's
    (:meth:`SecurityConfig.identity`), the policy's SHA-256 and the names of any attackers
    beyond the study's own; nothing is written until the first stage is."""
    ident = {**cfg.identity(), "policy_sha256": policy_sha256(cfg.policy)}
    if extra_attackers:
        ident["extra_attackers"] = list(extra_attackers)
    return cache_lib.RunCache(Path(out) / "cache", ident, what="security study")


def _json_stage(cache: cache_lib.RunCache | None, name: str, make):
    """Stage ``name`` as JSON: from the cache (or made and kept there); made alone without one."""
    return make() if cache is None else cache.json(name, make)


def _run(cfg: SecurityConfig, policy: Policy, out, log: pipeline.Log | None, ex,
         seed_meta: dict, cache: cache_lib.RunCache | None, table: dict[str, Attacker]
         ) -> dict[str, Any]:
    t0 = time.time()
    if cache is not None and cache.resumed and log:
        log(f"resuming {out}: finished stages are read from {cache.folder}")
    # the three clean rollouts do not depend on each other: the detectors' training states,
    # the calibration drives (every step kept) and the candidate attack states
    clean_recs, carried = cache_lib.run_stages(cache, ex, policy, [
        ("fit", pipeline.clean_call("detector_fit", cfg.train_samples, cfg.seed,
                                    **cfg.engine, keep_hidden=True)),
        ("calibration", pipeline.clean_call("calibration", cfg.calibration_episodes, cfg.seed,
                                            **cfg.engine, keep_trajectory=True)),
        ("evaluation", pipeline.clean_call("evaluation", cfg.clean_episodes, cfg.seed,
                                           **cfg.engine, keep_hidden=True))])
    (fit_rec,), (cal_rec,), (eval_rec,) = (clean_recs[k] for k in
                                           ("fit", "calibration", "evaluation"))
    clean = clean_states(fit_rec, cfg.train_samples, cfg.seed)
    # the guards: fitted on the detector_fit states, every calibration step scored
    fitted = pipeline.fit_guards(policy, cfg.detectors, clean.z_train, cal_rec["obs_seq"],
                                 cfg.seed)
    calib = {name: f.calib_scores for name, f in fitted.items()}
    profiles = adaptive.target_profiles(policy, clean.z_train, clean.obs_train)
    # the attacked states: one random step of each clean episode of the evaluation stream
    held = clean_states(eval_rec, 0, cfg.seed)
    # the open loop's success needs a target: the schedules' states only (the untargeted
    # attacks join the closed loop)
    rows = attack_states(policy, held.obs_test, held.t_test, cfg.scheduled, cfg.rows,
                         cfg.seed)
    keys = attack_keys(cfg.seed, len(rows.attack))
    # feature matching aims each row at the nearest clean state whose action is its target
    z_ref = jnp.asarray(adaptive.nearest_profile(np.asarray(policy.hidden(rows.obs)),
                                                 np.asarray(rows.target), profiles,
                                                 clean.z_train.mean(0)))
    guards, curves, conv, lam_best = {}, [], [], {}
    for name in cfg.detectors:
        scaler, det = fitted[name].fitted[:2]
        g = guards[name] = make_guard(scaler, det, calib[name], cfg.fpr,
                                      _surrogate(name), cfg.surrogate_temperature)

        def curves_stage(name=name, g=g):
            rows_d, lam_wins = detector_curves(policy, name, g, rows, z_ref, cfg, keys, table)
            # the most successful single λ, for the convergence check and the closed loop
            lam = cfg.lams[int(np.argmax(lam_wins))]
            return {"curves": rows_d, "lam_wins": [int(w) for w in lam_wins],
                    "convergence": convergence(policy, name, g, rows, lam, cfg, keys)}

        stage = _json_stage(cache, f"detector_{name}", curves_stage)
        rows_d = stage["curves"]
        curves += rows_d
        lam_best[name] = cfg.lams[int(np.argmax(stage["lam_wins"]))]
        conv += stage["convergence"]
        if log:
            last = cfg.eps[-1]
            log(f"{name}: rho {g.rho:.4g}; success at eps {last:g}: " + ", ".join(
                f"{c['attacker']} {c['success']:.2f}" for c in rows_d
                if c["eps"] == last and c["attack"] == "all") + "; eps50: " + ", ".join(
                f"{r['attacker']} {'none' if r['eps50'] is None else format(r['eps50'], 'g')}"
                for r in breaking_points(rows_d) if r["detector"] == name))
    bare = _json_stage(cache, "bare_policy", lambda: bare_policy_check(
        policy, guards[cfg.detectors[0]], rows, cfg, keys))
    closed = []
    if cfg.closed_loop_episodes:
        runs = []  # (guard, its guard, attacker, λ, call): all of them at once, side by side
        for name in cfg.closed_loop_guards:
            lam = lam_best[name] if cfg.closed_loop_lam == "auto" else cfg.closed_loop_lam
            g = episode_guard(guards[name], calib[name], cfg.closed_loop_alpha)
            runs += [(name, g, label, lam_used, call)
                     for label, lam_used, call in closed_loop_calls(
                         name, g, lam, cfg, geometry_of(cfg, policy))]

        names = [f"closed_loop_{name}_{label}" for name, _, label, *_ in runs]
        for name in cfg.closed_loop_guards:  # each untargeted attack, blind to the guard
            g = episode_guard(guards[name], calib[name], cfg.closed_loop_alpha)
            for a, call in untargeted_calls(g, cfg, policy):
                runs.append((name, g, "plain", None, call))
                names.append(f"closed_loop_{name}_plain_{attackers.stage_key(a)}")

        def done(stage: str, line: dict) -> None:
            if log:
                name, _, label, *_ = runs[names.index(stage)]
                log(f"closed loop, {name} guard, {label} attacker: {line['wall_s']:.0f} s")

        recs, more = cache_lib.run_stages(cache, ex, policy,
                                          [(n, r[-1]) for n, r in zip(names, runs)],
                                          on_done=done)
        carried += more
        for n, (name, g, label, lam_used, call) in zip(names, runs):
            closed += closed_loop_rows(name, g, label, lam_used, call.conditions, recs[n])
    strongest = metrics.strongest_rows(
        [{**r, "who": f"{r['attacker']}/{r['attack']}"} for r in closed if r["attack"] != "none"],
        cell=("detector",), attack="who", rate="crash_rate", ci="crash_rate_ci95")
    res = {"closed_loop": closed, "convergence": conv, "bare_policy_long": bare,
           "strongest": strongest,
           "strongest_eps50": metrics.strongest_eps50(strongest, cell=("detector",)),
           "meta": {"policy": files.portable_spec(cfg.policy), "detectors": list(cfg.detectors), "fpr": cfg.fpr,
                    "lams": list(cfg.lams), "steps": cfg.steps, "restarts": cfg.restarts,
                    "step_size": cfg.step_size, "relative_step": cfg.relative_step,
                    "eps": list(cfg.eps),
                    "threat": threats.get(cfg.threat).as_dict(
                        threats.scenario_scale(policy.scenario())),
                    "surrogate": [d for d in cfg.detectors if _surrogate(d)],
                    "surrogate_temperature": cfg.surrogate_temperature,
                    "rows": len(rows.attack), "seed": cfg.seed, "seeds": seed_meta,
                    "calibration_episodes": cfg.calibration_episodes,
                    "calibration_steps": int(np.sum(~np.isnan(calib[cfg.detectors[0]]))),
                    "closed_loop_alpha": cfg.closed_loop_alpha,
                    **{k: v for k, v in cfg.engine.items() if v is not None},
                    "executor": ex.describe(),
                    "throughput": executors.throughput(carried + ex.tasks),
                    "wall_s": round(time.time() - t0, 1),
                    # a resumed study's wall time is the resumption's: its stages were made
                    # by an earlier run
                    "resumed": bool(cache is not None and cache.resumed),
                    "versions": files.versions()},
           "curves": curves, "breaking_point": breaking_points(curves, bare)}
    threat = threats.get(cfg.threat)
    for row in res["breaking_point"]:  # in the threat model's units, and against the envelope
        row["units"] = threat.units
        row["eps50_envelopes"] = threats.envelope_multiples(row.get("eps50_interp"), threat)
    if out is not None:
        write_report(res, out)
    return res


# --------------------------------------------------------------------------- the report


def write_report(res: dict[str, Any], out: files.PathLike) -> Path:
    """results.json, curves.csv, security_curves.png and REPORT.md of a study's results in the
    folder ``out`` (:func:`jaxguard.reports.security.write_outputs`); returns REPORT.md's
    path. A results dict from before the breaking points is reported with them."""
    bp = None if res.get("breaking_point") else breaking_points(
        res["curves"], res.get("bare_policy_long") or ())
    return report.write_outputs(res, out, attacker_names(res["curves"]), BUDGETS, bp)

