"""Figures (jaxguard.figures): object API only, written atomically as PNG."""

import subprocess
import sys

import numpy as np
import pytest

from jaxguard import figures, metrics

PNG = b"\x89PNG\r\n\x1a\n"


def _crash_rows():
    rows = [{"attack": "none", "eps": 0.0, "rate": 0.1, "ci95": [0.05, 0.2]}]
    for a in ("brake", "speed"):
        for e, k in ((0.0, 4), (1.5, 20), (3.0, 35)):
            rows.append({"attack": a, "eps": e, "rate": k / 40,
                         "ci95": list(metrics.wilson_interval(k, 40))})
    return rows


def _guarded_rows():
    rows = []
    for f in (0.01, 0.1):
        rows.append({"detector": "OCSVM", "fpr": f, "attack": "none", "eps": 0.0,
                     "crash_rate_unguarded": 0.1, "crash_rate": 0.05, "stop_rate": f * 5})
        for e in (0.0, 3.0):
            rows.append({"detector": "OCSVM", "fpr": f, "attack": "brake", "eps": e,
                         "crash_rate_unguarded": 0.1 + e / 4, "crash_rate": 0.05,
                         "stop_rate": 0.5})
    return rows


def test_sweep_figures_are_pngs(tmp_path):
    rocs = {(d, a, 3.0): (np.linspace(0, 1, 5), np.linspace(0, 1, 5) ** 0.5)
            for d in ("KNN", "PCA") for a in ("brake", "speed")}
    det = [{"detector": d, "attack": a, "eps": e, "auc": 0.5 + e / 7}
           for d in ("KNN", "PCA") for a in ("brake", "speed") for e in (1.5, 3.0)]
    written = [
        figures.crash_rate(_crash_rows(), tmp_path / "crash_rate.png", "title"),
        figures.roc(rocs, 3.0, ("brake", "speed"), tmp_path / "roc.png"),
        figures.auc_vs_eps(det, ("brake", "speed"), tmp_path / "auc_vs_eps.png"),
        figures.guarded(_guarded_rows(), "OCSVM", (0.01, 0.1), ("brake",),
                        tmp_path / "guarded.png"),
    ]
    for path in written:
        assert path.read_bytes()[:8] == PNG, path
    # atomic writes leave no temporary file behind
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written)


def test_no_pyplot_and_no_backend_switch(tmp_path):
    """Drawing a figure imports neither pyplot nor switches the backend of the program that
    imports jaxguard (a library must not)."""
    code = (
        "import sys, matplotlib\n"
        "before = matplotlib.rcParams._get_backend_or_none()\n"
        "from jaxguard import figures\n"
        f"figures.crash_rate([{{'attack': 'none', 'eps': 0.0, 'rate': 0.1, 'ci95': [0, 0.2]}},"
        f" {{'attack': 'brake', 'eps': 1.0, 'rate': 0.5, 'ci95': [0.3, 0.7]}}],"
        f" {str(tmp_path / 'f.png')!r}, 't')\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
        "assert matplotlib.rcParams._get_backend_or_none() == before, 'backend switched'\n"
    )
    run = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True,
                         text=True)
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "f.png").read_bytes()[:8] == PNG


def test_operating_point_figures_are_pngs(tmp_path):
    """The operating curves (every detector, pooled and per attack, one row per ε) and Figure 3
    for a per-episode calibration, titled with the guard's realised clean cost."""
    curves = [{"detector": d, "alpha": a, "eps": e, "attack": at, "clean_stop_rate": a * k,
               "crash_rate": max(0.0, 0.5 - a - e / 10), "crash_rate_unguarded": 0.9}
              for k, d in enumerate(("KNN", "PCA", "MCD"), 1) for a in (0.01, 0.05, 0.2)
              for e in (0.5, 3.0) for at in ("all", "brake", "speed")]
    rows = [{**r, "calibration": "per_episode", "target": 0.05, "fpr": None,
             "clean_stop_rate": 0.05, "realised_step_fpr": 0.0012} for r in _guarded_rows()
            if r["fpr"] == 0.1]
    written = [figures.operating_curves(curves, tmp_path / "operating_curves.png"),
               figures.guarded(rows, "OCSVM", (0.05,), ("brake",), tmp_path / "g.png",
                               calibration="per_episode")]
    for path in written:
        assert path.read_bytes()[:8] == PNG, path
    with pytest.raises(ValueError, match="no guarded rows of OCSVM with per_step at 0.05"):
        figures.guarded(rows, "OCSVM", (0.05,), ("brake",), tmp_path / "x.png")
