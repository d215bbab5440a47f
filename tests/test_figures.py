"""Figures (jaxguard.figures): object API only, written atomically; each plots exactly the
rows it was given (checked on the returned Figure's lines, bars and bands)."""

import subprocess
import sys

import numpy as np
import pytest
from matplotlib.container import BarContainer

from jaxguard import figures, metrics
from tests.helpers import band, plotted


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


def _eq(got, x, y):
    """A plotted line ``got = (x, y)`` is exactly the points ``(x, y)``."""
    np.testing.assert_array_equal(got[0], np.asarray(x, float))
    np.testing.assert_array_equal(got[1], np.asarray(y, float))


def test_sweep_figures_plot_their_rows(tmp_path):
    rocs = {(d, a, 3.0): (np.linspace(0, 1, 5), np.linspace(0, 1, 5) ** (0.5 + k))
            for k, d in enumerate(("KNN", "PCA")) for a in ("brake", "speed")}
    rocs[("KNN", "brake", 1.5)] = (np.array([0.0, 1.0]), np.array([0.0, 1.0]))  # another ε
    det = [{"detector": d, "attack": a, "eps": e, "auc": 0.5 + e / 7 + k / 50 + (a == "speed") / 9}
           for k, d in enumerate(("KNN", "PCA")) for a in ("brake", "speed") for e in (3.0, 1.5)]
    rows = _crash_rows()
    figs = {
        "crash_rate.png": figures.crash_rate(rows, tmp_path / "crash_rate.png", "title"),
        "roc.png": figures.roc(rocs, 3.0, ("brake", "speed"), tmp_path / "roc.png"),
        "auc_vs_eps.png": figures.auc_vs_eps(det, ("brake", "speed"), tmp_path / "auc_vs_eps.png"),
        "guarded.png": figures.guarded(_guarded_rows(), "OCSVM", (0.01, 0.1), ("brake",),
                                       tmp_path / "guarded.png"),
    }
    # crash rate: one line per attack through its rows (by ε), its Wilson band, the clean rate
    (ax,) = figs["crash_rate.png"].axes
    lines = plotted(ax)
    assert set(lines) == {"brake", "speed", "clean"}
    for k, a in enumerate(("brake", "speed")):
        sel = [r for r in rows if r["attack"] == a]
        _eq(lines[a], [r["eps"] for r in sel], [r["rate"] for r in sel])
        edges = band(ax.collections[k])
        for r in sel:
            assert {(r["eps"], round(r["ci95"][0], 9)), (r["eps"], round(r["ci95"][1], 9))} <= edges
    np.testing.assert_array_equal(lines["clean"][1], [0.1, 0.1])
    assert ax.get_title() == "title"
    # ROC: per attack panel, every detector's (fpr, tpr) at that ε, and nothing of another ε
    for ax, a in zip(figs["roc.png"].axes, ("brake", "speed"), strict=True):
        lines = plotted(ax)
        assert set(lines) == {"KNN", "PCA"} and ax.get_title() == f"{a}, ε = 3"
        for d in ("KNN", "PCA"):
            _eq(lines[d], *rocs[(d, a, 3.0)])
    # AUC against ε: per attack panel, each detector's AUC sorted by ε
    for ax, a in zip(figs["auc_vs_eps.png"].axes, ("brake", "speed"), strict=True):
        lines = plotted(ax)
        assert set(lines) == {"KNN", "PCA"} and ax.get_title() == a
        for d in ("KNN", "PCA"):
            sel = sorted((r for r in det if r["detector"] == d and r["attack"] == a),
                         key=lambda r: r["eps"])
            _eq(lines[d], [1.5, 3.0], [r["auc"] for r in sel])
    # Figure 3: per FPR panel, the attack without the guard (solid) and with it (dashed)
    for ax, f in zip(figs["guarded.png"].axes, (0.01, 0.1), strict=True):
        lines = plotted(ax)
        assert set(lines) == {"brake", "brake + OCSVM"}
        sel = [r for r in _guarded_rows() if r["fpr"] == f and r["attack"] == "brake"]
        _eq(lines["brake"], [0.0, 3.0], [r["crash_rate_unguarded"] for r in sel])
        _eq(lines["brake + OCSVM"], [0.0, 3.0], [r["crash_rate"] for r in sel])
        assert f"FPR {100 * f:g} % per step" in ax.get_title()
        assert f"clean stop rate {100 * f * 5:.1f} %" in ax.get_title()
    # written atomically: the files, and no temporary file behind
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(figs)


def test_no_pyplot_and_no_backend_switch(tmp_path):
    """Drawing a figure imports neither pyplot nor switches the backend of the program that
    imports jaxguard (a library must not)."""
    code = (
        "import sys, matplotlib\n"
        "before = matplotlib.rcParams._get_backend_or_none()\n"
        "from jaxguard import figures\n"
        f"fig = figures.crash_rate([{{'attack': 'none', 'eps': 0.0, 'rate': 0.1,"
        f" 'ci95': [0, 0.2]}}, {{'attack': 'brake', 'eps': 1.0, 'rate': 0.5, 'ci95': [0.3, 0.7]}}],"
        f" {str(tmp_path / 'f.png')!r}, 't')\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
        "assert matplotlib.rcParams._get_backend_or_none() == before, 'backend switched'\n"
        "print(fig.axes[0].get_lines()[0].get_ydata().tolist())\n"
    )
    run = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True,
                         text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[0.5]"  # the brake row, drawn
    assert (tmp_path / "f.png").is_file()


def test_operating_point_figures_plot_their_rows(tmp_path):
    """The operating curves (every detector, pooled and per attack, one row per ε) and Figure 3
    for a per-episode calibration, titled with the guard's realised clean cost."""
    curves = [{"detector": d, "alpha": a, "eps": e, "attack": at, "clean_stop_rate": a * k,
               "crash_rate": max(0.0, 0.5 - a - e / 10 - k / 100),
               "crash_rate_unguarded": 0.9 - e / 10}
              for k, d in enumerate(("KNN", "PCA", "MCD"), 1) for a in (0.2, 0.01, 0.05)
              for e in (3.0, 0.5) for at in ("all", "brake", "speed")]
    rows = [{**r, "calibration": "per_episode", "target": 0.05, "fpr": None,
             "clean_stop_rate": 0.05, "realised_step_fpr": 0.0012} for r in _guarded_rows()
            if r["fpr"] == 0.1]
    fig = figures.operating_curves(curves, tmp_path / "operating_curves.png")
    assert len(fig.axes) == 2 * 3
    for ax, (e, at) in zip(fig.axes, [(e, at) for e in (0.5, 3.0)
                                      for at in ("all", "brake", "speed")], strict=True):
        lines = plotted(ax)
        assert set(lines) == {"KNN", "PCA", "MCD"}
        for d in lines:  # by α: (clean stop rate, crash rate with the guard)
            sel = sorted((r for r in curves if (r["detector"], r["eps"], r["attack"]) ==
                          (d, e, at)), key=lambda r: r["alpha"])
            _eq(lines[d], [r["clean_stop_rate"] for r in sel], [r["crash_rate"] for r in sel])
        (ref,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("_")]
        np.testing.assert_array_equal(ref.get_ydata(), [0.9 - e / 10] * 2)  # unguarded
    fig = figures.guarded(rows, "OCSVM", (0.05,), ("brake",), tmp_path / "g.png",
                          calibration="per_episode")
    (ax,) = fig.axes
    sel = [r for r in rows if r["attack"] == "brake"]
    _eq(plotted(ax)["brake + OCSVM"], [0.0, 3.0], [r["crash_rate"] for r in sel])
    assert ax.get_title() == ("OCSVM, per-episode α = 5 %:\nclean stop rate 5.0 %, realised "
                              "per-step FPR 0.12 %")
    with pytest.raises(ValueError, match="no guarded rows of OCSVM with per_step at 0.05"):
        figures.guarded(rows, "OCSVM", (0.05,), ("brake",), tmp_path / "x.png")


def test_parity_figure_plots_both_backends(tmp_path):
    """The sweep's backend comparison: per attack panel, this sweep's crash rate and the other
    backend's, each through its own rows (a budget outside this sweep's grid left out)."""
    rows = _crash_rows()
    other = [{**r, "rate": r["rate"] / 2} for r in rows]
    other.append({"attack": "brake", "eps": 5.0, "rate": 1.0, "ci95": [0.9, 1.0]})
    fig = figures.crash_parity(rows, other, tmp_path / "p.png", "envpool", "highway-env")
    for ax, a in zip(fig.axes, ("brake", "speed"), strict=True):
        lines = plotted(ax)
        assert set(lines) == {"envpool", "highway-env"} and ax.get_title() == a
        sel = [r for r in rows if r["attack"] == a]
        _eq(lines["envpool"], [0.0, 1.5, 3.0], [r["rate"] for r in sel])
        _eq(lines["highway-env"], [0.0, 1.5, 3.0], [r["rate"] / 2 for r in sel])


def test_security_figure_plots_each_attacker_per_detector(tmp_path):
    """One panel per detector: each attacker's pooled success, the noise's alarm rate and the
    plain attacker's target rate on the bare policy; per-attack rows are not drawn."""
    curves = [{"detector": d, "attacker": a, "attack": "all", "eps": e,
               "success": 0.1 * k + e / 4 + j / 20, "alarm_rate": 0.05 * e + j / 30,
               "target_rate": 0.2 + e / 3 + k / 40}
              for j, d in enumerate(("KNN", "PCA")) for k, a in
              enumerate(("plain", "adaptive", "gaussian_noise")) for e in (1.0, 0.0, 0.5)]
    curves.append({**curves[0], "attack": "speed", "success": 0.99, "target_rate": 0.99})
    fig = figures.security_curves(curves, tmp_path / "s.png")
    assert [ax.get_title() for ax in fig.axes] == ["KNN", "PCA"]
    for ax, d in zip(fig.axes, ("KNN", "PCA"), strict=True):
        lines = plotted(ax)
        assert set(lines) == {"plain", "adaptive", "noise: alarm rate", "plain, no detector"}

        def pooled(a, key, d=d):
            sel = sorted((c for c in curves if (c["detector"], c["attacker"], c["attack"]) ==
                          (d, a, "all")), key=lambda c: c["eps"])
            return [c["eps"] for c in sel], [c[key] for c in sel]

        _eq(lines["plain"], *pooled("plain", "success"))
        _eq(lines["adaptive"], *pooled("adaptive", "success"))
        _eq(lines["noise: alarm rate"], *pooled("gaussian_noise", "alarm_rate"))
        _eq(lines["plain, no detector"], *pooled("plain", "target_rate"))


def _defence_cells():
    cells = []
    for k, row in enumerate(("none", "combined")):
        for j, att in enumerate(("paper", "aware")):
            for a, e in (("none", 0.0), ("speed", 0.1), ("speed", 0.05), ("brake", 0.05)):
                n = 10 + 3 * k + j + (a == "brake") + int(40 * e)
                cells.append({"row": row, "attacker": att, "attack": a, "eps": e,
                              "crash_rate": n / 40,
                              "crash_rate_ci95": list(metrics.wilson_interval(n, 40))})
    return cells


def test_defences_figures_plot_each_defence(tmp_path):
    """The defences comparison: per attacker (rows) and attack (columns) one line per defence
    through its clean cell and its cells of that attack, with its Wilson band; the clean cost:
    each defence's stop and crash rate (bars) and mean speed (dots)."""
    cells = _defence_cells()
    labels = {"none": "no defence", "combined": "combined guard"}
    fig = figures.defences(cells, labels, ("speed", "brake"), tmp_path / "d.png")
    panels = [(att, a) for att in ("paper", "aware") for a in ("speed", "brake")]
    for ax, (att, a) in zip(fig.axes, panels, strict=True):
        lines = plotted(ax)
        assert set(lines) == set(labels.values())
        for k, (row, label) in enumerate(labels.items()):
            sel = sorted((c for c in cells if c["row"] == row and c["attacker"] == att
                          and c["attack"] in (a, "none")), key=lambda c: c["eps"])
            assert len(sel) == (3 if a == "speed" else 2)
            _eq(lines[label], [c["eps"] for c in sel], [c["crash_rate"] for c in sel])
            edges = band(ax.collections[k])
            for c in sel:
                assert (c["eps"], round(c["crash_rate_ci95"][1], 9)) in edges
    costs = [{"label": lab, "stop_rate": s, "stop_rate_ci95": [s / 2, s + 0.1],
              "crash_rate": c, "crash_rate_ci95": [c / 2, c + 0.1], "mean_speed": v}
             for lab, s, c, v in (("no defence", 0.0, 0.05, 26.0), ("guard", 0.07, 0.02, 25.5),
                                  ("robust", 0.01, 0.1, 24.0))]
    fig = figures.clean_cost(costs, tmp_path / "c.png")
    ax, ax2 = fig.axes
    bars = {b.get_label(): [p.get_height() for p in b]
            for b in ax.containers if isinstance(b, BarContainer)}
    assert bars == {"clean stop rate": [0.0, 0.07, 0.01], "clean crash rate": [0.05, 0.02, 0.1]}
    assert [t.get_text() for t in ax.get_xticklabels()] == ["no defence", "guard", "robust"]
    _eq(plotted(ax2)["mean speed"], [0, 1, 2], [26.0, 25.5, 24.0])
