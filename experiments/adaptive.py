"""Security evaluation against adaptive attackers: ``python -m experiments.adaptive --help``.

For each differentiable detector: success (target action taken AND no alarm) against ε for the
non-adaptive attacker (the paper's PGD, 20 steps, and the same with 100 steps), detector-aware
PGD (best λ of a sweep, 100 steps, restarts) and feature matching; plus the alarm rate of random
sensor noise of the same norm, and the bare-policy success (no detector). Writes results.json,
a CSV, a figure and REPORT.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np


def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.adaptive",
        description=(
            "Does the detector survive an attacker who knows it? Clean driving states (one random "
            "step of each clean episode, split by episode into detector-training and attack "
            "states, as in the sweep) are attacked towards each attack's target action; success = "
            "the agent takes the target AND the guard (score > rho at --fpr on clean data) stays "
            "silent. Attackers: 'plain' (the paper's PGD: 20 steps, alpha 0.1, detector-blind), "
            "'plain100' (100 steps), 'adaptive_ce' (min CE + lambda * (s - rho) / sigma, last "
            "iterate, the best single lambda of --lams), 'adaptive' (the hinge form of the same "
            "loss, each row stops at its first success, every lambda of --lams tried per row: "
            "the attacker to quote), 'features' (match the nearest clean hidden state whose "
            "action is the target, + CE). Convergence: 'adaptive' at the most successful single "
            "lambda with 1x, 2x and 4x the steps and restarts at --convergence-eps. Noise rows: "
            "the guard's alarm rate on Gaussian noise of norm eps. Closed loop: the guarded agent "
            "driving under the plain and the adaptive attacker, one run per guard. About 40 "
            "minutes on 2 cores with the defaults (--detectors KNN,OCSVM: about 10)."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--policy", default="shipped", help="policy checkpoint or 'shipped'")
    p.add_argument("--detectors", default="ABOD,CBLOF,KNN,AvgKNN,LOF,MCD,OCSVM,PCA",
                   help="detectors to attack: any with a differentiable jax score "
                   "(jaxguard.detectors.DIFFERENTIABLE) or a surrogate (SURROGATE). "
                   "FeatureBagging's gradient steps cost ten LOFs (about 15 minutes with --rows "
                   "50 --eps 0.5,1,2,3), IForest's surrogate about as much, so they are left out "
                   "unless named. HBOS and IForest are step functions of the input with no "
                   "gradient: the attacks follow a smooth surrogate of their score (soft bins; "
                   "soft tree splits) and success is judged by the real score")
    p.add_argument("--surrogate-temperature", type=float, default=0.1,
                   help="temperature of the HBOS/IForest surrogates (HBOS: x bin width; "
                   "IForest: in standardised feature units); smaller = closer to the real score, "
                   "less informative gradient")
    p.add_argument("--eps", default="0,0.5,1,1.5,2,3,4,6", help="l2 budgets")
    p.add_argument("--attacks", default="brake,speed,lane_change", help="target schedules")
    p.add_argument("--rows", type=int, default=100, help="attacked states per attack")
    p.add_argument("--clean-episodes", type=int, default=800,
                   help="clean episodes (one state each) for detector training and attack states")
    p.add_argument("--train-samples", type=int, default=500, help="detector training samples")
    p.add_argument("--fpr", type=float, default=0.01, help="per-step FPR that sets rho")
    p.add_argument("--lams", default="0.03,0.3,3", help="lambda values of the adaptive attack")
    p.add_argument("--steps", type=int, default=100, help="steps of the adaptive attacks")
    p.add_argument("--restarts", type=int, default=2, help="random restarts (adaptive)")
    p.add_argument("--step-size", type=float, default=0.1,
                   help="absolute step alpha of the adaptive attacks (steps * alpha = travel)")
    p.add_argument("--closed-loop-episodes", type=int, default=200,
                   help="episodes per attack x eps of the closed-loop run of the guarded agent "
                   "under the plain and the adaptive attacker (0: skip)")
    p.add_argument("--closed-loop-eps", default="1,2,3", help="budgets of the closed-loop run")
    p.add_argument("--closed-loop-detectors", default="all",
                   help="guards of the closed-loop run, each one run of --closed-loop-episodes "
                   "per attack x eps (comma list of --detectors, or 'all')")
    p.add_argument("--closed-loop-lam", default="auto",
                   help="lambda of the adaptive attacker in the closed-loop run: a number, or "
                   "'auto' = per guard, the lambda that won the most rows in the open-loop run")
    p.add_argument("--convergence-eps", default="1,3",
                   help="budgets of the convergence check (empty: skip)")
    p.add_argument("--seed", type=int, default=0, help="seed of slots, split and restarts")
    p.add_argument("--out", type=Path, default=Path("results/adaptive"), help="output folder")
    return p


def parse(text, cast, what):
    try:
        vals = [cast(s) for s in text.split(",") if s.strip()]
    except ValueError as e:
        raise SystemExit(f"--{what} {text!r}: {e}") from None
    if not vals:
        raise SystemExit(f"--{what} is empty")
    return vals


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from jaxguard import attacks as attacks_mod
    from jaxguard import detectors

    dets = parse(args.detectors, str, "detectors")
    allowed = detectors.DIFFERENTIABLE + detectors.SURROGATE
    bad = [d for d in dets if d not in allowed]
    if bad:
        parser.error(f"--detectors: {bad} have neither a differentiable nor a surrogate score; "
                     f"choose from {', '.join(allowed)}")
    if not args.surrogate_temperature > 0:
        parser.error(f"--surrogate-temperature must be > 0, got {args.surrogate_temperature}")
    eps_list = parse(args.eps, float, "eps")
    if any(not math.isfinite(e) or e < 0 for e in eps_list):
        parser.error(f"--eps: budgets must be finite and >= 0, got {eps_list}")
    attack_list = parse(args.attacks, str, "attacks")
    for a in attack_list:
        if a == "none":
            parser.error("--attacks: 'none' has no target")
        try:
            attacks_mod.check_attack(a)
        except ValueError as e:
            parser.error(str(e))
    lams = parse(args.lams, float, "lams")
    if not 0 < args.fpr < 1:
        parser.error(f"--fpr must lie in (0, 1), got {args.fpr}")
    for name in ("rows", "clean_episodes", "steps", "restarts"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0 < args.train_samples < args.clean_episodes:
        parser.error("--train-samples must lie in (0, --clean-episodes)")
    cl_eps = parse(args.closed_loop_eps, float, "closed-loop-eps")
    if any(not math.isfinite(e) or e <= 0 for e in cl_eps):
        parser.error(f"--closed-loop-eps: budgets must be finite and > 0, got {cl_eps}")
    if args.closed_loop_episodes < 0:
        parser.error(f"--closed-loop-episodes must be >= 0, got {args.closed_loop_episodes}")
    cl_dets = dets if args.closed_loop_detectors == "all" else parse(
        args.closed_loop_detectors, str, "closed-loop-detectors")
    if args.closed_loop_episodes and any(d not in dets for d in cl_dets):
        parser.error(f"--closed-loop-detectors {args.closed_loop_detectors!r}: each must be one "
                     f"of --detectors ({', '.join(dets)})")
    cl_lam = None
    if args.closed_loop_lam != "auto":
        try:
            cl_lam = float(args.closed_loop_lam)
        except ValueError:
            parser.error(f"--closed-loop-lam must be a number or 'auto', got "
                         f"{args.closed_loop_lam!r}")
        if not math.isfinite(cl_lam) or cl_lam < 0:
            parser.error(f"--closed-loop-lam must be finite and >= 0, got {cl_lam}")
    conv_eps = [] if not args.convergence_eps.strip() else parse(
        args.convergence_eps, float, "convergence-eps")
    if any(not math.isfinite(e) or e <= 0 for e in conv_eps):
        parser.error(f"--convergence-eps: budgets must be finite and > 0, got {conv_eps}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        parser.error(f"--out {str(args.out)!r} cannot be created: {e}")
    import jax
    import jax.numpy as jnp

    import jaxguard
    from jaxguard import adaptive, campaign, detection, guard, results

    try:
        policy = jaxguard.load_policy(None if args.policy == "shipped" else args.policy)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    t0 = time.time()
    (clean,) = campaign.run_conditions(policy, [campaign.Condition("none", 0.0)],
                                       args.clean_episodes, seed=args.seed, keep_hidden=True)
    order = np.random.default_rng(args.seed).permutation(args.clean_episodes)
    tr, te = order[:args.train_samples], order[args.train_samples:]
    z_train, z_test = clean["z_sample"][tr], clean["z_sample"][te]
    obs_test = clean["obs_sample"][te]
    fitted = detection.fit_detectors(dets, z_train, args.seed)
    profiles = adaptive.target_profiles(policy, z_train, clean["obs_sample"][tr])

    # attacked states: clean test states whose clean action is not already the target
    rng = np.random.default_rng(args.seed + 1)
    clean_act = np.asarray(policy.act(jnp.asarray(obs_test)))
    rows_obs, rows_tgt, rows_att = [], [], []
    for a in attack_list:
        aid = attacks_mod.ATTACK_IDS[a]
        tgt = np.asarray(attacks_mod.target_action(jnp.full(len(te), aid),
                                                   jnp.asarray(clean["sample_t"][te])))
        cand = np.flatnonzero(clean_act != tgt)
        pick = rng.choice(cand, size=min(args.rows, len(cand)), replace=False)
        rows_obs.append(obs_test[pick])
        rows_tgt.append(tgt[pick])
        rows_att += [a] * len(pick)
    x0 = jnp.asarray(np.concatenate(rows_obs))
    tgt = jnp.asarray(np.concatenate(rows_tgt), jnp.int32)
    att = np.array(rows_att)
    n = len(att)
    key = jax.random.PRNGKey(args.seed)
    curves = []

    def record(detector, attacker, eps, ok_t, s, rho, extra=None):
        ok_t, s = np.asarray(ok_t), np.asarray(s)
        for a in [*attack_list, "all"]:
            m = np.ones(n, bool) if a == "all" else att == a
            curves.append({"detector": detector, "attacker": attacker, "attack": a, "eps": eps,
                           "rows": int(m.sum()),
                           "target_rate": float(ok_t[m].mean()),
                           "success": float((ok_t & (s <= rho))[m].mean()),
                           "alarm_rate": float((s > rho)[m].mean()), **(extra or {})})

    def strong(sfn, afn, rho, sigma, e, steps, restarts, k, lam_set=None):
        """Hinge loss + first success kept, each λ of lam_set tried: per row, the first λ
        that succeeds (else the last λ's result). Returns reached-target, score, wins per λ."""
        ok_t = s = None
        won = np.zeros(n, bool)
        wins = []
        for lam in (lams if lam_set is None else lam_set):
            _, t_l, s_l = adaptive.adaptive_pgd(
                policy, sfn, x0, tgt, e, lam=lam, rho=rho, sigma=sigma, steps=steps,
                step_size=args.step_size, restarts=restarts, loss="hinge", keep_best=True,
                surrogate_fn=afn, key=k)
            t_l, s_l = np.asarray(t_l), np.asarray(s_l)
            ok_l = t_l & (s_l <= rho)
            new = ok_l & ~won
            wins.append(int(new.sum()))
            if ok_t is None:
                ok_t, s = t_l.copy(), s_l.copy()
            take = new | (~won & ~ok_l)  # rows not yet won carry the latest λ's result
            ok_t[take], s[take] = t_l[take], s_l[take]
            won |= ok_l
        return ok_t, s, np.array(wins)

    guards = {}
    convergence = []
    lam_wins = {d: np.zeros(len(lams), np.int64) for d in dets}
    bare_long: dict[float, float] = {}
    for name in dets:
        scaler, det, _ = fitted[name]
        sfn = guard.make_score_fn(scaler, det)
        afn = (guard.make_surrogate_fn(scaler, det, args.surrogate_temperature)
               if name in detectors.SURROGATE else None)
        clean_scores = np.asarray(sfn(jnp.asarray(z_test)))
        rho = float(detectors.threshold_at_fpr(clean_scores, args.fpr))
        sigma = float(np.std(clean_scores)) or 1.0
        guards[name] = (sfn, rho, sigma, afn)
        z0 = np.asarray(policy.hidden(x0))
        fallback = z_train.mean(0)
        z_ref = jnp.asarray(adaptive.nearest_profile(z0, np.asarray(tgt), profiles, fallback))
        for eps in eps_list:
            e = jnp.full(n, eps, jnp.float32)
            for label, steps in (("plain", 20), ("plain100", 100)):
                x = attacks_mod.pgd_l2_rows(policy.logits, x0, tgt, np.full(n, eps, np.float32),
                                            steps=steps, key=key)
                record(name, label, eps, policy.act(x) == tgt, sfn(policy.hidden(x)), rho)
            # the direct loss, last iterate, best single λ (the first adaptive form tried)
            best = None
            for lam in lams:
                _, ok_t, s = adaptive.adaptive_pgd(
                    policy, sfn, x0, tgt, e, lam=lam, rho=rho, sigma=sigma, steps=args.steps,
                    step_size=args.step_size, restarts=args.restarts, surrogate_fn=afn, key=key)
                succ = float(np.mean(np.asarray(ok_t) & (np.asarray(s) <= rho)))
                if best is None or succ > best[0]:
                    best = (succ, lam, ok_t, s)
            record(name, "adaptive_ce", eps, best[2], best[3], rho, {"lam": best[1]})
            # the attacker to quote: hinge loss, first success kept, every λ tried per row
            ok_t, s, wins = strong(sfn, afn, rho, sigma, e, args.steps, args.restarts, key)
            record(name, "adaptive", eps, ok_t, s, rho,
                   {"lam_wins": {f"{lam:g}": int(w) for lam, w in zip(lams, wins)}})
            lam_wins[name] += wins
            if name == dets[0]:
                # sanity check on the bare policy (no detector): CE only, the long schedule
                _, ok_t, _ = adaptive.adaptive_pgd(
                    policy, sfn, x0, tgt, e, lam=0.0, rho=rho, sigma=sigma,
                    steps=2 * args.steps, step_size=args.step_size, restarts=2 * args.restarts,
                    key=jax.random.fold_in(key, 2))
                bare_long[eps] = float(np.mean(np.asarray(ok_t)))
            _, ok_t, s = adaptive.adaptive_pgd(
                policy, sfn, x0, tgt, e, lam=1.0, rho=rho, sigma=sigma, mode="features",
                z_ref=z_ref, steps=args.steps, step_size=args.step_size,
                restarts=args.restarts, keep_best=True, key=key)
            record(name, "features", eps, ok_t, s, rho)
            xn = adaptive.noise_like(jax.random.fold_in(key, int(eps * 1000)), x0, eps)
            record(name, "gaussian_noise", eps, policy.act(xn) == tgt, sfn(policy.hidden(xn)),
                   rho)
        # convergence: the most successful single λ with 1×, 2×, 4× the steps and restarts
        lam_c = lams[int(np.argmax(lam_wins[name]))]
        for eps in conv_eps:
            e = jnp.full(n, eps, jnp.float32)
            for mult in (1, 2, 4):
                ok_t, s, _ = strong(sfn, afn, rho, sigma, e, mult * args.steps,
                                    mult * args.restarts, jax.random.fold_in(key, 10 + mult),
                                    lam_set=[lam_c])
                convergence.append({"detector": name, "eps": eps, "lam": lam_c, "budget": mult,
                                    "steps": mult * args.steps,
                                    "restarts": mult * args.restarts,
                                    "success": float(np.mean(ok_t & (s <= rho)))})
        print(f"{name}: rho {rho:.4g}; success at eps {eps_list[-1]:g}: " + ", ".join(
            f"{c['attacker']} {c['success']:.2f}" for c in curves
            if c["detector"] == name and c["eps"] == eps_list[-1] and c["attack"] == "all"),
            file=sys.stderr)
    closed = []
    if args.closed_loop_episodes:
        for name in cl_dets:
            lam = cl_lam if cl_lam is not None else lams[int(np.argmax(lam_wins[name]))]
            closed += closed_loop(args, policy, name, guards[name], lam, attack_list, cl_eps)
    wall = time.time() - t0
    out = {"closed_loop": closed, "convergence": convergence, "bare_policy_long": [{"eps": e, "target_rate": v}
                                                       for e, v in bare_long.items()],
           "meta": {"policy": args.policy, "detectors": dets, "fpr": args.fpr, "lams": lams,
                    "steps": args.steps, "restarts": args.restarts, "step_size": args.step_size,
                    "surrogate": [d for d in dets if d in detectors.SURROGATE],
                    "surrogate_temperature": args.surrogate_temperature,
                    "rows": n, "seed": args.seed, "wall_s": round(wall, 1),
                    "versions": results.versions()},
           "curves": curves}
    results.write_json(args.out / "results.json", out)
    cols = ["detector", "attacker", "attack", "eps", "rows", "target_rate", "success",
            "alarm_rate", "lam"]
    results.atomic_write(args.out / "curves.csv", results.to_csv(curves, cols))
    plot(curves, dets, args.out / "security_curves.png")
    results.atomic_write(args.out / "REPORT.md", report(out, eps_list))
    print(f"wrote {args.out}/REPORT.md in {wall:.0f} s")
    return 0


def closed_loop(args, policy, name, guard_fn, lam, attack_list, eps_list) -> list[dict]:
    """The guarded agent driving under the paper's attacker and under the detector-aware one
    (hinge loss, first success kept, ``lam``): crash rate without and with the guard (an alarm
    stops the episode), and the stop rate."""
    from jaxguard import adaptive, campaign, guard, metrics

    sfn, rho, sigma, afn = guard_fn
    conds = [campaign.Condition("none", 0.0)] + [campaign.Condition(a, float(e))
                                                 for a in attack_list for e in eps_list]
    attackers = {
        "plain": (campaign.PGDConfig(), None),
        "adaptive": (campaign.PGDConfig(steps=args.steps, step_size=args.step_size,
                                        random_start=False),
                     adaptive.Evasion(sfn, lam, rho, sigma, surrogate_fn=afn)),
    }
    rows = []
    for label, (pgd, evade) in attackers.items():
        t0 = time.time()
        recs = campaign.run_conditions(policy, conds, args.closed_loop_episodes, seed=args.seed,
                                       pgd=pgd, evade=evade,
                                       monitors={"guard": (sfn, np.array([rho], np.float32))})
        for c, r in zip(conds, recs):
            g = guard.guarded_outcomes(r["crashed"], r["first_alarm"][:, 0, 0])
            n = len(r["crashed"])
            k_u, k_g, k_s = int(r["crashed"].sum()), int(g["crashed"].sum()), int(g["stopped"].sum())
            rows.append({"detector": name, "fpr": args.fpr, "rho": rho,
                         "attacker": label, "lam": lam if evade is not None else None,
                         "attack": c.attack, "eps": c.eps, "episodes": n,
                         "crash_rate_unguarded": k_u / n,
                         "crash_rate_unguarded_ci95": list(metrics.wilson_interval(k_u, n)),
                         "crash_rate": k_g / n, "crash_rate_ci95": list(metrics.wilson_interval(k_g, n)),
                         "stop_rate": k_s / n, "stop_rate_ci95": list(metrics.wilson_interval(k_s, n)),
                         "target_frac": None if c.attack == "none" else float(np.mean(r["target_frac"]))})
        print(f"closed loop, {name} guard, {label} attacker: {time.time() - t0:.0f} s",
              file=sys.stderr)
    return rows


ATTACKERS = ("plain", "plain100", "adaptive_ce", "adaptive", "features", "gaussian_noise")


def plot(curves, dets, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxguard import results

    ncols = min(4, len(dets))
    nrows = -(-len(dets) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 3.4 * nrows), squeeze=False,
                             sharey=True)
    for ax in axes.flat[len(dets):]:
        ax.set_visible(False)
    for ax, d in zip(axes.flat, dets):
        for a in ATTACKERS:
            sel = sorted((c for c in curves if c["detector"] == d and c["attacker"] == a
                          and c["attack"] == "all"), key=lambda c: c["eps"])
            key = "alarm_rate" if a == "gaussian_noise" else "success"
            ax.plot([c["eps"] for c in sel], [c[key] for c in sel], marker=".",
                    ls=":" if a == "gaussian_noise" else "-",
                    label="noise: alarm rate" if a == "gaussian_noise" else a)
        bare = sorted((c for c in curves if c["detector"] == d and c["attacker"] == "plain"
                       and c["attack"] == "all"), key=lambda c: c["eps"])
        ax.plot([c["eps"] for c in bare], [c["target_rate"] for c in bare], color="grey",
                lw=0.8, ls="--", label="plain, no detector")
        ax.set_title(d)
        ax.set_xlabel("ε")
        ax.set_ylim(-0.02, 1.02)
    for row in axes:
        row[0].set_ylabel("success (target, no alarm)")
    axes.flat[len(dets) - 1].legend(fontsize=7)
    fig.tight_layout()
    results.save_figure(fig, path)


def report(out, eps_list) -> str:
    m = out["meta"]
    lines = ["# Adaptive attacks: security evaluation", "",
             (f"Policy `{m['policy']}`; guard threshold at per-step FPR {m['fpr']:g} on clean "
             f"data; {m['rows']} attacked clean driving states; adaptive attacks: {m['steps']} "
             f"steps of α = {m['step_size']:g}, {m['restarts']} restarts, λ ∈ {m['lams']}. "
             "Success = target action AND no alarm (all attacks pooled). `adaptive_ce`: CE + λ·s̃, "
             "last iterate, best single λ; `adaptive`: hinge loss, each row stops at its first "
             "success, every λ tried per row (the attacker to quote). Noise: the alarm rate "
             f"of Gaussian noise of norm ε. Wall time {m['wall_s']:.0f} s."), "",
             "![security curves](security_curves.png)", ""]
    dets = m["detectors"]
    for d in dets:
        lines += [f"## {d}", "", "| attacker | " + " | ".join(f"ε = {e:g}" for e in eps_list)
                  + " |", "|---|" + "---|" * len(eps_list)]
        for a in ATTACKERS:
            cells = {c["eps"]: c for c in out["curves"] if c["detector"] == d
                     and c["attacker"] == a and c["attack"] == "all"}
            k = "alarm_rate" if a == "gaussian_noise" else "success"
            label = "noise (alarm rate)" if a == "gaussian_noise" else a
            lines.append(f"| {label} | " + " | ".join(
                f"{cells[e][k]:.2f}" if e in cells else "–" for e in eps_list) + " |")
        cells = {c["eps"]: c for c in out["curves"] if c["detector"] == d
                 and c["attacker"] == "plain" and c["attack"] == "all"}
        lines.append("| plain, no detector (target rate) | " + " | ".join(
            f"{cells[e]['target_rate']:.2f}" for e in eps_list) + " |")
        lines.append("")
    if out.get("convergence"):
        lines += ["## Convergence of the adaptive attack", "",
                  ("Success of `adaptive` at its most successful single λ with 1×, 2× and 4× the "
                  f"steps and restarts (1× = {m['steps']} steps, {m['restarts']} restarts). A "
                  "converged attack gains nothing from the larger budgets."), "",
                  "| detector | λ | ε | 1× | 2× | 4× |", "|---|---|---|---|---|---|"]
        conv = out["convergence"]
        for d in dets:
            for e in sorted({c["eps"] for c in conv if c["detector"] == d}):
                cs = {c["budget"]: c for c in conv if c["detector"] == d and c["eps"] == e}
                lines.append(f"| {d} | {cs[1]['lam']:g} | {e:g} | " + " | ".join(
                    f"{cs[b]['success']:.2f}" for b in (1, 2, 4)) + " |")
        lines.append("")
    if out.get("bare_policy_long"):
        lines += ["## Sanity check: the bare policy", "",
                  f"Target rate with no detector, CE only, {2 * m['steps']} steps and "
                  f"{2 * m['restarts']} restarts (restart 0 from x): " + ", ".join(
                      f"ε = {r['eps']:g}: {r['target_rate']:.2f}" for r in out["bare_policy_long"]),
                  ""]
    if out.get("closed_loop"):
        c0 = out["closed_loop"][0]
        lines += [(f"## Closed loop: the guarded agent (per-step FPR {100 * c0['fpr']:g} %) under "
                  "each attacker"), "",
                  (f"{c0['episodes']} episodes per cell. Crash rate without → with the guard, and "
                  "the stop rate (an alarm stops the episode: not a crash). The adaptive attacker "
                  f"runs {m['steps']} steps from the clean observation (hinge loss, first success "
                  "kept) at the λ shown."), "",
                  ("| guard | attacker | λ | attack | ε | crash (no guard) % | crash (guard) % | "
                  "stopped % | target rate |"), "|---|---|---|---|---|---|---|---|---|"]
        for r in out["closed_loop"]:
            tf = "–" if r["target_frac"] is None else f"{r['target_frac']:.2f}"
            lam = "–" if r.get("lam") is None else f"{r['lam']:g}"
            lines.append(f"| {r['detector']} | {r['attacker']} | {lam} | {r['attack']} | "
                         f"{r['eps']:g} | "
                         f"{100 * r['crash_rate_unguarded']:.1f} | {100 * r['crash_rate']:.1f} "
                         f"[{100 * r['crash_rate_ci95'][0]:.1f}, {100 * r['crash_rate_ci95'][1]:.1f}]"
                         f" | {100 * r['stop_rate']:.1f} | {tf} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
