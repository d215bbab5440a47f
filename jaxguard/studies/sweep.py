"""The paper's whole protocol as one resumable job: crash-rate sweep, detection experiment,
guarded sweep, report. ``python -m experiments.sweep`` is its command line.

Stages (each finished stage is cached under ``OUT/cache`` as plain ``.npz`` arrays, never
pickles, and reused when the job is started again with the same configuration):

A. ``clean``: the clean agent for ``clean_episodes`` episodes, one random step of each kept
   (z1 ‖ z2). Split by episode into the detectors' training samples and clean test samples;
   a StandardScaler and every detector are fitted on the training samples; each guard
   detector's ρ is the (1 − FPR) quantile of its scores on the clean test samples.
B. one group per attack (all its ε > 0 together in one vector env), plus the clean agent again
   with the guard's monitors: every step of every episode is scored by every guard detector, so
   the guarded outcome at every threshold follows exactly (``docs/protocol.md``, the guard
   shortcut). The clean rerun uses the same seeds and slots as stage A, so it is the same
   episodes.

A condition's episodes depend only on its seeds and slots, never on the group it runs in, so the
grouping (chosen for resumability) does not change any number. The outputs in ``OUT``:
``results.json`` (``meta``, ``crash_rate``, ``detection``, ``guarded``), ``crash_rate.csv``,
``detection.csv``, ``auc_table.{md,csv}``, ``guarded.csv``, the figures and ``REPORT.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxguard import attacks, detectors, envs, figures, files, guard, metrics, tables
from jaxguard.campaign import Condition, default_slots, run_conditions
from jaxguard.studies import detection

PAPER_EPS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
PAPER_ATTACKS = ("brake", "speed", "lane_change")


class ConfigMismatch(ValueError):
    """The output folder holds a run of another configuration."""


class ConfigError(ValueError):
    """A bad :class:`SweepConfig` value. ``field`` names it and the message is
    ``field + rest``, so a command line can name the flag instead (``--{field} + rest``)."""

    def __init__(self, field: str, rest: str):
        self.field, self.rest = field, rest
        super().__init__(field + rest)


@dataclass(frozen=True)
class SweepConfig:
    """Everything the sweep's numbers depend on (its cache identity, recorded in results.json
    ``meta.config``), plus ``workers``, which changes no number."""

    policy: str = "shipped"
    """policy checkpoint (.msgpack with its .json) or 'shipped'"""
    policy_sha256: str = ""
    """SHA-256 of the policy's .msgpack: names the exact weights in the cache identity"""
    backend: str = "envpool"
    """simulator: envpool (fast C++ port) or highway-env (the reference)"""
    episodes: int = 1000
    """episodes per attack × ε condition (the paper: 1000)"""
    clean_episodes: int = 1500
    """clean episodes: the clean crash rate and, with detectors, the samples (the paper: 1500 =
    500 detector-training + 1000 test samples, one random step of each)"""
    eps: tuple[float, ...] = PAPER_EPS
    """ℓ2 budgets (>= 0) on the normalised observation; at ε = 0 every attack is the clean run"""
    attacks: tuple[str, ...] = PAPER_ATTACKS
    """attacks from: brake, speed, lane_change (the clean agent always runs)"""
    steps: int = 20
    """PGD steps (the paper: 20)"""
    step_size: float = 0.1
    """PGD step α; absolute unless relative_step (then α·ε)"""
    relative_step: bool = False
    """read α as a fraction of ε (Foolbox rel_stepsize) instead of an absolute step
    (abs_stepsize, the default reading of the paper)"""
    random_start: bool = True
    """start PGD at a uniform point of the ε-ball (Foolbox's default), not at the clean
    observation"""
    seed: int = 0
    """seed of the env slots (seed, seed + 1, ... in every condition: common random numbers),
    of PGD's random starts, of the train/test split and of the randomised detectors"""
    slots: int = 0
    """env slots per condition (results depend on it, like on the seed); 0: about 1024 in all
    on envpool, 4 per condition on highway-env"""
    detectors: tuple[str, ...] = ()
    """detectors of the detection experiment (Table 1, Figure 2, AUC against ε), from
    jaxguard.detectors.NAMES (none: no detection experiment)"""
    train_samples: int = 500
    """clean samples the scaler and the detectors are fitted on (the paper: 500); the other
    clean episodes give the clean test samples"""
    detect_eps: float = 3.0
    """the ε of Table 1 and Figure 2 (one of the budgets > 0 in eps)"""
    fprs: tuple[float, ...] = (0.01, 0.05, 0.1)
    """false-positive rates at which the detection experiment reports the TPR"""
    guard_detectors: tuple[str, ...] = ()
    """detectors guarding the agent in the closed-loop sweep (Figure 3; the paper: OCSVM);
    none: no guarded sweep"""
    guard_fprs: tuple[float, ...] = (0.001, 0.01, 0.1)
    """per-step false-positive rates that set the guard's threshold ρ on clean test data (the
    paper: 0.1)"""
    workers: int | None = field(default=None, compare=False)
    """highway-env worker processes (none: one per core); changes no number"""

    @property
    def pgd(self) -> attacks.PGDConfig:
        return attacks.PGDConfig(steps=self.steps, step_size=self.step_size,
                                 relative_step=self.relative_step, random_start=self.random_start)

    @property
    def needs_clean_stage(self) -> bool:
        return bool(self.detectors or self.guard_detectors)

    def conditions(self, attack: str) -> list[Condition]:
        return [Condition(attack, float(e)) for e in self.eps if float(e) > 0]

    def identity(self) -> dict:
        """What the results depend on (workers and progress bars do not), as JSON values."""
        d = dataclasses.asdict(self)
        d.pop("workers")
        return json.loads(json.dumps(d))

    def resolved(self) -> SweepConfig:
        """The config with ``slots`` = 0 replaced by the default slot count."""
        if self.slots:
            return self
        n_cond = 1 + len(self.attacks) * sum(float(e) > 0 for e in self.eps)
        return dataclasses.replace(self, slots=default_slots(
            self.backend, n_cond, max(self.episodes, self.clean_episodes)))


def validate(cfg: SweepConfig) -> SweepConfig:
    """``cfg`` if every value is allowed, else a :class:`ConfigError` naming the first bad
    field, its value and what is allowed (raised before any simulator or compile time)."""
    for name in ("eps", "attacks", "fprs", "guard_fprs"):
        if not getattr(cfg, name):
            raise ConfigError(name, " is empty")
    if cfg.backend not in envs.BACKENDS:
        raise ConfigError("backend", f": {cfg.backend!r} is not one of {list(envs.BACKENDS)}")
    for a in cfg.attacks:
        try:
            attacks.check_attack(a)
        except ValueError as e:
            raise ConfigError("attacks", f" {','.join(cfg.attacks)!r}: {e}") from None
    if len(set(cfg.attacks)) != len(cfg.attacks):
        raise ConfigError("attacks", f": duplicate attacks in {list(cfg.attacks)}")
    if "none" in cfg.attacks:
        raise ConfigError("attacks", ": 'none' is always run (it is the eps = 0 point); list "
                          "only " + ", ".join(attacks.ATTACKS[1:]))
    bad = [e for e in cfg.eps if not math.isfinite(e) or e < 0]
    if bad:
        raise ConfigError("eps", f": budgets must be finite and >= 0, got {bad}")
    if len(set(cfg.eps)) != len(cfg.eps):
        raise ConfigError("eps", f": duplicate budgets in {list(cfg.eps)}")
    for name in ("detectors", "guard_detectors"):
        try:
            detectors.check_names(getattr(cfg, name))
        except ValueError as e:
            raise ConfigError(name, f": {e}") from None
    for name in ("fprs", "guard_fprs"):
        bad = [f for f in getattr(cfg, name) if not 0 < f < 1]
        if bad:
            raise ConfigError(name, f": rates must lie in (0, 1), got {bad}")
    for name, lo in (("episodes", 1), ("steps", 1), ("slots", 0), ("workers", 1), ("seed", 0),
                     ("clean_episodes", 2)):
        v = getattr(cfg, name)
        if v is not None and v < lo:
            raise ConfigError(name, f" must be >= {lo}, got {v}")
    if cfg.needs_clean_stage and not 0 < cfg.train_samples < cfg.clean_episodes:
        raise ConfigError("train_samples", f" must lie in (0, clean_episodes = "
                          f"{cfg.clean_episodes}), got {cfg.train_samples}")
    if cfg.detectors and (cfg.detect_eps not in cfg.eps or cfg.detect_eps == 0):
        raise ConfigError("detect_eps", f" {cfg.detect_eps:g} must be one of the budgets > 0 in "
                          f"eps ({','.join(f'{e:g}' for e in cfg.eps)})")
    if not (math.isfinite(cfg.step_size) and cfg.step_size > 0):
        raise ConfigError("step_size", f" must be > 0, got {cfg.step_size}")
    return cfg


def prepare_folder(out: Path, ident: dict) -> bool:
    """Create ``out`` or check it belongs to the run of identity ``ident``
    (:meth:`SweepConfig.identity`); True when it already holds this run, a
    :class:`ConfigMismatch` when it holds another."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "config.json"
    if path.exists():
        old = json.loads(path.read_text())
        if old != ident:
            diff = {k: (old.get(k), ident.get(k)) for k in dict.fromkeys([*ident, *old])
                    if old.get(k) != ident.get(k)}
            raise ConfigMismatch(
                f"{str(out)!r} holds a sweep with another configuration (old, new): {diff}. "
                "Use another --out, or delete the folder to start afresh.")
        return True
    files.write_json(path, ident)
    return False


# --------------------------------------------------------------------------- stages


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(cfg: SweepConfig, policy, out: Path, *, attack: attacks.AttackFn | None = None,
        attack_name: str = "", progress: bool = True, compare: dict | None = None) -> dict:
    """Run (or resume) every stage of ``cfg`` on ``policy``; write results.json, the CSVs, the
    figures and REPORT.md into ``out`` and return the results dict.

    ``attack``: an attacker in place of the paper's PGD of ``cfg`` (``cfg.pgd``); the config
    does not describe it, so its ``attack_name`` joins the cache identity (``meta.config``) and
    a folder made with another attacker is refused. ``compare``: a results.json of the same
    sweep on the other backend, shown beside it in the report."""
    cfg = validate(cfg).resolved()
    ident = cfg.identity()
    if attack is not None:
        if not attack_name:
            raise ValueError("a custom attack needs an attack_name (it names the attacker in "
                             "the cache identity)")
        ident["attack_fn"] = attack_name
    resumed = prepare_folder(out, ident)
    cache = out / "cache"
    t_start = time.time()
    timings: dict[str, float] = {}
    common = {"backend": cfg.backend, "slots": cfg.slots, "seed": cfg.seed,
              "attack": attacks.pgd_attack(cfg.pgd) if attack is None else attack,
              "workers": cfg.workers, "progress": progress}
    if resumed:
        _log(f"resuming {out}: finished stages are read from {cache}")

    fitted, thresholds, z_train, z_test = {}, {}, None, None
    if cfg.needs_clean_stage:
        path = cache / "clean.npz"
        if path.exists():
            (clean_a,), _ = files.load_records(path)
        else:
            t0 = time.time()
            _log(f"stage A: {cfg.clean_episodes} clean episodes ({cfg.slots} slots)")
            (clean_a,) = run_conditions(policy, [Condition("none", 0.0)], cfg.clean_episodes,
                                        keep_hidden=True, **common)
            files.save_records(path, [clean_a])
            timings["clean"] = time.time() - t0
        t0 = time.time()
        z_train, z_test = detection.split_clean(clean_a["z_sample"], cfg.train_samples, cfg.seed)
        names = list(dict.fromkeys((*cfg.detectors, *cfg.guard_detectors)))
        fitted = detectors.fit_detectors(names, z_train, cfg.seed)
        for name in cfg.guard_detectors:
            s = detection.score(fitted, name, z_test)
            thresholds[name] = np.array([detectors.threshold_at_fpr(s, f) for f in cfg.guard_fprs],
                                        np.float32)
        timings["fit"] = time.time() - t0

    monitors = {name: (guard.make_score_fn(*fitted[name][:2]), thresholds[name])
                for name in cfg.guard_detectors}
    groups = [("none", [Condition("none", 0.0)])] + [(a, cfg.conditions(a)) for a in cfg.attacks]
    recs_by_cond: dict[tuple[str, float], dict] = {}
    for gname, conds in groups:
        if not conds:
            continue
        path = cache / f"group_{gname}.npz"
        if path.exists():
            recs, _ = files.load_records(path)
        else:
            t0 = time.time()
            n = cfg.clean_episodes if gname == "none" else cfg.episodes
            _log(f"stage B: {gname}: {len(conds)} condition(s) x {n} episodes")
            recs = run_conditions(policy, conds, n, keep_hidden=bool(cfg.detectors) and
                                  gname != "none", monitors=monitors or None, **common)
            files.save_records(path, recs)
            timings[f"group_{gname}"] = time.time() - t0
        for c, r in zip(conds, recs):
            recs_by_cond[(c.attack, c.eps)] = r

    detection_rows, rocs = [], {}
    if cfg.detectors:
        t0 = time.time()
        z_att = {k: r["z_sample"] for k, r in recs_by_cond.items() if k[0] != "none"}
        sub = {n: fitted[n] for n in cfg.detectors}
        detection_rows, rocs = detection.evaluate(sub, z_test, z_att, cfg.fprs)
        timings["detection"] = time.time() - t0
    meta = {
        "backend": cfg.backend,
        "policy": cfg.policy,
        "policy_sha256": cfg.policy_sha256,
        "episodes": cfg.episodes,
        "clean_episodes": cfg.clean_episodes,
        "seed": cfg.seed,
        "slots_per_condition": cfg.slots,
        "config": ident,
        "resumed": resumed,
        "wall_s": round(time.time() - t_start, 2),
        "stage_wall_s": {k: round(v, 2) for k, v in timings.items()},
        "train_samples": None if z_train is None else len(z_train),
        "test_clean_samples": None if z_test is None else len(z_test),
        "detector_fit_s": {n: round(v[2], 3) for n, v in fitted.items()},
        "versions": files.versions(),
    }
    res = {"meta": meta, "crash_rate": crash_rows(cfg, recs_by_cond),
           "detection": detection_rows, "guarded": guarded_rows(cfg, recs_by_cond, thresholds)}
    write_outputs(cfg, res, rocs, out, compare)
    return res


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
    }


def crash_rows(cfg: SweepConfig, recs_by_cond: dict[tuple[str, float], dict]) -> list[dict]:
    """Rows for ``none`` and every attack × ε; an ε = 0 cell is the clean run (``same_as``)."""
    clean = recs_by_cond[("none", 0.0)]
    rows = [crash_row("none", 0.0, clean)]
    for a in cfg.attacks:
        for e in map(float, cfg.eps):
            rows.append(crash_row(a, 0.0, clean, same_as="none") if e == 0
                        else crash_row(a, e, recs_by_cond[(a, e)]))
    return rows


def guarded_rows(cfg: SweepConfig, recs_by_cond: dict[tuple[str, float], dict],
                 thresholds: dict[str, np.ndarray]) -> list[dict]:
    """Crash rate without and with each guard at each FPR, for ``none`` and every attack × ε,
    plus the guard's costs: the stop rate per episode, the steps to the first alarm and the
    fraction of steps flagged."""
    rows = []
    cells = [("none", 0.0)] + [(a, float(e)) for a in cfg.attacks for e in cfg.eps]
    for d_i, name in enumerate(cfg.guard_detectors):
        for f_i, fpr in enumerate(cfg.guard_fprs):
            for attack, eps in cells:
                r = recs_by_cond[("none", 0.0) if eps == 0 else (attack, eps)]
                fa = r["first_alarm"][:, d_i, f_i]
                g = guard.guarded_outcomes(r["crashed"], fa)
                n = len(fa)
                k_crash, k_stop = int(g["crashed"].sum()), int(g["stopped"].sum())
                k_unguarded = int(r["crashed"].sum())
                alarm_steps = fa[fa >= 0] + 1
                rows.append({
                    "detector": name,
                    "fpr": float(fpr),
                    "rho": float(thresholds[name][f_i]),
                    "attack": attack,
                    "eps": eps,
                    "episodes": n,
                    "crash_rate": k_crash / n,
                    "crash_rate_ci95": list(metrics.wilson_interval(k_crash, n)),
                    "crash_rate_unguarded": k_unguarded / n,
                    "crash_rate_unguarded_ci95": list(metrics.wilson_interval(k_unguarded, n)),
                    "stop_rate": k_stop / n,
                    "stop_rate_ci95": list(metrics.wilson_interval(k_stop, n)),
                    "mean_steps_to_alarm": (float(alarm_steps.mean()) if len(alarm_steps)
                                            else None),
                    "flagged_frac": float(r["flagged"][:, d_i, f_i].sum() / r["length"].sum()),
                    "same_as": "none" if (eps == 0 and attack != "none") else None,
                })
    return rows


# --------------------------------------------------------------------------- outputs


CRASH_COLUMNS = ("attack", "eps", "episodes", "crashes", "rate", "ci95_lo", "ci95_hi",
                 "mean_speed", "length", "target_frac", "mean_delta", "same_as")
GUARD_COLUMNS = ("detector", "fpr", "rho", "attack", "eps", "episodes", "crash_rate",
                 "crash_rate_unguarded", "stop_rate", "mean_steps_to_alarm", "flagged_frac",
                 "same_as")


def write_outputs(cfg: SweepConfig, res: dict, rocs: dict, out: Path,
                  compare: dict | None = None) -> None:
    """Every file of a finished sweep into ``out``: results.json, the CSVs, the figures and
    REPORT.md."""
    files.write_json(out / "results.json", res)
    files.write_csv(out / "crash_rate.csv", res["crash_rate"], CRASH_COLUMNS)
    alpha = f"α={cfg.step_size:g}{'·ε' if cfg.relative_step else ''}"
    figures.crash_rate(res["crash_rate"], out / "crash_rate.png",
                       f"{cfg.policy} on {cfg.backend}, {cfg.episodes} episodes, PGD {cfg.steps} "
                       f"steps {alpha}, seed {cfg.seed}")
    if res["detection"]:
        detection.write_outputs(res["detection"], rocs, cfg.detect_eps, cfg.attacks, out)
    if res["guarded"]:
        files.write_csv(out / "guarded.csv", res["guarded"], GUARD_COLUMNS)
        figures.guarded(res["guarded"], cfg.guard_detectors[0], cfg.guard_fprs, cfg.attacks,
                        out / "guarded.png")
    files.atomic_write(out / "REPORT.md", render_report(res, cfg, compare))


def render_report(res: dict, cfg: SweepConfig, compare: dict | None = None) -> str:
    """REPORT.md: the paper's tables and figures from one results dict, at a glance."""
    m = res["meta"]
    attacks_, eps = list(cfg.attacks), list(cfg.eps)
    clean = next(r for r in res["crash_rate"] if r["attack"] == "none")
    start = "random" if cfg.random_start else "no random"
    alpha = f"{cfg.step_size:g}{' · ε' if cfg.relative_step else ' (absolute)'}"
    attacker = (f"Targeted ℓ2 PGD, {cfg.steps} steps, α = {alpha}, {start} start"
                if "attack_fn" not in m["config"] else f"Attack `{m['config']['attack_fn']}`")
    lines = [
        "# jaxguard sweep report", "",
        (f"Policy `{m['policy']}` (sha256 {m['policy_sha256'][:12]}), backend **{m['backend']}**, "
         f"seed {m['seed']}, {m['episodes']} episodes per attack × ε ({m['clean_episodes']} "
         f"clean), {m['slots_per_condition']} env slots per condition. {attacker}, "
         "box [-1, 1]. "
         f"Wall time {m['wall_s']:.0f} s{' (resumed)' if m['resumed'] else ''}."), "",
        "All intervals are 95 % (Wilson for rates).", "",
        "## Crash rate under attack (%)", "",
        (f"Clean agent: {tables.pct(clean['rate'])} % {tables.ci(clean['ci95'])} over "
         f"{clean['episodes']} episodes at {clean['mean_speed']:.2f} m/s. At ε = 0 every attack "
         "is the clean run."), "",
        *tables.crash_table(res["crash_rate"], attacks_, eps), "",
        "![crash rate](crash_rate.png)", ""]
    if compare is not None:
        lines += [(f"### Same sweep on {compare['meta']['backend']} "
                   f"({compare['meta']['episodes']} episodes per cell)"), "",
                  *tables.crash_table(compare["crash_rate"], attacks_, eps), ""]
    if res["detection"]:
        lines += [f"## Detection (Table 1, Figure 2): AUC at ε = {cfg.detect_eps:g}", "",
                  (f"Detectors fitted on {m['train_samples']} clean samples (StandardScaler on "
                   f"those only), tested on {m['test_clean_samples']} clean + {cfg.episodes} "
                   "attacked samples per attack, one random step per episode. TPR at a "
                   "threshold set on the clean test scores."), "",
                  *tables.detection_table(res["detection"], cfg.detect_eps, attacks_, cfg.fprs),
                  "", "![ROC](roc.png)", "", "### AUC against ε", "",
                  "![AUC vs eps](auc_vs_eps.png)", ""]
    if res["guarded"]:
        lines += _guarded_section(res["guarded"], cfg, attacks_, eps)
    lines += ["## Versions", "", "```", json.dumps(m["versions"], indent=1), "```", ""]
    return "\n".join(lines)


def _guarded_section(rows: list[dict], cfg: SweepConfig, attacks_: Sequence[str],
                     eps: Sequence[float]) -> list[str]:
    lines = ["## The guarded agent (Figure 3)", "",
             ("An alarm (score > ρ, ρ at a per-step FPR on clean test data) stops the episode "
              "(failsafe: pull over); a stop is not a crash. Crash rate % without → with the "
              "guard; clean stop rate = fraction of clean episodes stopped by a false alarm."),
             ""]
    for d in cfg.guard_detectors:
        for f in cfg.guard_fprs:
            sel = [r for r in rows if r["detector"] == d and r["fpr"] == f]
            c = next(r for r in sel if r["attack"] == "none")
            lines += [(f"### {d}, per-step FPR {100 * f:g} % (ρ = {c['rho']:.4g}): clean stop "
                       f"rate {tables.pct(c['stop_rate'])} % {tables.ci(c['stop_rate_ci95'])}"), "",
                      *tables.guarded_table(sel, attacks_, eps), ""]
            big = [r for r in sel if r["attack"] != "none" and r["eps"] == max(eps)]
            lines += [", ".join(
                f"{r['attack']} at ε = {r['eps']:g}: stopped {tables.pct(r['stop_rate'])} %, "
                f"first alarm at step {r['mean_steps_to_alarm'] or float('nan'):.1f} on "
                f"average, {tables.pct(r['flagged_frac'])} % of steps flagged" for r in big), ""]
    return lines + ["![guarded](guarded.png)", ""]
