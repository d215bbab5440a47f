"""Detector benchmark (not a test): ``python -m experiments.bench_detectors --help``.

Fit + score of the paper's eleven detectors on the paper's shape (500 clean training samples of
512 hidden units, 2000 test samples: 1000 clean + 1000 shifted), ``jaxguard.detectors`` against
PyOD with its defaults, alternating per detector so that machine load hits both alike. The data
mimic hidden activations: tanh of a rank-32 Gaussian projection plus noise, standardised on the
training set as the paper's protocol does (docs/protocol.md). Each contender is warmed up first
(JAX compile at the benchmark shapes, numba JIT on tiny data); the warm-up time of ours is
reported as ``ours_first_s``. Medians of ``--repeats`` (``--repeats-pyod`` for PyOD, whose MCD
alone takes 0.5–2 min) go to JSON.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
import warnings
from functools import partial
from pathlib import Path

import numpy as np


def build_parser():
    p = argparse.ArgumentParser(prog="python -m experiments.bench_detectors", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-train", type=int, default=500, help="clean training samples")
    p.add_argument("--n-test", type=int, default=2000, help="test samples (half shifted by 25 along one direction before the tanh)")
    p.add_argument("--dim", type=int, default=512, help="features (hidden units)")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats of ours")
    p.add_argument("--repeats-pyod", type=int, default=1, help="timed repeats of PyOD")
    p.add_argument("--skip-pyod-mcd", action="store_true", help="do not run PyOD's (slow) MCD")
    p.add_argument("--no-pyod", action="store_true", help="time ours only")
    p.add_argument("--seed", type=int, default=0, help="data seed")
    p.add_argument("--out", type=Path, default=Path("experiments/results/bench_detectors.json"))
    return p


def make_data(n_train: int, n_test: int, dim: int, seed: int):
    """tanh(g·A + noise), g ~ N(0, I_32): saturating, low-rank units like a tanh MLP's."""
    from sklearn.preprocessing import StandardScaler

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(32, dim)) / np.sqrt(8.0)

    def draw(m):
        return rng.normal(size=(m, 32)) @ A + 0.3 * rng.normal(size=(m, dim))

    direction = rng.normal(size=dim)
    direction /= np.linalg.norm(direction)
    n_anom = n_test // 2
    pre = np.vstack([draw(n_train), draw(n_test - n_anom), draw(n_anom) + 25.0 * direction])
    H = np.tanh(pre)
    sc = StandardScaler().fit(H[:n_train])
    y = np.r_[np.zeros(n_test - n_anom), np.ones(n_anom)]
    return sc.transform(H[:n_train]), sc.transform(H[n_train:]), y


def pyod_make(name):
    from pyod.models.abod import ABOD
    from pyod.models.cblof import CBLOF
    from pyod.models.feature_bagging import FeatureBagging
    from pyod.models.hbos import HBOS
    from pyod.models.iforest import IForest
    from pyod.models.knn import KNN
    from pyod.models.lof import LOF
    from pyod.models.mcd import MCD
    from pyod.models.ocsvm import OCSVM
    from pyod.models.pca import PCA

    return {
        "ABOD": ABOD, "HBOS": HBOS, "KNN": KNN, "LOF": LOF, "OCSVM": OCSVM, "PCA": PCA,
        "AvgKNN": lambda: KNN(method="mean"), "MCD": lambda: MCD(random_state=0),
        "CBLOF": lambda: CBLOF(random_state=0), "FeatureBagging": lambda: FeatureBagging(random_state=0),
        "IForest": lambda: IForest(random_state=0),
    }[name]()


def run_once(make, X, T):
    """Seconds for fit(X) + decision_function(T), and the test scores."""
    t0 = time.perf_counter()
    det = make().fit(X)
    s = det.decision_function(T)
    return time.perf_counter() - t0, np.asarray(s)


def main(argv=None):
    args = build_parser().parse_args(argv)
    import jax
    from sklearn.metrics import roc_auc_score

    from jaxguard import detectors as D
    from jaxguard import files

    warnings.filterwarnings("ignore")  # PyOD's MCD repeats "Determinant has increased" warnings
    load_start = os.getloadavg()
    X, T, y = make_data(args.n_train, args.n_test, args.dim, args.seed)
    Xs, Ts = X[:40, :16], T[:20, :16]  # numba warm-up for PyOD (HBOS, ABOD, CBLOF)
    rows = {}
    for name in D.NAMES:
        r = {}
        t, s = run_once(partial(D.make, name), X, T)  # compile at these shapes
        r["ours_first_s"] = t
        times = []
        pyod_times = []
        run_pyod = not args.no_pyod and not (name == "MCD" and args.skip_pyod_mcd)
        if run_pyod:
            run_once(partial(pyod_make, name), Xs, Ts)
        for i in range(max(args.repeats, args.repeats_pyod if run_pyod else 0)):
            if i < args.repeats:
                t, s = run_once(partial(D.make, name), X, T)
                times.append(t)
            if run_pyod and i < args.repeats_pyod:
                t, s_ref = run_once(partial(pyod_make, name), X, T)
                pyod_times.append(t)
        r["ours_s"] = statistics.median(times)
        r["ours_all_s"] = times
        r["auc_ours"] = float(roc_auc_score(y, s))
        if pyod_times:
            r["pyod_s"] = statistics.median(pyod_times)
            r["pyod_all_s"] = pyod_times
            r["auc_pyod"] = float(roc_auc_score(y, s_ref))
            r["speedup"] = r["pyod_s"] / r["ours_s"]
        rows[name] = r
        print(f"{name:15s} ours {r['ours_s']:8.3f} s (first {r['ours_first_s']:6.2f})"
              + (f"  pyod {r['pyod_s']:8.3f} s  x{r['speedup']:7.1f}  AUC {r['auc_ours']:.3f} / {r['auc_pyod']:.3f}"
                 if "pyod_s" in r else f"  AUC {r['auc_ours']:.3f}"), flush=True)

    total = sum(r["ours_s"] for r in rows.values())
    out = {
        "meta": {
            "n_train": args.n_train, "n_test": args.n_test, "dim": args.dim, "seed": args.seed,
            "repeats": args.repeats, "repeats_pyod": args.repeats_pyod,
            "skip_pyod_mcd": args.skip_pyod_mcd, "cpu_count": os.cpu_count(),
            "loadavg_start": load_start, "loadavg_end": os.getloadavg(),
            "jax_backend": jax.default_backend(), "dtype": str(jax.numpy.asarray(0.0).dtype),
            "platform": platform.platform(),
            "versions": _versions(),
            "timing": "seconds for fit(500 x 512) + decision_function(2000 x 512), median of repeats",
        },
        "detectors": rows,
        "total_ours_s": total,
        "total_ours_first_s": sum(r["ours_first_s"] for r in rows.values()),
    }
    if all("pyod_s" in r for r in rows.values()):
        out["total_pyod_s"] = sum(r["pyod_s"] for r in rows.values())
    if "pyod_s" in rows["MCD"]:
        out["mcd_ratio"] = rows["MCD"]["pyod_s"] / rows["MCD"]["ours_s"]
    print(f"total of eleven: ours {total:.2f} s"
          + (f", PyOD {out['total_pyod_s']:.2f} s" if "total_pyod_s" in out else "")
          + (f"; MCD x{out['mcd_ratio']:.0f}" if "mcd_ratio" in out else ""))
    print(f"load average (1, 5, 15 min) at start {load_start}, end {out['meta']['loadavg_end']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    files.write_json(args.out, out, indent=2)
    print(f"wrote {args.out}")


def _versions():
    import importlib.metadata as md

    v = {}
    for pkg in ("jax", "jaxlib", "numpy", "scipy", "scikit-learn", "pyod"):
        try:
            v[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            v[pkg] = None
    return v


if __name__ == "__main__":
    main()
