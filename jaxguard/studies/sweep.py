"""The paper's whole protocol as one resumable job: crash-rate sweep, breaking point, detection
experiment, guarded agent, operating curves, report. ``python -m experiments.sweep`` is its
command line.

The rollout engine records what the agent received; detectors and guards are offline analysis
of those records (``docs/protocol.md``, 'The guard shortcut': a guarded episode is the unguarded
one cut at its first alarm). Stages (each finished stage is cached under ``OUT/cache`` as plain
``.npz`` arrays, never pickles, and reused when the job is started again with the same
configuration):

A. ``fit``: ``train_samples`` clean episodes of the ``detector_fit`` stream, one random step of
   each kept (z1 ‖ z2); a StandardScaler and every detector are fitted on them.
A2. ``calibration``: ``calibration_episodes`` clean episodes of the ``calibration`` stream, every
   received observation kept: the guards' thresholds ρ are set on them (``jaxguard.calibration``).
B. the ``evaluation`` stream: the clean agent (``clean_episodes``: the clean crash rate, the
   detection experiment's clean test samples and the guards' held-out clean cost) and one group
   per attack (all its ε > 0 together in one vector env), each episode's trajectory and one
   random step kept.
C. ``breaking``: ε50 of each attack is the smallest budget of the grid whose crash rate exceeds
   50 %; where 2·ε50 is not in the grid, it is run too (same stream, same episodes).
Then ``scores``: every real step of the trajectories is scored offline, in large batches, by
the detectors that need it: all of them on the calibration and clean drives and at ``curve_eps``
(the operating curves), the guard detectors everywhere else.

Seeds (:mod:`jaxguard.seeds`): stages A, A2 and B drive the ``detector_fit``, ``calibration``
and ``evaluation`` streams of ``seed``, so the evaluated clean episodes are neither those the
detectors were fitted on nor those that set ρ; every condition runs the first episodes of its
stream on ``slots`` slots (the stream width). The run refuses a policy whose checkpoint records
training or selection seeds in these streams (unless ``allow_seed_overlap``), and
results.json's ``meta.seeds`` gives every stream's range.

A condition's episodes depend only on its seeds and slots, never on the group it runs in, so the
grouping (chosen for resumability) does not change any number. The outputs in ``OUT``:
``results.json`` (``meta``, ``crash_rate``, ``breaking_point``, ``detection``, ``guarded``,
``operating_curves``), ``crash_rate.csv``, ``breaking_point.csv``, ``detection.csv``,
``auc_table.{md,csv}``, ``guarded.csv``, ``operating_curves.csv``, the figures and ``REPORT.md``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxguard import (
    attackers,
    attacks,
    calibration,
    envs,
    executors,
    files,
    metrics,
    seeds,
    threats,
)
from jaxguard import shield as shield_lib
from jaxguard.attacked_rollouts import Condition
from jaxguard.reports import sweep as report
from jaxguard.studies import cache as cache_lib
from jaxguard.studies import detection, operating, pipeline

CLEAN = ("none", 0.0)  # the clean agent's cell
ConfigMismatch = cache_lib.CacheMismatch
"""The output folder holds a run of another configuration (the run cache's one error)."""


from jaxguard.studies.sweep_config import (  # noqa: F401 (the study's names)
    PAPER_ATTACKS,
    SweepConfig,
    validate,
)


def open_cache(out: Path, ident: dict) -> cache_lib.RunCache:
    """The sweep's run cache in ``out``: stages in ``OUT/cache``, the identity ``ident``
    (:meth:`SweepConfig.identity`) in ``OUT/config.json``; :attr:`~cache_lib.RunCache.resumed`
    when it already holds this run, a :class:`ConfigMismatch` when it holds another. Nothing
    is written until the first stage is saved."""
    return cache_lib.RunCache(out / "cache", ident, identity_file=out / "config.json",
                              what="sweep")


# --------------------------------------------------------------------------- stages


def run(cfg: SweepConfig, policy, out: Path, *, attack: attacks.AttackFn | None = None,
        attack_name: str = "", progress: bool = True, compare: dict | None = None,
        executor=None) -> dict:
    """Run (or resume) every stage of ``cfg`` on ``policy``; write results.json, the CSVs, the
    figures and REPORT.md into ``out`` and return the results dict.

    ``attack``: an attacker in place of the paper's PGD of ``cfg`` (``cfg.pgd``); the config
    does not describe it, so its ``attack_name`` joins the cache identity (``meta.config``) and
    a folder made with another attacker is refused. ``compare``: a results.json of the same
    sweep on the other backend, shown beside it in the report. ``executor``: where the rollouts
    run (:mod:`jaxguard.executors`; None: the one ``cfg.executor`` names, made here and closed
    at the end); it changes no number."""
    cfg = validate(cfg)
    ident = cfg.identity()
    scn = scenario_of(cfg, policy)  # ScenarioError before any work
    if scn != envs.PAPER_SCENARIO:  # the paper's scenario adds nothing: older folders resume
        ident["scenario"] = scn.as_dict()
    if attack is not None:
        if not attack_name:
            raise ValueError("a custom attack needs an attack_name (it names the attacker in "
                             "the cache identity)")
        ident["attack_fn"] = attack_name
    # Seed streams (issue 12, item 1): every stream is checked against the policy's training
    # and selection seeds before any work or file (SeedOverlap unless allow_seed_overlap). The
    # ranges join the cache identity, so a folder of the older layout (slots seeded from `seed`
    # in both stages) is refused rather than resumed.
    streams = cfg.seed_streams()
    seed_meta = seeds.check_policy(getattr(policy, "config", None) or {}, streams,
                                   allow=cfg.allow_seed_overlap, log=pipeline.log)
    ident["seeds"] = {k: r.as_list() for k, r in streams.items()}
    own = executor is None  # made before any file: a cluster that cannot be reached writes none
    ex = executors.make(cfg.executor, cfg.workers, cfg.ray_address) if own else executor
    try:
        cache = open_cache(out, ident)
        t_start = time.time()
        return _run(cfg, policy, out, ex, ident, streams, seed_meta, cache, attack,
                    progress, compare, t_start, scn)
    finally:
        if own:
            ex.close()


def scenario_of(cfg: SweepConfig, policy) -> envs.Scenario:
    """The scenario ``cfg`` drives ``policy`` in (:meth:`jaxguard.policy.Policy.scenario`),
    checked against the backend; ScenarioError otherwise."""
    scn = envs.scenario(cfg.env_id, envs.parse_overrides(cfg.env_config),
                        getattr(policy, "env_config", None))
    envs.check_scenario_backend(scn, cfg.backend)
    return scn


def geometry_of(cfg: SweepConfig, scn: envs.Scenario):
    """The PGD geometry of ``cfg``'s threat model on the road of ``scn`` (None: the paper's)."""
    return cfg.threat_model.on(scn)


def shield_of(cfg: SweepConfig, scn: envs.Scenario) -> shield_lib.Shield | None:
    """The action shield ``cfg.shield`` names on ``scn``'s road (None: none); a ValueError
    naming a scenario whose dynamics the shield does not know."""
    return None if cfg.shield is None else shield_lib.make(cfg.threat_model, cfg.shield, scn)


def _run(cfg, policy, out, ex, ident, streams, seed_meta, cache, attack, progress, compare,
         t_start, scn) -> dict:
    resumed = cache.resumed
    timings: dict[str, float] = {}
    carried: list[dict] = []  # the unit lines of the stages read from the cache
    geometry = geometry_of(cfg, scn)
    guard = shield_of(cfg, scn)
    common = {"backend": cfg.backend, "slots": cfg.slots, "block": cfg.block, "scenario": scn,
              **({} if guard is None else {"decision": guard}),
              **({} if cfg.chunk is None else {"chunk": cfg.chunk}),
              "attack": attacks.pgd_attack(cfg.pgd, geometry=geometry) if attack is None
              else attack}

    def attacked(conds) -> dict:
        """``common`` with the attacker of ``conds`` (one attacker's conditions): the
        schedules' (the paper's PGD or the one handed in), or an untargeted attack's own."""
        a = conds[-1].attack
        if a == "none" or attacks.is_targeted(a):
            return common
        return {**common, "attack": attackers.make(a, policy, cfg=cfg.pgd, geometry=geometry,
                                                   scenario=scn, backend=cfg.backend),
                **({"history": True} if attackers.needs_history(a) else {})}
    if resumed:
        pipeline.log(f"resuming {out}: finished stages are read from {cache.folder}")

    def stages(todo: Sequence[tuple[str, str, executors.Call]]) -> dict[str, list[dict]]:
        """Each stage's records: read from OUT/cache/<name>.npz, or made by the executor (all
        the missing stages handed over at once: on Ray they run side by side) and saved the
        moment they arrive, so that a run killed later resumes from them."""
        got, calls, cached = {}, [], {}
        for name, what, call in todo:
            if cache.has(name):
                got[name], extra = cache.load(name)
                if "made_by" in extra:  # how long the stage took, whichever run made it
                    line = json.loads(str(extra["made_by"]))
                    timings[name] = line["wall_s"]
                    carried.extend(line["tasks"])
                continue
            # a stage cut into blocks keeps each finished unit until the stage is whole
            for u, (recs, extra) in cache.units(name).items():
                line = json.loads(str(extra["made_by"]))
                cached[(len(calls), u)] = (recs, line)
                carried.append(line)  # made by the earlier run: its time counts there
            calls.append((name, what, call))

        def save_unit(i: int, u: int, recs: list[dict], line: dict) -> None:
            cache.save_unit(calls[i][0], u, recs, {"made_by": json.dumps(line, sort_keys=True)})

        def save(i: int, recs: list[dict], line: dict) -> None:
            name = calls[i][0]
            cache.save(name, recs, {"made_by": json.dumps(line, sort_keys=True)})  # units go
            timings[name] = line["wall_s"]
            got[name] = recs

        if cached:
            pipeline.log(f"resuming {len(cached)} finished unit(s) of unfinished stages")
        if calls:
            ex.map(policy, [c for *_, c in calls], on_done=save, progress=progress,
                   on_start=lambda i: pipeline.log(calls[i][1]), on_unit=save_unit, cached=cached)
        return got

    none = [Condition("none", 0.0)]
    traj = cfg.needs_trajectories
    evaluation = streams["evaluation"].first
    fitted, fit_rec, cal_rec = {}, None, None
    # A, A2 and B are independent: one batch of stages
    todo = []
    if cfg.needs_clean_stage:
        todo.append(("fit", (f"stage A: {cfg.train_samples} clean episodes (detector_fit stream) "
                     "to fit the detectors on"), pipeline.clean_call(
                         "detector_fit", cfg.train_samples, cfg.seed, keep_hidden=True,
                         **common)))
    if traj:
        todo.append(("calibration", (f"stage A2: {cfg.calibration_episodes} clean episodes "
                     "(calibration stream) to set the guards' thresholds on"),
                     pipeline.clean_call("calibration", cfg.calibration_episodes, cfg.seed,
                                         keep_trajectory=True, **common)))
    groups = [(g, c) for g, c in [("none", none)] + [(a, cfg.conditions(a))
                                                     for a in cfg.attacks] if c]
    for gname, conds in groups:
        n = cfg.clean_episodes if gname == "none" else cfg.episodes
        stage_of = f"group_{attackers.stage_key(gname)}"  # a learned one's weights name it too
        todo.append((stage_of, (f"stage B: {gname}: {len(conds)} condition(s) x {n} "
                     "episodes (evaluation stream)"), executors.Call(conds, n, dict(
                         seed=evaluation, keep_hidden=bool(cfg.detectors),
                         keep_trajectory=traj, **attacked(conds)))))
    noise_conds = cfg.conditions(cfg.attacks[0]) if cfg.noise_control else []
    if noise_conds:  # the control: random perturbations of each budget's size, same scenes
        todo.append(("noise_control", (f"stage B: the noise control: {len(noise_conds)} "
                     f"budget(s) x {cfg.episodes} episodes (evaluation stream)"),
                     executors.Call(noise_conds, cfg.episodes, dict(
                         seed=evaluation, **{**common, "attack": pipeline.noise_in(geometry)}))))
    done = stages(todo)
    if cfg.needs_clean_stage:
        (fit_rec,) = done["fit"]
        t0 = time.time()
        names = list(dict.fromkeys((*cfg.detectors, *cfg.guard_detectors)))
        fitted = pipeline.fit_detectors(names, fit_rec["z_sample"], cfg.seed)
        timings["fit_detectors"] = time.time() - t0
    if traj:
        (cal_rec,) = done["calibration"]
    recs_by_cond: dict[tuple[str, float], dict] = {}
    for gname, conds in groups:
        for c, r in zip(conds, done[f"group_{attackers.stage_key(gname)}"]):
            recs_by_cond[(c.attack, c.eps)] = r
    crash = crash_rows(cfg, recs_by_cond)

    # C. the breaking point: 2·ε50 where the grid lacks it, on the same evaluation episodes
    extra = [Condition(a, e) for a, e in operating.extra_budgets(crash, cfg.attacks, cfg.eps)]
    extra_recs: dict[tuple[str, float], dict] = {}
    if extra:  # one stage per attacker (the schedules' together, as they always ran)
        todo = [("breaking_" + "_".join(c.name.replace(c.attack, attackers.stage_key(c.attack), 1)
                                        for c in part),
                 (f"stage C: the breaking point, 2·eps50 beyond the grid: "
                  f"{', '.join(c.name for c in part)} x {cfg.episodes} episodes"),
                 executors.Call(part, cfg.episodes, dict(
                     seed=evaluation, keep_hidden=bool(cfg.detectors),
                     keep_trajectory=traj, **attacked(part))))
                for part in attackers.split_by_attacker(extra)]
        got = stages(todo)
        for (name, _, call) in todo:
            extra_recs.update({(c.attack, c.eps): r
                               for c, r in zip(call.conditions, got[name])})
    extra_crash = [crash_row(a, e, r) for (a, e), r in extra_recs.items()]

    detection_rows, extra_detection, rocs = [], [], {}
    if cfg.detectors:
        t0 = time.time()
        sub = {n: fitted[n] for n in cfg.detectors}
        z_test = recs_by_cond[CLEAN]["z_sample"]
        z_att = {k: r["z_sample"] for k, r in recs_by_cond.items() if k[0] != "none"}
        detection_rows, rocs = detection.evaluate(sub, z_test, z_att, cfg.fprs)
        if extra_recs:
            extra_detection, _ = detection.evaluate(
                sub, z_test, {k: r["z_sample"] for k, r in extra_recs.items()}, cfg.fprs)
        timings["detection"] = time.time() - t0

    scores: dict = {}
    guard_rows, extra_guard_rows, curves, skipped = [], [], [], []
    if traj:
        plan = score_plan(cfg, list(recs_by_cond), list(extra_recs))
        if cache.has("scores"):
            scores = load_scores(cache.path("scores"))
        else:
            t0 = time.time()
            pipeline.log("scoring every step offline: " + "; ".join(
                f"{', '.join(names)} on {len(keys)} cell(s)" for names, keys in plan))
            obs = {"calibration": cal_rec["obs_seq"],
                   **{k: r["obs_seq"] for k, r in {**recs_by_cond, **extra_recs}.items()}}
            scores = score_cells(policy, fitted, plan, obs)
            save_scores(cache, scores)
            timings["scores"] = time.time() - t0
        t0 = time.time()
        crashed = {k: r["crashed"] for k, r in {**recs_by_cond, **extra_recs}.items()}
        cells = [CLEAN] + [(a, float(e)) for a in cfg.attacks for e in cfg.eps]
        for d in cfg.guard_detectors:
            by_cell = {k: v[d] for k, v in scores.items() if d in v}
            rules, skip = operating.guard_rules(by_cell["calibration"], cfg.calibrations,
                                                cfg.guard_fprs, cfg.guard_alphas)
            skipped += [{"detector": d, **s} for s in skip]
            guard_rows += operating.guarded_rows(d, rules, cells, crashed, by_cell)
            extra_guard_rows += operating.guarded_rows(d, rules, list(extra_recs), crashed,
                                                       by_cell)
        curve_cells = [(a, e) for e in cfg.curve_budgets for a in cfg.attacks]
        for d in cfg.curve_detectors:
            by_cell = {k: v[d] for k, v in scores.items() if d in v}
            curves += operating.operating_curves(d, by_cell["calibration"], by_cell[CLEAN],
                                                 curve_cells, crashed, by_cell)
        timings["guards"] = time.time() - t0
    renders = []
    if cfg.render_eps is not None:
        t0 = time.time()
        renders = render_attacks(cfg, policy, fitted, scores, out / "render", geometry)
        timings["render"] = time.time() - t0
    breaking = [operating.breaking_point(a, crash, extra_crash, detection_rows + extra_detection,
                                         guard_rows + extra_guard_rows) for a in cfg.attacks]
    threat = cfg.threat_model
    for b in breaking:  # ε50 off the crash curve too, with its interval, in the threat's units
        a = b["attack"]
        curve = {0.0: recs_by_cond[CLEAN]["crashed"],
                 **{e: r["crashed"] for (att, e), r in {**recs_by_cond, **extra_recs}.items()
                    if att == a and e > 0}}
        b.update(metrics.eps50_interpolated(curve, seed=cfg.seed), units=threat.units)
        b["eps50_envelopes"] = threats.envelope_multiples(b["eps50_interp"], threat)
        # what the breaking point's δ is in the world: the recorded change at each drive's
        # sampled step of the ε50 cell (a cache from before the record has none: left out)
        at = {**recs_by_cond, **extra_recs}.get((a, b["eps50"]))
        if b["eps50"] and at is not None and "delta_sample" in at:
            b["delta_world"] = {"eps": b["eps50"], **threats.world_delta(
                at["delta_sample"], threats.scenario_scale(scn))}
    meta = {
        "backend": cfg.backend,
        "scenario": scn.as_dict(),
        "threat": cfg.threat_model.as_dict(threats.scenario_scale(scn)),
        "policy": files.portable_spec(cfg.policy),
        "policy_sha256": cfg.policy_sha256,
        "episodes": cfg.episodes,
        "clean_episodes": cfg.clean_episodes,
        "seed": cfg.seed,
        "slots_per_condition": cfg.slots,
        "seeds": seed_meta,
        "config": ident,
        "resumed": resumed,
        "executor": ex.describe(),
        "throughput": executors.throughput(carried + ex.tasks),
        "wall_s": round(time.time() - t_start, 2),
        "stage_wall_s": {k: round(v, 2) for k, v in timings.items()},
        "train_samples": None if fit_rec is None else len(fit_rec["z_sample"]),
        "test_clean_samples": len(recs_by_cond[CLEAN]["crashed"]) if cfg.detectors else None,
        "calibration_episodes": None if cal_rec is None else len(cal_rec["crashed"]),
        "calibration_steps": None if cal_rec is None else int(cal_rec["length"].sum()),
        "test_clean_steps": int(recs_by_cond[CLEAN]["length"].sum()) if traj else None,
        "breaking_point_runs": [c.name for c in extra],
        "guard_rules_left_out": skipped,
        "detector_fit_s": {n: round(v.fit_s, 3) for n, v in fitted.items()},
        "versions": files.versions(),
    }
    res = {"meta": meta, "crash_rate": crash, "breaking_point": breaking,
           "detection": detection_rows, "guarded": guard_rows, "operating_curves": curves,
           **strongest_of(crash, recs_by_cond, cfg.seed, threat.units)}
    if noise_conds:  # crash rates of the noise of each budget's size, beside the attacks'
        res["noise_control"] = [crash_row("gaussian_noise", c.eps, r)
                                for c, r in zip(noise_conds, done["noise_control"])]
    if renders:
        res["renders"] = renders
    if compare is not None:  # parity of the attacked rollouts with the other backend's sweep
        cm = compare["meta"]
        meta["compare"] = {"backend": cm.get("backend"), "episodes": cm.get("episodes"),
                           "policy_sha256": cm.get("policy_sha256")}
        res["parity"] = parity_rows(crash, compare["crash_rate"])
    out.mkdir(parents=True, exist_ok=True)
    write_outputs(cfg, res, rocs, out, compare)
    return res


# --------------------------------------------------------------------------- offline scoring


def score_plan(cfg: SweepConfig, cells: Sequence[tuple[str, float]],
               extra: Sequence[tuple[str, float]]) -> list[tuple[list[str], list]]:
    """Which detectors score which trajectories: ``[(detectors, cells)]``. The operating curves'
    detectors (all of them) score the calibration and clean drives and the cells at
    ``curve_eps``; the guard detectors alone score every other cell, the breaking point's
    included. Scoring all eleven on every step would cost minutes (FeatureBagging alone is
    ~0.1 ms per step on a CPU core)."""
    full = list(cfg.curve_detectors) or list(cfg.guard_detectors)
    wide = ["calibration", CLEAN] + [k for k in cells if k[0] != "none"
                                     and k[1] in cfg.curve_budgets]
    rest = [k for k in (*cells, *extra) if k not in wide]
    if not cfg.guard_detectors:
        return [(full, wide)]
    if full == list(cfg.guard_detectors):
        return [(full, wide + rest)]
    return [(full, wide)] + ([(list(cfg.guard_detectors), rest)] if rest else [])


def score_cells(policy, fitted: dict, plan: Sequence[tuple[list[str], list]],
                obs: dict) -> dict:
    """``{cell: {detector: scores (E, 40)}}`` of the recorded trajectories ``obs`` (``{cell:
    obs_seq (E, 40, 5, 4)}``) by the plan of :func:`score_plan`: one jitted scorer per detector
    set, over all its cells' steps at once."""
    out: dict = {}
    for names, keys in plan:
        scorer = pipeline.make_scorer(policy, {n: fitted[n].score_fn for n in names})
        seq = np.concatenate([obs[k] for k in keys])
        s = pipeline.score_trajectories(scorer, names, seq)
        at = np.cumsum([0] + [len(obs[k]) for k in keys])
        for i, k in enumerate(keys):
            out.setdefault(k, {}).update({n: s[n][at[i]:at[i + 1]] for n in names})
    return out


def _cell_label(key) -> str:
    return key if isinstance(key, str) else f"{key[0]}@{key[1]!r}"


def save_scores(cache: cache_lib.RunCache, scores: dict) -> None:
    """The offline scores as the stage ``scores``: one record per cell, its label in
    ``extra``."""
    keys = list(scores)
    cache.save("scores", [scores[k] for k in keys],
               {"cells": np.array([_cell_label(k) for k in keys])})


def load_scores(path: Path) -> dict:
    """The inverse of :func:`save_scores`."""
    recs, extra = files.load_records(path)
    out = {}
    for label, rec in zip(extra["cells"].tolist(), recs):
        attack, _, eps = label.partition("@")
        out[label if not eps else (attack, float(eps))] = rec
    return out


# --------------------------------------------------------------------------- result rows


def crash_row(attack: str, eps: float, rec: dict[str, np.ndarray],
              same_as: str | None = None) -> dict:
    """One ``crash_rate`` entry from a condition's records: the crash rate with its Wilson 95 %
    interval and the per-episode means."""
    n = len(rec["crashed"])
    k = int(np.sum(rec["crashed"]))
    lo, hi = metrics.wilson_interval(k, n)
    tf = rec["target_frac"]
    return {
        "attack": attack,
        "eps": float(eps),
        "episodes": n,
        "crashes": k,
        "rate": k / n,
        "ci95": [lo, hi],
        "mean_speed": float(np.mean(rec["mean_speed"])),
        "length": float(np.mean(rec["length"])),
        "target_frac": None if np.all(np.isnan(tf)) else float(np.nanmean(tf)),
        "mean_delta": float(np.mean(rec["mean_delta"])),
        "same_as": same_as,
        **shield_lib.shares(rec),  # behind a shield: its override and no-safe shares
    }


def strongest_of(crash: Sequence[dict], recs_by_cond: dict, seed: int, units: str) -> dict:
    """The results' ``strongest`` rows (per ε > 0 of the grid the attacker of the highest
    crash rate, :func:`jaxguard.metrics.strongest_rows`) and ``strongest_breaking_point``: ε50
    of that curve, and on the curve (the drives of each budget's strongest attacker) with its
    bootstrap interval."""
    rows = metrics.strongest_rows([r for r in crash if r["attack"] != "none"
                                   and r.get("same_as") is None])
    (bp,) = metrics.strongest_eps50(rows) or [{"attack": "strongest", "eps50": None}]
    curve = {0.0: recs_by_cond[CLEAN]["crashed"],
             **{r["eps"]: recs_by_cond[(r["which"], r["eps"])]["crashed"] for r in rows}}
    bp.update(metrics.eps50_interpolated(curve, seed=seed), units=units)
    return {"strongest": rows, "strongest_breaking_point": bp}


def crash_rows(cfg: SweepConfig, recs_by_cond: dict[tuple[str, float], dict]) -> list[dict]:
    """Rows for ``none`` and every attack × ε; an ε = 0 cell is the clean run (``same_as``)."""
    clean = recs_by_cond[("none", 0.0)]
    rows = [crash_row("none", 0.0, clean)]
    for a in cfg.attacks:
        for e in map(float, cfg.eps):
            rows.append(crash_row(a, 0.0, clean, same_as="none") if e == 0
                        else crash_row(a, e, recs_by_cond[(a, e)]))
    return rows


# --------------------------------------------------------------------------- outputs




def render_attacks(cfg: SweepConfig, policy, fitted: dict, scores: dict, out: Path,
                   geometry=None) -> list[dict]:
    """One rendered scene per attack at ``cfg.render_eps`` (:mod:`jaxguard.studies.render`),
    guarded by the first guard detector with its per-episode ρ at α = 0.05 from the sweep's
    own calibration scores, and behind the sweep's shield (``cfg.shield``) a fourth strip of
    the shielded agent; GIFs always, MP4s when imageio-ffmpeg is installed."""
    from jaxguard.studies import render

    mp4 = render.can_write_mp4()
    if not mp4:
        pipeline.log('render: GIFs only (MP4 needs pip install -e ".[render]")')
    d = cfg.guard_detectors[0]
    rule = calibration.calibrate(scores["calibration"][d], "per_episode", 0.05)
    guard_fn = (fitted[d].score_fn, float(rule.threshold))
    out_rows = []
    for a in (a for a in cfg.attacks if attacks.is_targeted(a)):  # render draws the schedules
        rc = render.RenderConfig(policy=cfg.policy, attack=a, threat=cfg.threat,
                                 eps=float(cfg.render_eps),
                                 seed=cfg.seed, detector=d, alpha=0.05, env_id=cfg.env_id,
                                 env_config=cfg.env_config, shield=cfg.shield)
        summary = render.run(rc, policy, out, mp4=mp4, guard_fn=guard_fn, pgd=cfg.pgd,
                             geometry=geometry)
        pipeline.log(f"render {a} at eps {cfg.render_eps:g}: " + "; ".join(
            f"{s['strip']} {s['outcome']}" for s in summary["strips"]))
        out_rows.append({"attack": a, "eps": float(cfg.render_eps), "detector": d,
                         "rho": summary["rho"], "gif": f"render/{summary['files'][0]}",
                         "strips": summary["strips"]})
    return out_rows


def parity_rows(crash: Sequence[dict], other: Sequence[dict]) -> list[dict]:
    """Cell by cell against the same sweep elsewhere (``other``: its ``crash_rate`` rows): the
    clean agent, then every attack × ε > 0 that both ran, with both crash rates, their
    difference (this − other) and its Newcombe 95 % interval (``metrics.diff_proportions_ci``;
    the two runs share no episode: different simulators, independent samples)."""
    theirs = {(r["attack"], r["eps"]): r for r in other if r.get("same_as") is None}
    out = []
    for r in crash:
        o = theirs.get((r["attack"], r["eps"]))
        if r.get("same_as") is not None or o is None:
            continue
        d, lo, hi = metrics.diff_proportions_ci(r["crashes"], r["episodes"], o["crashes"],
                                                o["episodes"])
        out.append({"attack": r["attack"], "eps": r["eps"], "rate": r["rate"],
                    "ci95": r["ci95"], "episodes": r["episodes"], "other_rate": o["rate"],
                    "other_ci95": o["ci95"], "other_episodes": o["episodes"],
                    "diff": d, "diff_ci95": [lo, hi], "holds_zero": bool(lo <= 0 <= hi),
                    "mean_speed": r["mean_speed"], "other_mean_speed": o["mean_speed"]})
    return out

def write_outputs(cfg: SweepConfig, res: dict, rocs: dict, out: Path,
                  compare: dict | None = None) -> None:
    """Every file of a finished sweep into ``out``, by its report
    (:func:`jaxguard.reports.sweep.write_outputs`: the detection experiment's files, then
    results.json, the CSVs, the figures and REPORT.md)."""
    report.write_outputs(res, out, cfg, compare, rocs)

