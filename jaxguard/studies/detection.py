"""The paper's detection experiment (Table 1, Figure 2) and AUC against ε.

One uniformly random step of each episode gives one sample, the hidden state z1 ‖ z2 of the
observation the agent received (``docs/protocol.md``). The paper split one set of clean
episodes into 500 training and 1000 test samples; here they come from disjoint seed streams
(:mod:`jaxguard.seeds`): the training samples from the ``detector_fit`` stream's drives (the
sweep's ``train_samples``), the clean test samples from the ``evaluation`` stream's (its
``clean_episodes``). A StandardScaler is fitted on the training samples only, and every
detector on the scaled training samples (``jaxguard.detectors.fit_detectors``). Each detector
then scores the clean test samples and every attack's samples: higher score = more anomalous,
so an attacked sample is the positive class of the AUC, the ROC curve and the TPR at a
threshold set on the clean test scores.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from sklearn.metrics import roc_auc_score, roc_curve

from jaxguard import detectors
from jaxguard.reports import sweep as report

# ``{name: (scaler, fitted detector, ...)}``, as ``detectors.fit_detectors`` or
# ``pipeline.fit_detectors`` return
Fitted = dict[str, tuple]


def score(fitted: Fitted, name: str, z: np.ndarray) -> np.ndarray:
    """Detector ``name``'s anomaly scores ``(n,)`` of the hidden states ``z: (n, 2H)``."""
    scaler, det = fitted[name][:2]
    return np.asarray(det.decision_function(scaler.transform(z)), np.float64)


def tpr_at_fpr(clean_scores: np.ndarray, attack_scores: np.ndarray,
               fprs: Sequence[float]) -> dict[str, float]:
    """``{f"{fpr:g}": TPR}`` with the threshold at the (1 − FPR) quantile of the clean test
    scores, for each rate of ``fprs`` (the sweep's: ``SweepConfig.fprs``)."""
    out = {}
    for f in fprs:
        rho = detectors.threshold_at_fpr(clean_scores, f)
        out[f"{f:g}"] = float(np.mean(attack_scores > rho))
    return out


def evaluate(fitted: Fitted, z_test_clean: np.ndarray,
             z_attacked: dict[tuple[str, float], np.ndarray], fprs: Sequence[float],
             roc_points: int = 200) -> tuple[list[dict], dict]:
    """Detection rows (one per detector × attack × ε: AUC, TPR at each FPR, sample counts) and
    ROC curves ``{(detector, attack, eps): (fpr, tpr)}``, thinned to at most ``roc_points``."""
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


# The detection experiment's files are the sweep's report's (jaxguard.reports.sweep); the names
# stay here.
detection_csv_rows = report.detection_csv_rows
write_outputs = report.write_detection
