"""The paper's detection experiment (Table 1, Figure 2) and AUC against ε.

Protocol (SPEC §1, §4b): one uniformly random step of each episode gives one sample, the hidden
state z1 ‖ z2 of the observation the agent received. Clean episodes are split by episode into 500
training and the rest (1000) test samples; a StandardScaler is fitted on the training samples
only; every detector is fitted on the 500 scaled clean samples and scores the clean test samples
and each attack's samples. Higher score = more anomalous, so an attack sample is the positive class.
"""

from __future__ import annotations

import time

import numpy as np
from sklearn.metrics import roc_auc_score, roc_curve
from sklearn.preprocessing import StandardScaler

from jaxguard import detectors
from jaxguard.results import save_figure

FPRS = (0.01, 0.05, 0.1)


def split_clean(z_clean: np.ndarray, n_train: int = 500, seed: int = 0):
    """(train, test) samples from disjoint clean episodes (a seeded permutation of episodes)."""
    z_clean = np.asarray(z_clean)
    if not 0 < n_train < len(z_clean):
        raise ValueError(f"n_train must lie in (0, {len(z_clean)}), got {n_train}")
    order = np.random.default_rng(seed).permutation(len(z_clean))
    return z_clean[order[:n_train]], z_clean[order[n_train:]]


def check_names(names) -> list[str]:
    bad = [n for n in names if n not in detectors.NAMES]
    if bad:
        raise ValueError(f"unknown detector(s) {bad}: expected from {', '.join(detectors.NAMES)}")
    return list(names)


def fit_detectors(names, z_train: np.ndarray, seed: int = 0):
    """``{name: (scaler, fitted detector, fit seconds)}`` on the clean training samples."""
    scaler = StandardScaler().fit(z_train)
    x = scaler.transform(z_train)
    out = {}
    for name in check_names(names):
        t0 = time.perf_counter()
        kw = {"random_state": seed} if name in ("CBLOF", "FeatureBagging", "IForest") else {}
        det = detectors.make(name, **kw).fit(x)
        out[name] = (scaler, det, time.perf_counter() - t0)
    return out


def score(fitted, name: str, z: np.ndarray) -> np.ndarray:
    scaler, det, _ = fitted[name]
    return np.asarray(det.decision_function(scaler.transform(z)), np.float64)


def tpr_at_fpr(clean_scores: np.ndarray, attack_scores: np.ndarray, fprs=FPRS) -> dict[str, float]:
    """TPR with the threshold at the (1 − FPR) quantile of the clean test scores."""
    out = {}
    for f in fprs:
        rho = detectors.threshold_at_fpr(clean_scores, f)
        out[f"{f:g}"] = float(np.mean(attack_scores > rho))
    return out


def evaluate(fitted, z_test_clean: np.ndarray, z_attacked: dict[tuple[str, float], np.ndarray],
             fprs=FPRS, roc_points: int = 200):
    """Detection rows (one per detector × attack × ε) and ROC curves keyed the same way."""
    rows, rocs = [], {}
    for name in fitted:
        clean = score(fitted, name, z_test_clean)
        for (attack, eps), z in z_attacked.items():
            s = score(fitted, name, z)
            y = np.r_[np.zeros(len(clean)), np.ones(len(s))]
            allscores = np.r_[clean, s]
            fpr, tpr, _ = roc_curve(y, allscores)
            keep = np.unique(np.linspace(0, len(fpr) - 1, min(len(fpr), roc_points)).astype(int))
            rocs[(name, attack, eps)] = (fpr[keep], tpr[keep])
            rows.append({
                "detector": name,
                "attack": attack,
                "eps": float(eps),
                "auc": float(roc_auc_score(y, allscores)),
                "tpr_at_fpr": tpr_at_fpr(clean, s, fprs),
                "n_clean": len(clean),
                "n_attacked": len(s),
            })
    return rows, rocs


def auc_table_markdown(rows, eps: float, attacks) -> str:
    """Table 1: AUC per detector (rows) and attack (columns) at one ε."""
    cells = {(r["detector"], r["attack"]): r for r in rows if r["eps"] == eps}
    dets = list(dict.fromkeys(r["detector"] for r in rows))
    lines = ["| detector | " + " | ".join(attacks) + " |", "|---|" + "---|" * len(attacks)]
    for d in dets:
        lines.append(f"| {d} | " + " | ".join(
            f"{cells[(d, a)]['auc']:.3f}" if (d, a) in cells else "–" for a in attacks) + " |")
    return "\n".join(lines)


def plot_roc(rocs, eps: float, attacks, path) -> None:
    """Figure 2: ROC curves of all detectors, one panel per attack, at one ε."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(attacks), figsize=(4.2 * len(attacks), 4), squeeze=False)
    dets = list(dict.fromkeys(k[0] for k in rocs))
    for ax, attack in zip(axes[0], attacks):
        for d in dets:
            if (d, attack, eps) in rocs:
                f, t = rocs[(d, attack, eps)]
                ax.plot(f, t, lw=1.2, label=d)
        ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=0.8)
        ax.set_title(f"{attack}, ε = {eps:g}")
        ax.set_xlabel("FPR")
        ax.set_ylabel("TPR")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)


def plot_auc_vs_eps(rows, attacks, path) -> None:
    """AUC against ε per detector, one panel per attack: how early does each detector see it?"""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(attacks), figsize=(4.2 * len(attacks), 3.8), squeeze=False)
    dets = list(dict.fromkeys(r["detector"] for r in rows))
    for ax, attack in zip(axes[0], attacks):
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
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
