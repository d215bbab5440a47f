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
   the guarded outcome at every threshold follows exactly (SPEC §4b). The clean rerun uses the
   same seeds and slots as stage A, so it is the same episodes.

A condition's episodes depend only on its seeds and slots, never on the group it runs in, so the
grouping (chosen for resumability) does not change any number.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxguard import metrics, results
from jaxguard.campaign import Condition, PGDConfig, default_slots, run_conditions

PAPER_EPS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
PAPER_ATTACKS = ("brake", "speed", "lane_change")


class ConfigMismatch(ValueError):
    """The output folder holds a run of another configuration."""


@dataclass(frozen=True)
class SweepConfig:
    policy: str = "shipped"
    policy_sha256: str = ""
    backend: str = "envpool"
    episodes: int = 1000
    clean_episodes: int = 1500
    eps: tuple[float, ...] = PAPER_EPS
    attacks: tuple[str, ...] = PAPER_ATTACKS
    steps: int = 20
    step_size: float = 0.1
    relative_step: bool = False
    random_start: bool = True
    seed: int = 0
    slots: int = 0  # per condition; 0: default_slots
    detectors: tuple[str, ...] = ()
    train_samples: int = 500
    detect_eps: float = 3.0
    fprs: tuple[float, ...] = (0.01, 0.05, 0.1)
    guard_detectors: tuple[str, ...] = ()
    guard_fprs: tuple[float, ...] = (0.001, 0.01, 0.1)
    workers: int | None = field(default=None, compare=False)

    @property
    def pgd(self) -> PGDConfig:
        return PGDConfig(steps=self.steps, step_size=self.step_size,
                         relative_step=self.relative_step, random_start=self.random_start)

    @property
    def needs_clean_stage(self) -> bool:
        return bool(self.detectors or self.guard_detectors)

    def conditions(self, attack: str) -> list[Condition]:
        return [Condition(attack, float(e)) for e in self.eps if float(e) > 0]

    def identity(self) -> dict:
        """What the results depend on (workers and progress bars do not)."""
        d = dataclasses.asdict(self)
        d.pop("workers")
        return json.loads(json.dumps(d))

    def resolved(self) -> SweepConfig:
        if self.slots:
            return self
        n_cond = 1 + len(self.attacks) * sum(float(e) > 0 for e in self.eps)
        return dataclasses.replace(self, slots=default_slots(
            self.backend, n_cond, max(self.episodes, self.clean_episodes)))


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --------------------------------------------------------------------------- caching


def _save_records(path: Path, recs: list[dict], extra: dict | None = None) -> None:
    arrays = {f"{i}/{k}": v for i, r in enumerate(recs) for k, v in r.items()}
    for k, v in (extra or {}).items():
        arrays[f"extra/{k}"] = np.asarray(v)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _load_records(path: Path) -> tuple[list[dict], dict]:
    recs: dict[int, dict] = {}
    extra = {}
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            head, key = name.split("/", 1)
            if head == "extra":
                extra[key] = z[name]
            else:
                recs.setdefault(int(head), {})[key] = z[name]
    return [recs[i] for i in sorted(recs)], extra


def prepare_folder(out: Path, cfg: SweepConfig) -> bool:
    """Create ``out`` or check it belongs to ``cfg``; True when it already holds this run."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "config.json"
    ident = cfg.identity()
    if path.exists():
        old = json.loads(path.read_text())
        if old != ident:
            diff = {k: (old.get(k), v) for k, v in ident.items() if old.get(k) != v}
            raise ConfigMismatch(
                f"{str(out)!r} holds a sweep with another configuration (old, new): {diff}. "
                "Use another --out, or delete the folder to start afresh.")
        return True
    results.write_json(path, ident)
    return False


# --------------------------------------------------------------------------- stages


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_protocol(cfg: SweepConfig, policy, out: Path, *, progress: bool = True,
                 compare: dict | None = None) -> dict:
    """Run (or resume) every stage and write results.json, CSVs, figures and REPORT.md."""
    from jaxguard import detection, detectors, guard

    cfg = cfg.resolved()
    resumed = prepare_folder(out, cfg)
    cache = out / "cache"
    t_start = time.time()
    timings: dict[str, float] = {}
    common = {"backend": cfg.backend, "slots": cfg.slots, "seed": cfg.seed, "pgd": cfg.pgd,
              "workers": cfg.workers, "progress": progress}
    if resumed:
        _log(f"resuming {out}: finished stages are read from {cache}")

    fitted, thresholds, z_train, z_test = {}, {}, None, None
    if cfg.needs_clean_stage:
        path = cache / "clean.npz"
        if path.exists():
            (clean_a,), _ = _load_records(path)
        else:
            t0 = time.time()
            _log(f"stage A: {cfg.clean_episodes} clean episodes ({cfg.slots} slots)")
            (clean_a,) = run_conditions(policy, [Condition("none", 0.0)], cfg.clean_episodes,
                                        keep_hidden=True, **common)
            _save_records(path, [clean_a])
            timings["clean"] = time.time() - t0
        t0 = time.time()
        z_train, z_test = detection.split_clean(clean_a["z_sample"], cfg.train_samples, cfg.seed)
        names = list(dict.fromkeys((*cfg.detectors, *cfg.guard_detectors)))
        fitted = detection.fit_detectors(names, z_train, cfg.seed)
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
            recs, _ = _load_records(path)
        else:
            t0 = time.time()
            n = cfg.clean_episodes if gname == "none" else cfg.episodes
            _log(f"stage B: {gname}: {len(conds)} condition(s) x {n} episodes")
            recs = run_conditions(policy, conds, n, keep_hidden=bool(cfg.detectors) and
                                  gname != "none", monitors=monitors or None, **common)
            _save_records(path, recs)
            timings[f"group_{gname}"] = time.time() - t0
        for c, r in zip(conds, recs):
            recs_by_cond[(c.attack, c.eps)] = r

    crash_rows = results.crash_table(
        [Condition(*k) for k in recs_by_cond], list(recs_by_cond.values()), list(cfg.attacks),
        list(cfg.eps))
    detection_rows, rocs = [], {}
    if cfg.detectors:
        t0 = time.time()
        z_att = {k: r["z_sample"] for k, r in recs_by_cond.items() if k[0] != "none"}
        sub = {n: fitted[n] for n in cfg.detectors}
        detection_rows, rocs = detection.evaluate(sub, z_test, z_att, cfg.fprs)
        timings["detection"] = time.time() - t0
    guarded_rows = guarded_table(cfg, recs_by_cond, thresholds)
    meta = {
        "backend": cfg.backend,
        "policy": cfg.policy,
        "policy_sha256": cfg.policy_sha256,
        "episodes": cfg.episodes,
        "clean_episodes": cfg.clean_episodes,
        "seed": cfg.seed,
        "slots_per_condition": cfg.slots,
        "config": cfg.identity(),
        "resumed": resumed,
        "wall_s": round(time.time() - t_start, 2),
        "stage_wall_s": {k: round(v, 2) for k, v in timings.items()},
        "train_samples": None if z_train is None else len(z_train),
        "test_clean_samples": None if z_test is None else len(z_test),
        "detector_fit_s": {n: round(v[2], 3) for n, v in fitted.items()},
        "versions": results.versions(),
    }
    res = {"meta": meta, "crash_rate": crash_rows, "detection": detection_rows,
           "guarded": guarded_rows}
    write_outputs(cfg, res, rocs, out, compare)
    return res


def guarded_table(cfg: SweepConfig, recs_by_cond, thresholds) -> list[dict]:
    """Crash rate without and with each guard at each FPR, for every attack × ε, plus the
    costs: clean stop rate per episode, steps to the first alarm, fraction of steps flagged."""
    from jaxguard import guard

    rows = []
    for d_i, name in enumerate(cfg.guard_detectors):
        for f_i, fpr in enumerate(cfg.guard_fprs):
            cells = [("none", 0.0)] + [(a, float(e)) for a in cfg.attacks for e in cfg.eps]
            for attack, eps in cells:
                key = ("none", 0.0) if eps == 0 else (attack, eps)
                r = recs_by_cond[key]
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


GUARD_COLUMNS = ("detector", "fpr", "rho", "attack", "eps", "episodes", "crash_rate",
                 "crash_rate_unguarded", "stop_rate", "mean_steps_to_alarm", "flagged_frac",
                 "same_as")


def write_outputs(cfg: SweepConfig, res: dict, rocs: dict, out: Path,
                  compare: dict | None = None) -> None:
    from jaxguard import detection

    results.write_json(out / "results.json", res)
    results.atomic_write(out / "crash_rate.csv",
                         results.to_csv(res["crash_rate"], results.CRASH_COLUMNS))
    alpha = f"α={cfg.step_size:g}{'·ε' if cfg.relative_step else ''}"
    title = (f"{cfg.policy} on {cfg.backend}, {cfg.episodes} episodes, PGD {cfg.steps} steps "
             f"{alpha}, seed {cfg.seed}")
    results.plot_crash_rate(res["crash_rate"], out / "crash_rate.png", title)
    if res["detection"]:
        flat = [{**{k: v for k, v in r.items() if k != "tpr_at_fpr"},
                 **{f"tpr_at_fpr_{k}": v for k, v in r["tpr_at_fpr"].items()}}
                for r in res["detection"]]
        results.atomic_write(out / "detection.csv", results.to_csv(flat, list(flat[0])))
        table = detection.auc_table_markdown(res["detection"], cfg.detect_eps, cfg.attacks)
        results.atomic_write(out / "auc_table.md", table + "\n")
        results.atomic_write(out / "auc_table.csv", results.to_csv(
            [{"detector": d, **{a: next((r["auc"] for r in res["detection"] if r["detector"] == d
                                         and r["attack"] == a and r["eps"] == cfg.detect_eps),
                                        None) for a in cfg.attacks}}
             for d in cfg.detectors], ("detector", *cfg.attacks)))
        detection.plot_roc(rocs, cfg.detect_eps, cfg.attacks, out / "roc.png")
        detection.plot_auc_vs_eps(res["detection"], cfg.attacks, out / "auc_vs_eps.png")
    if res["guarded"]:
        results.atomic_write(out / "guarded.csv", results.to_csv(res["guarded"], GUARD_COLUMNS))
        plot_guarded(res, cfg, out / "guarded.png")
    from jaxguard import report

    results.atomic_write(out / "REPORT.md", report.render(res, cfg, out, compare))


def plot_guarded(res: dict, cfg: SweepConfig, path: Path) -> None:
    """Figure 3: crash rate against ε without (solid) and with the guard (dashed), per attack,
    for the first guard detector at each guard FPR (panels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = cfg.guard_detectors[0]
    fprs = list(cfg.guard_fprs)
    fig, axes = plt.subplots(1, len(fprs), figsize=(4.4 * len(fprs), 3.8), squeeze=False,
                             sharey=True)
    for ax, fpr in zip(axes[0], fprs):
        for attack in cfg.attacks:
            sel = sorted((r for r in res["guarded"] if r["detector"] == name and r["fpr"] == fpr
                          and r["attack"] == attack), key=lambda r: r["eps"])
            e = [r["eps"] for r in sel]
            (line,) = ax.plot(e, [r["crash_rate_unguarded"] for r in sel], marker="o",
                              label=f"{attack}")
            ax.plot(e, [r["crash_rate"] for r in sel], ls="--", marker="x",
                    color=line.get_color(), label=f"{attack} + {name}")
        clean = next(r for r in res["guarded"] if r["detector"] == name and r["fpr"] == fpr
                     and r["attack"] == "none")
        ax.set_title(f"{name}, FPR {100 * fpr:g} % per step: clean stop rate "
                     f"{100 * clean['stop_rate']:.0f} %", fontsize=8)
        ax.set_xlabel("ε")
        ax.set_ylim(-0.02, 1.02)
    axes[0][0].set_ylabel("crash rate")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    results.save_figure(fig, path)
