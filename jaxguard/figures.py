"""Every figure of the studies, drawn with matplotlib's object API.

A figure is built on a ``matplotlib.figure.Figure`` (no pyplot, no global backend switch: a
library must not change the backend of the program that imports it), rendered to PNG bytes in
memory and written atomically by :func:`save`, so a killed run never leaves half an image. Each
plotting function takes the rows of a results file (``docs/protocol.md``) and a path, and returns
the path written.

The sweep's figures come first (crash rate against ε, the paper's Figure 2 ROC curves, AUC
against ε, Figure 3 the guarded agent); the security study's figures follow.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from jaxguard import files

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


def crash_rate(rows: Sequence[dict], path: files.PathLike, title: str) -> Path:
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
    ax.set_xlabel("ε (ℓ2 budget)")
    ax.set_ylabel("crash rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, path)


def roc(rocs: dict[tuple[str, str, float], tuple[np.ndarray, np.ndarray]], eps: float,
        attacks: Sequence[str], path: files.PathLike) -> Path:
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
    return save(fig, path)


def auc_vs_eps(rows: Sequence[dict], attacks: Sequence[str], path: files.PathLike) -> Path:
    """AUC against ε per detector, one panel per attack: how early each detector sees the
    attack. ``rows``: results.json ``detection``."""
    fig = Figure(figsize=(4.2 * len(attacks), 3.8))
    axes = fig.subplots(1, len(attacks), squeeze=False)[0]
    dets = list(dict.fromkeys(r["detector"] for r in rows))
    for ax, attack in zip(axes, attacks):
        for d in dets:
            sel = sorted((r for r in rows if r["detector"] == d and r["attack"] == attack),
                         key=lambda r: r["eps"])
            if sel:
                ax.plot([r["eps"] for r in sel], [r["auc"] for r in sel], marker=".", label=d)
        ax.axhline(0.5, color="grey", ls=":", lw=0.8)
        ax.set_title(attack)
        ax.set_xlabel("ε")
        ax.set_ylabel("AUC")
        ax.set_ylim(0.4, 1.02)
    _legend(axes, fontsize=7, loc="lower right")
    fig.tight_layout()
    return save(fig, path)


def guarded(rows: Sequence[dict], detector: str, fprs: Sequence[float], attacks: Sequence[str],
            path: files.PathLike) -> Path:
    """The paper's Figure 3: crash rate against ε without (solid) and with the guard (dashed),
    per attack, for one guard detector, one panel per per-step FPR; each panel's title gives the
    clean stop rate (the guard's cost). ``rows``: results.json ``guarded``."""
    fig = Figure(figsize=(4.4 * len(fprs), 3.8))
    axes = fig.subplots(1, len(fprs), squeeze=False, sharey=True)[0]
    for ax, fpr in zip(axes, fprs):
        for attack in attacks:
            sel = sorted((r for r in rows if r["detector"] == detector and r["fpr"] == fpr
                          and r["attack"] == attack), key=lambda r: r["eps"])
            e = [r["eps"] for r in sel]
            (line,) = ax.plot(e, [r["crash_rate_unguarded"] for r in sel], marker="o",
                              label=f"{attack}")
            ax.plot(e, [r["crash_rate"] for r in sel], ls="--", marker="x",
                    color=line.get_color(), label=f"{attack} + {detector}")
        clean = next(r for r in rows if r["detector"] == detector and r["fpr"] == fpr
                     and r["attack"] == "none")
        ax.set_title(f"{detector}, FPR {100 * fpr:g} % per step: clean stop rate "
                     f"{100 * clean['stop_rate']:.0f} %", fontsize=8)
        ax.set_xlabel("ε")
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("crash rate")
    _legend(axes, fontsize=7)
    fig.tight_layout()
    return save(fig, path)


# --------------------------------------------------------------------------- security study


def security_curves(curves: Sequence[dict], path: files.PathLike) -> Path:
    """The security study: per detector (one panel each, up to four per row), the success
    (target taken AND no alarm) of every attacker against ε, the alarm rate of Gaussian noise
    of the same norm (dotted) and the detector-blind PGD's target rate on the bare policy
    (grey, dashed). ``curves``: the security results' ``curves`` (pooled ``"all"`` rows)."""
    dets = list(dict.fromkeys(c["detector"] for c in curves))
    attackers = list(dict.fromkeys(c["attacker"] for c in curves))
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
        ax.set_title(d)
        ax.set_xlabel("ε")
        ax.set_ylim(-0.02, 1.02)
    for row in axes:
        row[0].set_ylabel("success (target, no alarm)")
    axes.flat[len(dets) - 1].legend(fontsize=7)
    fig.tight_layout()
    return save(fig, path)


def parity(res: dict, path: files.PathLike) -> Path:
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
    return save(fig, path, dpi=110)
