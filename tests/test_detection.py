"""The detection experiment (jaxguard.studies.detection): AUC, ROC, TPR at FPR, Table 1."""

import numpy as np
import pytest
from sklearn.metrics import auc as trapezoid_auc

from jaxguard import detectors
from jaxguard.studies import detection
from tests.helpers import plotted, record_figures


def test_tpr_at_fpr():
    clean = np.arange(100, dtype=np.float64)  # 0 .. 99
    attacked = np.array([50.0, 91.0, 95.5, 99.5, 120.0])
    got = detection.tpr_at_fpr(clean, attacked, (0.01, 0.1, 0.5))
    assert set(got) == {"0.01", "0.1", "0.5"}
    for f, tpr in got.items():
        rho = detectors.threshold_at_fpr(clean, float(f))
        assert np.mean(clean > rho) <= float(f) + 1e-12  # the clean FPR holds
        assert tpr == np.mean(attacked > rho)
    assert got["0.01"] < got["0.5"]


@pytest.fixture(scope="module")
def fitted_and_samples():
    rng = np.random.default_rng(0)
    z_train = rng.normal(size=(200, 6))
    z_test = rng.normal(size=(150, 6))
    z_att = {("brake", 1.0): rng.normal(size=(80, 6)),  # indistinguishable from clean
             ("brake", 3.0): rng.normal(size=(80, 6)) + 6.0}  # far away
    fitted = detectors.fit_detectors(["KNN", "PCA"], z_train)
    return fitted, z_test, z_att


def test_evaluate_rows_and_rocs(fitted_and_samples):
    fitted, z_test, z_att = fitted_and_samples
    rows, rocs = detection.evaluate(fitted, z_test, z_att, fprs=(0.05,), roc_points=10_000)
    assert [(r["detector"], r["attack"], r["eps"]) for r in rows] == [
        (d, "brake", e) for d in ("KNN", "PCA") for e in (1.0, 3.0)]
    for r in rows:
        assert r["n_clean"] == 150 and r["n_attacked"] == 80
        fpr, tpr = rocs[(r["detector"], r["attack"], r["eps"])]
        assert fpr[0] == tpr[0] == 0 and fpr[-1] == tpr[-1] == 1
        assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
        # the AUC is the area under the (unthinned) ROC curve
        assert r["auc"] == pytest.approx(trapezoid_auc(fpr, tpr))
        if r["eps"] == 3.0:
            assert r["auc"] == 1.0 and r["tpr_at_fpr"]["0.05"] == 1.0
        else:
            assert 0.35 < r["auc"] < 0.65 and r["tpr_at_fpr"]["0.05"] < 0.2
    # the score is the detector's own on the scaled samples
    scaler, knn, _ = fitted["KNN"]
    np.testing.assert_allclose(detection.score(fitted, "KNN", z_test),
                               knn.decision_function(scaler.transform(z_test)))


def test_roc_is_thinned(fitted_and_samples):
    fitted, z_test, z_att = fitted_and_samples
    _, rocs = detection.evaluate(fitted, z_test, z_att, fprs=(0.1,), roc_points=12)
    for fpr, tpr in rocs.values():
        assert len(fpr) == len(tpr) <= 12
        assert fpr[0] == 0 and fpr[-1] == 1 and tpr[-1] == 1


def test_write_outputs(fitted_and_samples, tmp_path, monkeypatch):
    fitted, z_test, z_att = fitted_and_samples
    rows, rocs = detection.evaluate(fitted, z_test, z_att, fprs=(0.01, 0.1))
    figs = record_figures(monkeypatch)
    detection.write_outputs(rows, rocs, 3.0, ("brake", "speed"), tmp_path)
    table = (tmp_path / "auc_table.md").read_text().splitlines()
    assert table[:2] == ["| detector | brake | speed |", "|---|---|---|"]
    auc = {r["detector"]: r["auc"] for r in rows if r["eps"] == 3.0}
    assert table[2:] == [f"| {d} | {auc[d]:.3f} | – |" for d in ("KNN", "PCA")]
    assert (tmp_path / "auc_table.csv").read_text().splitlines() == [
        "detector,brake,speed", *(f"{d},{auc[d]}," for d in ("KNN", "PCA"))]
    csv = (tmp_path / "detection.csv").read_text().splitlines()
    assert csv[0] == ("detector,attack,eps,auc,n_clean,n_attacked,tpr_at_fpr_0.01,"
                      "tpr_at_fpr_0.1") and len(csv) == 1 + len(rows)
    # the figures, written, draw the ROC curves at ε = 3 and each detector's AUC against ε
    assert set(figs) == {"roc.png", "auc_vs_eps.png"}
    assert all((tmp_path / name).is_file() for name in figs)
    brake, speed = figs["roc.png"].axes
    assert set(plotted(brake)) == {"KNN", "PCA"} and plotted(speed) == {}  # no speed rows
    for d in ("KNN", "PCA"):
        for got, want in zip(plotted(brake)[d], rocs[(d, "brake", 3.0)], strict=True):
            np.testing.assert_array_equal(got, want)
        x, y = plotted(figs["auc_vs_eps.png"].axes[0])[d]
        assert x.tolist() == [1.0, 3.0]
        assert y.tolist() == [r["auc"] for r in rows if r["detector"] == d]
