"""The sweep's results file (SPEC §5), its CSV tables and figures.

``results.json`` = ``{"meta", "crash_rate", "detection", "guarded"}``. Every file is written to a
temporary name and renamed, so a reader (or a killed run) never sees half a file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
from pathlib import Path

import numpy as np

from jaxguard import metrics

CRASH_COLUMNS = ("attack", "eps", "episodes", "crashes", "rate", "ci95_lo", "ci95_hi",
                 "mean_speed", "length", "target_frac", "mean_delta", "same_as")


def atomic_write(path: str | os.PathLike, data: str | bytes) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)
    return path


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("jax", "flax", "optax", "numpy", "highway-env", "gymnasium", "envpool",
                "scikit-learn", "jaxguard"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def crash_row(attack: str, eps: float, rec: dict[str, np.ndarray], same_as: str | None = None):
    """One ``crash_rate`` entry: the Wilson 95 % interval and the per-episode means."""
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


def crash_table(conditions, records, attack_names, eps_list) -> list[dict]:
    """Rows for ``none`` and every attack × ε; ε = 0 cells are the clean run (``same_as``)."""
    by = {(c.attack, c.eps): r for c, r in zip(conditions, records)}
    rows = [crash_row("none", 0.0, by[("none", 0.0)])]
    for a in attack_names:
        if a == "none":
            continue
        for e in eps_list:
            e = float(e)
            if e == 0:
                rows.append(crash_row(a, 0.0, by[("none", 0.0)], same_as="none"))
            else:
                rows.append(crash_row(a, e, by[(a, e)]))
    return rows


def to_csv(rows: list[dict], columns) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        flat = dict(r)
        if "ci95" in flat:
            flat["ci95_lo"], flat["ci95_hi"] = flat.pop("ci95")
        w.writerow(["" if flat.get(c) is None else flat.get(c) for c in columns])
    return buf.getvalue()


def write_json(path, obj) -> Path:
    return atomic_write(path, json.dumps(obj, indent=1, allow_nan=False) + "\n")


def save_figure(fig, path) -> Path:
    """Render a matplotlib figure to PNG in memory, then write it atomically."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return atomic_write(path, buf.getvalue())


def plot_crash_rate(rows: list[dict], path, title: str) -> Path:
    """Crash rate against ε, one line per attack, with Wilson 95 % bands (the paper's Fig. 3,
    solid lines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for attack in dict.fromkeys(r["attack"] for r in rows if r["attack"] != "none"):
        sel = sorted((r for r in rows if r["attack"] == attack), key=lambda r: r["eps"])
        e = np.array([r["eps"] for r in sel])
        p = np.array([r["rate"] for r in sel])
        lo = np.array([r["ci95"][0] for r in sel])
        hi = np.array([r["ci95"][1] for r in sel])
        (line,) = ax.plot(e, p, marker="o", label=attack)
        ax.fill_between(e, lo, hi, color=line.get_color(), alpha=0.2)
    clean = next(r for r in rows if r["attack"] == "none")
    ax.axhline(clean["rate"], color="grey", ls=":", lw=1, label="clean")
    ax.set_xlabel("ε (ℓ2 budget)")
    ax.set_ylabel("crash rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
