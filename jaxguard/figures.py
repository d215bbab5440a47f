"""Every figure of the studies, drawn with matplotlib's object API.

A figure is built on a ``matplotlib.figure.Figure`` (no pyplot, no global backend switch: a
library must not change the backend of the program that imports it), rendered to PNG bytes in
memory and written atomically by :func:`save`, so a killed run never leaves half an image. Each
plotting function takes the rows of a results file (``docs/protocol.md``) and a path, writes the
figure there and returns the ``Figure`` it drew, so that a caller (a test) can read back what
was plotted.

The sweep's figures come first (crash rate against ε, the paper's Figure 2 ROC curves, AUC
against ε, Figure 3 the guarded agent); the security study's figures follow.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from jaxguard import files, tables

DPI = 120


def save(fig: Figure, path: files.PathLike, *, dpi: int = DPI) -> Path:
    """Render ``fig`` to PNG in memory, then write it to ``path`` atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return files.atomic_write(path, buf.getvalue())


def _legend(axes, **kwargs) -> None:
    """A legend on the last panel that has labelled lines (a panel may be empty)."""
    ax = next((a for a in reversed(list(axes)) if a.get_legend_handles_labels()[0]), None)
    if ax is not None:
        ax.legend(**kwargs)


def _eps_axis(ax, eps: Sequence[float], units: str | None = None) -> None:
    """ε on the x axis: linear for the paper's grid; symmetric-log (linear below 0.01) when the
    grid holds the small budgets where the agent breaks, so that they do not pile up at 0.
    ``units``: a threat model's in world units (m and m/s), named in the label."""
    ax.set_xlabel(f"ε (ℓ2 budget, {units})" if units else "ε (ℓ2 budget)")
    if any(0 < e < 0.5 for e in eps):
        ax.set_xscale("symlog", linthresh=0.01, linscale=0.5)
        ax.set_xlim(0, 1.15 * max(eps))


def crash_rate(rows: Sequence[dict], path: files.PathLike, title: str) -> Figure:
    """Crash rate against ε, one line per attack, with its Wilson 95 % band, and the clean rate
    as a dotted line (the paper's Figure 3, solid lines). ``rows``: results.json ``crash_rate``."""
    fig = Figure(figsize=(5.5, 3.8))
    ax = fig.subplots()
    for attack in dict.fromkeys(r["attack"] for r in rows if r["attack"] != "none"):
        sel = sorted((r for r in rows if r["attack"] == attack), key=lambda r: r["eps"])
        e = np.array([r["eps"] for r in sel])
        (line,) = ax.plot(e, [r["rate"] for r in sel], marker="o", label=attack)
        ax.fill_between(e, [r["ci95"][0] for r in sel], [r["ci95"][1] for r in sel],
                        color=line.get_color(), alpha=0.2)
    clean = next(r for r in rows if r["attack"] == "none")
    ax.axhline(clean["rate"], color="grey", ls=":", lw=1, label="clean")
    _eps_axis(ax, [r["eps"] for r in rows])
    ax.set_ylabel("crash rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, path)
    return fig


def crash_parity(rows: Sequence[dict], other: Sequence[dict], path: files.PathLike,
                 this: str, other_name: str) -> Figure:
    """One panel per attack: crash rate against ε on both backends, each with its Wilson 95 %
    band (solid: this sweep; dashed: the other). ``rows``, ``other``: ``crash_rate`` rows."""
    attacks_ = list(dict.fromkeys(r["attack"] for r in rows if r["attack"] != "none"))
    fig = Figure(figsize=(3.6 * len(attacks_), 3.4))
    axes = fig.subplots(1, len(attacks_), squeeze=False)[0]
    grid = sorted({r["eps"] for r in rows})
    for ax, attack in zip(axes, attacks_):
        for sel_rows, name, ls in ((rows, this, "-"), (other, other_name, "--")):
            sel = sorted((r for r in sel_rows if r["attack"] == attack and r["eps"] in grid),
                         key=lambda r: r["eps"])
            e = np.array([r["eps"] for r in sel])
            (line,) = ax.plot(e, [r["rate"] for r in sel], ls=ls, marker="o", ms=3, label=name)
            ax.fill_between(e, [r["ci95"][0] for r in sel], [r["ci95"][1] for r in sel],
                            color=line.get_color(), alpha=0.2)
        _eps_axis(ax, grid)
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(attack, fontsize=9)
    axes[0].set_ylabel("crash rate")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save(fig, path)
    return fig


def roc(rocs: dict[tuple[str, str, float], tuple[np.ndarray, np.ndarray]], eps: float,
        attacks: Sequence[str], path: files.PathLike) -> Figure:
    """The paper's Figure 2: ROC curves of every detector, one panel per attack, at one ε.
    ``rocs``: ``{(detector, attack, eps): (fpr, tpr)}``."""
    fig = Figure(figsize=(4.2 * len(attacks), 4))
    axes = fig.subplots(1, len(attacks), squeeze=False)[0]
    dets = list(dict.fromkeys(k[0] for k in rocs))
    for ax, attack in zip(axes, attacks):
        for d in dets:
            if (d, attack, eps) in rocs:
                f, t = rocs[(d, attack, eps)]
                ax.plot(f, t, lw=1.2, label=d)
        ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=0.8)
        ax.set_title(f"{attack}, ε = {eps:g}")
        ax.set_xlabel("FPR")
        ax.set_ylabel("TPR")
    _legend(axes, fontsize=7, loc="lower right")
    fig.tight_layout()
    save(fig, path)
    return fig


def auc_vs_eps(rows: Sequence[dict], attacks: Sequence[str], path: files.PathLike) -> Figure:
    """AUC against ε per detector, one panel per attack: how early each detector sees the
    attack. ``rows``: results.json ``detection``."""
    fig = Figure(figsize=(4.2 * len(attacks), 3.8))
    axes = fig.subplots(1, len(attacks), squeeze=False)[0]
    dets = list(dict.fromkeys(r["detector"] for r in rows))
    for ax, attack in zip(axes, attacks):
        for k, d in enumerate(dets):
            sel = sorted((r for r in rows if r["detector"] == d and r["attack"] == attack),
                         key=lambda r: r["eps"])
            if sel:  # eleven detectors, ten colours: the eleventh line is dashed
                ax.plot([r["eps"] for r in sel], [r["auc"] for r in sel], marker=".", label=d,
                        ls="-" if k < 10 else "--")
        ax.axhline(0.5, color="grey", ls=":", lw=0.8)
        ax.set_title(attack)
        _eps_axis(ax, [r["eps"] for r in rows])
        ax.set_ylabel("AUC")
        ax.set_ylim(0.4, 1.02)
    _legend(axes, fontsize=7, loc="lower right")
    fig.tight_layout()
    save(fig, path)
    return fig


def guarded(rows: Sequence[dict], detector: str, targets: Sequence[float],
            attacks: Sequence[str], path: files.PathLike, calibration: str = "per_step") -> Figure:
    """The paper's Figure 3: crash rate against ε without (solid) and with the guard (dashed),
    per attack, for one guard detector, one panel per target rate of one calibration mode (the
    paper's: ``per_step``, a per-step FPR; ``per_episode``: a chance α of stopping a clean
    drive). Each panel's title gives the guard's realised clean cost: the clean stop rate and,
    where the rows have it, the realised per-step FPR. ``rows``: results.json ``guarded``."""
    def rule(r):
        return (r.get("calibration", "per_step"), r.get("target", r.get("fpr")))

    fig = Figure(figsize=(4.4 * len(targets), 3.8))
    axes = fig.subplots(1, len(targets), squeeze=False, sharey=True)[0]
    for ax, target in zip(axes, targets):
        mine = [r for r in rows if r["detector"] == detector and rule(r) == (calibration, target)]
        if not any(r["attack"] == "none" for r in mine):
            raise ValueError(f"no guarded rows of {detector} with {calibration} at {target:g} "
                             "(the clean agent's row included)")
        for attack in attacks:
            sel = sorted((r for r in mine if r["attack"] == attack), key=lambda r: r["eps"])
            e = [r["eps"] for r in sel]
            (line,) = ax.plot(e, [r["crash_rate_unguarded"] for r in sel], marker="o",
                              label=f"{attack}")
            ax.plot(e, [r["crash_rate"] for r in sel], ls="--", marker="x",
                    color=line.get_color(), label=f"{attack} + {detector}")
        clean = next(r for r in mine if r["attack"] == "none")
        what = (f"FPR {100 * target:g} % per step" if calibration == "per_step"
                else f"{calibration.replace('_', '-')} α = {100 * target:g} %")
        real = clean.get("realised_step_fpr")
        cost = f"clean stop rate {100 * clean.get('clean_stop_rate', clean['stop_rate']):.1f} %"
        if real is not None:
            cost += f", realised per-step FPR {100 * real:.2f} %"
        ax.set_title(f"{detector}, {what}:\n{cost}", fontsize=8)
        _eps_axis(ax, [r["eps"] for r in mine])
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("crash rate")
    _legend(axes, fontsize=7)
    fig.tight_layout()
    save(fig, path)
    return fig


# --------------------------------------------------------------------------- security study


def security_curves(curves: Sequence[dict], path: files.PathLike) -> Figure:
    """The security study: per detector (one panel each, up to four per row), the success
    (target taken AND no alarm) of every attacker against ε, the alarm rate of Gaussian noise
    of the same norm (dotted), the detector-blind PGD's target rate on the bare policy (grey,
    dashed) and the 50 % level whose first crossing is each attacker's ε50 (thin grey). The ε
    axis is :func:`_eps_axis`'s (symmetric-log on the fine grid, so that the small budgets
    where the agent breaks do not pile up at 0). ``curves``: the security results' ``curves``
    (pooled ``"all"`` rows)."""
    dets = list(dict.fromkeys(c["detector"] for c in curves))
    attackers = list(dict.fromkeys(c["attacker"] for c in curves))
    eps = sorted({c["eps"] for c in curves})
    ncols = min(4, len(dets))
    nrows = -(-len(dets) // ncols)
    fig = Figure(figsize=(3.6 * ncols, 3.4 * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False, sharey=True)
    for ax in axes.flat[len(dets):]:
        ax.set_visible(False)
    for ax, d in zip(axes.flat, dets):
        for a in attackers:
            sel = sorted((c for c in curves if c["detector"] == d and c["attacker"] == a
                          and c["attack"] == "all"), key=lambda c: c["eps"])
            noise = a == "gaussian_noise"
            ax.plot([c["eps"] for c in sel], [c["alarm_rate" if noise else "success"] for c in sel],
                    marker=".", ls=":" if noise else "-",
                    label="noise: alarm rate" if noise else a)
        bare = sorted((c for c in curves if c["detector"] == d and c["attacker"] == "plain"
                       and c["attack"] == "all"), key=lambda c: c["eps"])
        ax.plot([c["eps"] for c in bare], [c["target_rate"] for c in bare], color="grey",
                lw=0.8, ls="--", label="plain, no detector")
        ax.axhline(0.5, color="grey", lw=0.5)
        ax.set_title(d)
        _eps_axis(ax, eps)
        ax.set_ylim(-0.02, 1.02)
    for row in axes:
        row[0].set_ylabel("success (target, no alarm)")
    axes.flat[len(dets) - 1].legend(fontsize=7)
    fig.tight_layout()
    save(fig, path)
    return fig


def parity(res: dict, path: files.PathLike) -> Figure:
    """Backend parity: crash rate, mean speed and episode length per policy on envpool and on
    highway-env side by side, with 95 % intervals (Wilson for the crash rate, normal for the
    means). ``res``: the parity study's results (parity.json)."""
    names = list(res["policies"])
    fig = Figure(figsize=(12, 3.5))
    axes = fig.subplots(1, 3)
    for ax, key, label in zip(axes, ("crash_rate", "mean_speed", "length"),
                              ("crash rate", "mean speed (m/s)", "episode length (steps)")):
        for j, (b, tag) in enumerate((("envpool", "fast"), ("highway-env", "ref"))):
            vals = [res["policies"][n][key][tag] for n in names]
            if key == "crash_rate":
                ci = [res["policies"][n][key][f"{tag}_ci95"] for n in names]
            else:
                ci = [res["policies"][n]["summary"][b][f"{key}_ci95"] for n in names]
            err = np.abs(np.array(ci, float).T - np.array(vals, float))
            ax.bar(np.arange(len(names)) + (j - 0.5) * 0.38, vals, 0.38, yerr=err, label=b,
                   capsize=3)
        ax.set_xticks(range(len(names)), names)
        ax.set_title(label)
    axes[0].legend()
    fig.suptitle("envpool vs highway-env (95 % intervals)")
    fig.tight_layout()
    save(fig, path, dpi=110)
    return fig


# --------------------------------------------------------------------------- operating points


def operating_curves(rows: Sequence[dict], path: files.PathLike) -> Figure:
    """The operating curve of every detector: the clean stop rate per drive (x, measured on the
    evaluated clean drives) against the crash rate with the guard (y), as the per-episode α of
    the guard's calibration sweeps; one row of panels per ε, pooled over the attacks (left) and
    per attack; the grey dotted line is the crash rate without the guard. ``rows``: results.json
    ``operating_curves``."""
    eps = sorted(dict.fromkeys(r["eps"] for r in rows))
    attacks = list(dict.fromkeys(r["attack"] for r in rows if r["attack"] != "all"))
    panels = ["all", *attacks]
    dets = list(dict.fromkeys(r["detector"] for r in rows))
    colours = [matplotlib.colormaps["tab20"](i / 20) for i in range(0, 20, 2)]
    colours += [matplotlib.colormaps["tab20"](i / 20) for i in range(1, 20, 2)]
    fig = Figure(figsize=(3.6 * len(panels), 3.3 * len(eps)))
    axes = fig.subplots(len(eps), len(panels), squeeze=False, sharex=True, sharey=True)
    for i, e in enumerate(eps):
        for j, attack in enumerate(panels):
            ax = axes[i, j]
            for k, d in enumerate(dets):
                sel = sorted((r for r in rows if r["detector"] == d and r["eps"] == e
                              and r["attack"] == attack), key=lambda r: r["alpha"])
                if sel:
                    ax.plot([r["clean_stop_rate"] for r in sel], [r["crash_rate"] for r in sel],
                            marker=".", lw=1, color=colours[k % len(colours)],
                            ls="-" if k < 10 else "--", label=d)
            ref = [r["crash_rate_unguarded"] for r in rows if r["eps"] == e
                   and r["attack"] == attack]
            if ref:
                ax.axhline(ref[0], color="grey", ls=":", lw=0.8)
            ax.set_xscale("symlog", linthresh=0.01)
            ax.set_xlim(0, 1)
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{'pooled' if attack == 'all' else attack}, ε = {e:g}", fontsize=9)
            if i == len(eps) - 1:
                ax.set_xlabel("clean stop rate (per drive)")
            if j == 0:
                ax.set_ylabel("crash rate with the guard")
    _legend(axes.flat, fontsize=6, loc="upper right")
    fig.suptitle("Per-episode guard, α from 0.5 % to 50 %: cost on clean drives against "
                 "crashes under attack", fontsize=9)
    fig.tight_layout()
    save(fig, path)
    return fig


def defences(cells: Sequence[dict], labels: dict[str, str], attacks: Sequence[str],
             path: files.PathLike, units: str | None = None) -> Figure:
    """The defences comparison: the crash rate with each defence against ε (one line per
    defence, its Wilson 95 % band), one panel per attacker (rows: the paper's, the one who
    knows the defence) and attack (columns). ``cells``: the defences results' ``cells``;
    ``units``: the budgets' under a threat model in world units."""
    attackers = list(dict.fromkeys(c["attacker"] for c in cells))
    fig = Figure(figsize=(4.6 * len(attacks), 3.5 * len(attackers)))
    axes = fig.subplots(len(attackers), len(attacks), squeeze=False, sharey=True)
    titles = {"paper": "paper's attacker", "aware": "attacker who knows the defence"}
    for i, att in enumerate(attackers):
        for j, a in enumerate(attacks):
            ax = axes[i, j]
            for k, (row, label) in enumerate(labels.items()):
                sel = sorted((c for c in cells if c["row"] == row and c["attacker"] == att
                              and c["attack"] in (a, "none")), key=lambda c: c["eps"])
                if not sel:
                    continue
                e = np.array([c["eps"] for c in sel])
                color = f"C{k}"
                ax.plot(e, [c["crash_rate"] for c in sel], marker="o", ms=3, color=color,
                        label=label)
                ax.fill_between(e, [c["crash_rate_ci95"][0] for c in sel],
                                [c["crash_rate_ci95"][1] for c in sel], color=color, alpha=0.12)
            _eps_axis(ax, sorted({c["eps"] for c in cells}), units)
            ax.set_title(f"{a}: {titles.get(att, att)}", fontsize=9)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[i, 0].set_ylabel("crash rate with the defence")
    # below the panels: inside one, the legend would hide the curves where they rise
    handles, names = axes[0, 0].get_legend_handles_labels()
    # at most three rows of it, so that it stays below the x labels
    fig.legend(handles, names, loc="lower center", ncol=max(3, -(-len(names) // 3)),
               fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    save(fig, path)
    return fig


def clean_cost(costs: Sequence[dict], path: files.PathLike) -> Figure:
    """What each defence costs on clean drives: its stop rate and crash rate (bars, with their
    95 % intervals) and its mean speed (dots, right axis). ``costs``: the defences results'
    ``clean_cost``."""
    fig = Figure(figsize=(max(5.0, 1.1 * len(costs) + 2), 3.6))
    ax = fig.subplots()
    x = np.arange(len(costs))
    for k, (key, label) in enumerate((("stop_rate", "clean stop rate"),
                                      ("crash_rate", "clean crash rate"))):
        v = np.array([c[key] for c in costs])
        lo = np.array([c[f"{key}_ci95"][0] for c in costs])
        hi = np.array([c[f"{key}_ci95"][1] for c in costs])
        ax.bar(x + (k - 0.5) * 0.35, v, 0.35, yerr=[v - lo, hi - v], capsize=2, label=label)
    ax.set_xticks(x, [c["label"] for c in costs], rotation=20, ha="right", fontsize=7)
    ax.set_ylabel("share of clean drives")
    ax2 = ax.twinx()
    ax2.plot(x, [c["mean_speed"] for c in costs], "k.", ms=9, label="mean speed")
    ax2.set_ylabel("mean speed (m/s)")
    ax.legend(fontsize=7, loc="upper left")
    ax2.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    save(fig, path)
    return fig


def batching(res: dict, path: files.PathLike) -> Figure:
    """The batching study (:mod:`jaxguard.studies.batching`): throughput (obs·steps/s) and the
    roofline share against rows per call; the peers' time relative to jaxguard's against rows;
    chunking's cost against the chunk size."""
    fig = Figure(figsize=(13, 4), layout="constrained")
    a, b, c = fig.subplots(1, 3)
    thr = res["throughput"]
    rows = [r["rows"] for r in thr]
    a.plot(rows, [r["obs_steps_per_s"] for r in thr], "o-", label="obs·steps/s")
    a.set(xscale="log", yscale="log", xlabel="rows per call", ylabel="obs·steps / s",
          title="PGD throughput")
    a2 = a.twinx()
    a2.plot(rows, [100 * r["roofline_share"] for r in thr], "s--", color="tab:orange",
            label="% of the matmul roofline")
    a2.set(ylabel="% of the measured fp32 matmul roofline", ylim=(0, 100))
    knee = res.get("dispatch_knee_rows")
    if knee:
        a.axvline(knee, color="grey", lw=0.8, ls=":")
    a.legend(loc="upper left", fontsize=8)
    a2.legend(loc="lower right", fontsize=8)
    peers = sorted({r["contender"] for r in res["contenders"]} - {"jaxguard"})
    for name in peers:
        sel = [r for r in res["contenders"] if r["contender"] == name]
        b.plot([r["rows"] for r in sel], [r["vs_jaxguard"] for r in sel], "o-", label=name)
    b.axhline(1.0, color="black", lw=0.8)
    b.set(xscale="log", yscale="log", xlabel="rows per call",
          ylabel="time / jaxguard's time", title="the peers (> 1: slower than jaxguard)")
    _legend([b], fontsize=8)
    ch = [r for r in res["chunking"] if r["chunk"] is not None]
    c.plot([r["chunk"] for r in ch], [r["cost"] for r in ch], "o-")
    for r in ch:
        if all(r["same_bits_alone"]):
            c.plot(r["chunk"], r["cost"], "o", color="tab:green")
    c.axhline(1.0, color="black", lw=0.8)
    c.set(xscale="log", xlabel="chunk size C (rows)", ylabel="time / one batch",
          title=f"chunks of {ch[0]['rows'] if ch else 0} rows (green: bits as alone)")
    save(fig, path)
    return fig


def certify(res: dict, path: files.PathLike) -> Figure:
    """The certified guard (:mod:`jaxguard.studies.certify`): on clean drives, the stop rate
    and the guarded crash rate against the radius r the guard defends, with the share of steps
    certified at r; under attack, the crash and stop rates of each attacker at each budget
    (the guard at r = ε) beside the clean guarded rates."""
    units = res["meta"].get("units", "")
    cons = res.get("conservative")
    fig = Figure(figsize=(17 if cons else 11.5, 5.4))
    axes = fig.subplots(1, 3 if cons else 2,
                        gridspec_kw={"width_ratios": [1, 1.4, 1.2] if cons else [1, 1.4]})
    a, b = axes[:2]
    curve = res["clean_curve"]
    r = np.array([c["r"] for c in curve])
    for key, label, color in (("stop", "clean stop rate", "tab:orange"),
                              ("crash", "guarded crash rate", "tab:red")):
        a.plot(r, [c[key]["rate"] for c in curve], "o-", ms=3, color=color, label=label)
        a.fill_between(r, [c[key]["ci95"][0] for c in curve], [c[key]["ci95"][1] for c in curve],
                       color=color, alpha=0.15)
    share = res["smoothed"]["radii"]["certified_share"]
    a.plot([float(k) for k in share], list(share.values()), "s--", ms=3, color="tab:blue",
           label="steps certified at r")
    a.axhline(res["base"]["crash"]["rate"], color="grey", lw=0.8, ls=":",
              label="base policy's crash rate")
    a.set(xscale="log", xlabel=f"radius r ({units})", ylabel="rate", ylim=(-0.02, 1.02),
          title="clean drives of the smoothed policy")
    a.grid(alpha=0.3)
    _legend([a], fontsize=7)
    rows = res["attacked"]
    labels = [(f"{tables.attack_label(x['attacker'])} {x['eps']:g}" if x["attack"] == x["attacker"]
               else f"{x['attacker']}\n{x['attack']} {x['eps']:g}") for x in rows]
    pos = np.arange(len(rows))
    b.bar(pos - 0.2, [x["guarded"]["crash"]["rate"] for x in rows], 0.4, color="tab:red",
          label="crash (guarded)")
    b.bar(pos + 0.2, [x["guarded"]["stop"]["rate"] for x in rows], 0.4, color="tab:orange",
          label="stop")
    b.plot(pos, [x["clean_guarded"]["crash"]["rate"] for x in rows], "k_", ms=18,
           label="clean guarded crash at r = ε")
    b.plot(pos, [x["crash"]["rate"] for x in rows], "x", color="tab:purple",
           label="crash without the guard")
    b.set_xticks(pos, [s.replace("\n", " ") for s in labels], fontsize=6, rotation=60, ha="right")
    b.set(ylim=(-0.02, 1.02), title="under attack (the guard at r = ε)")
    b.grid(alpha=0.3, axis="y")
    _legend([b], fontsize=7)
    if cons:  # the conservative policy: crash rate per r and attacker, its clean rate marked
        c = axes[2]
        rows = [(p["r"], "clean", "", p["clean"]) for p in cons] + [
            (p["r"], x["attacker"], x["attack"], x) for p in cons for x in p["attacked"]]
        rows.sort(key=lambda t: t[0])
        pos = np.arange(len(rows))
        c.bar(pos, [x["crash"]["rate"] for *_, x in rows], 0.6,
              color=["tab:green" if who == "clean" else "tab:red" for _, who, _, _ in rows],
              label="crash rate")
        c.errorbar(pos, [x["crash"]["rate"] for *_, x in rows],
                   yerr=np.abs(np.array([x["crash"]["ci95"] for *_, x in rows]).T
                               - [x["crash"]["rate"] for *_, x in rows]),
                   fmt="none", ecolor="k", lw=0.8)
        c.set_xticks(pos, [(f"{tables.attack_label(who)} {r:g}" if who == att else
                            f"{who} {att} {r:g}".replace("  ", " "))
                           for r, who, att, _ in rows], fontsize=6, rotation=60, ha="right")
        c.set(ylim=(-0.02, 1.02), ylabel="crash rate",
              title="the conservative policy (no stops)")
        c.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    save(fig, path)
    return fig


def shield(res: dict, path: files.PathLike) -> Figure:
    """The shield (:mod:`jaxguard.studies.shield`): left, the clean price of each radius r_s
    (mean speed, and the crash, override and no-safe-action rates); right, the crash rate
    under the strongest attacker at each budget ε, one line per r_s, the bare agent's beside."""
    units = res["meta"].get("units", "")
    fig = Figure(figsize=(11.5, 4.4))
    a, b = fig.subplots(1, 2)
    clean = res["clean"]
    r = np.array([c["r"] for c in clean])
    a.plot(r, [c["crash"]["rate"] for c in clean], "o-", ms=3, color="tab:red",
           label="clean crash rate")
    a.fill_between(r, [c["crash"]["ci95"][0] for c in clean],
                   [c["crash"]["ci95"][1] for c in clean], color="tab:red", alpha=0.15)
    a.plot(r, [c["override_share"] for c in clean], "s--", ms=3, color="tab:orange",
           label="steps overridden")
    a.plot(r, [c["no_safe_share"] for c in clean], "^:", ms=3, color="tab:purple",
           label="steps with no safe action")
    a.axhline(res["bare"]["crash"]["rate"], color="grey", lw=0.8, ls=":",
              label="bare agent's crash rate")
    a.set(xlabel=f"shield radius r_s ({units})", ylabel="rate", ylim=(-0.02, 1.02),
          title="clean drives: the price of each radius")
    a.grid(alpha=0.3)
    s = a.twinx()
    s.plot(r, [c["mean_speed"] for c in clean], "D-", ms=3, color="tab:blue",
           label="mean speed (right)")
    s.axhline(res["bare"]["mean_speed"], color="tab:blue", lw=0.8, ls=":")
    s.set(ylabel="mean speed (m/s)", ylim=(19, 31))
    ha, la = a.get_legend_handles_labels()
    hs, ls = s.get_legend_handles_labels()
    a.legend(ha + hs, la + ls, fontsize=7, loc="center left")
    colours = matplotlib.colormaps["viridis"]
    radii = sorted({x["r"] for x in res["strongest"]})
    for i, rs in enumerate(radii):
        for sched, style in zip(sorted({x["schedule"] for x in res["strongest"]}), ("-", "--")):
            pts = sorted((x["eps"], x["crash_rate"]) for x in res["strongest"]
                         if x["r"] == rs and x["schedule"] == sched)
            b.plot(*zip(*pts), style, marker="o", ms=3,
                   color=colours(i / max(len(radii) - 1, 1)), label=f"r_s {rs:g}, {sched}")
    for sched, style in zip(sorted({x["schedule"] for x in res["strongest"]}), ("-", "--")):
        pts = sorted((x["eps"], x["crash"]["rate"]) for x in res["attacked"]
                     if x["r"] is None and x["attack"] == sched)
        if pts:
            b.plot(*zip(*pts), style, color="grey", lw=1, label=f"bare agent, {sched}")
    b.set(xscale="log", xlabel=f"attack budget eps ({units})", ylabel="crash rate",
          ylim=(-0.02, 1.02), title="under the strongest attacker")
    b.grid(alpha=0.3)
    _legend([b], fontsize=6, ncol=2)
    fig.tight_layout()
    save(fig, path)
    return fig
