"""Markdown tables (jaxguard.tables)."""

from jaxguard import metrics, tables


def test_percentages_and_intervals():
    assert tables.pct(0.1234) == "12.3" and tables.pct(1.0) == "100.0"
    lo, hi = metrics.wilson_interval(3, 40)
    assert tables.ci((lo, hi)) == f"[{100 * lo:.1f}, {100 * hi:.1f}]" == "[2.6, 19.9]"
    assert tables.pct_ci(3 / 40, (lo, hi)) == "7.5 [2.6, 19.9]"


def test_markdown():
    assert tables.markdown(["a", "b", "c"], [["1", "2", "3"]]) == [
        "| a | b | c |", "|---|---|---|", "| 1 | 2 | 3 |"]


def _crash(attack, eps, k, n):
    return {"attack": attack, "eps": eps, "rate": k / n, "ci95": list(metrics.wilson_interval(k, n))}


def test_crash_table_marks_missing_cells():
    rows = [_crash("brake", 0.0, 1, 10), _crash("brake", 1.0, 5, 10), _crash("speed", 0.0, 1, 10)]
    assert tables.crash_table(rows, ["brake", "speed"], [0, 1.0]) == [
        "| attack | ε = 0 | ε = 1 |", "|---|---|---|",
        "| brake | 10.0 [1.8, 40.4] | 50.0 [23.7, 76.3] |",
        "| speed | 10.0 [1.8, 40.4] | – |"]


def test_auc_and_detection_tables():
    rows = [{"detector": "KNN", "attack": "brake", "eps": 3.0, "auc": 0.98765,
             "tpr_at_fpr": {"0.01": 0.5, "0.1": 0.875}},
            {"detector": "KNN", "attack": "brake", "eps": 1.0, "auc": 0.6,
             "tpr_at_fpr": {"0.01": 0.0, "0.1": 0.1}},
            {"detector": "PCA", "attack": "speed", "eps": 3.0, "auc": 0.5,
             "tpr_at_fpr": {"0.01": 0.0, "0.1": 0.25}}]
    assert tables.auc_table(rows, 3.0, ["brake", "speed"]) == [
        "| detector | brake | speed |", "|---|---|---|",
        "| KNN | 0.988 | – |", "| PCA | – | 0.500 |"]
    got = tables.detection_table(rows, 3.0, ["brake", "speed"], [0.01, 0.1])
    assert got[0] == ("| detector | brake AUC | speed AUC | brake TPR@0.01 | brake TPR@0.1 | "
                      "speed TPR@0.01 | speed TPR@0.1 |")
    assert got[1] == "|---|" + "---|" * 6
    assert got[2:] == ["| KNN | 0.988 | – | 0.50 | 0.88 | – | – |",
                       "| PCA | – | 0.500 | – | – | 0.00 | 0.25 |"]


def test_guarded_table():
    rows = [{"attack": a, "eps": e, "crash_rate_unguarded": u, "crash_rate": g}
            for a, e, u, g in (("brake", 0.0, 0.05, 0.0), ("brake", 2.0, 0.5, 0.125))]
    assert tables.guarded_table(rows, ["brake"], [0, 2.0]) == [
        "| attack | ε = 0 | ε = 2 |", "|---|---|---|", "| brake | 5.0 → 0.0 | 50.0 → 12.5 |"]


def _bp():
    """Two attacks' breaking points: one with 2·ε50 beyond the grid, one that never breaks."""
    det = [{"detector": "MCD", "eps": e, "auc": a, "tpr_at_fpr": {"0.01": t}}
           for e, a, t in ((0.02, 0.6, 0.02), (0.04, 0.71, 0.04))]
    guard = [{"detector": "MCD", "calibration": "per_episode", "target": 0.05, "eps": e,
              "crash_rate": c, "crash_rate_unguarded": u, "clean_stop_rate": 0.056,
              "clean_stop_ci95": [0.043, 0.072]} for e, c, u in ((0.02, 0.4, 0.5),
                                                                 (0.04, 0.1, 0.97))]
    return [{"attack": "speed", "eps50": 0.02, "crash_rate": 0.507, "ci95": [0.476, 0.538],
             "eps50_x2": 0.04, "crash_rate_x2": 0.966, "ci95_x2": [0.953, 0.976],
             "x2_in_grid": False, "detection": det, "guarded": guard, "note": None},
            {"attack": "brake", "eps50": None, "note": "no budget crashes more than 50 %",
             "detection": [], "guarded": []}]


def test_breaking_point_tables():
    assert tables.breaking_table(_bp())[2:] == [
        ("| speed | 0.02 | 50.7 [47.6, 53.8] | 0.04 (beyond the grid: run for it) | "
        "96.6 [95.3, 97.6] |"),
        "| brake | – | no budget crashes more than 50 % | – | – |"]
    assert tables.breaking_detection_table(_bp(), 0.01) == [
        "| detector | speed ε50 = 0.02 | speed 2·ε50 = 0.04 |", "|---|---|---|",
        "| MCD | 0.600 (0.02) | 0.710 (0.04) |"]
    assert tables.breaking_guard_table(_bp())[2:] == [
        "| MCD | per-episode α = 5 % | 5.6 [4.3, 7.2] | 50.0 → 40.0 | 97.0 → 10.0 |"]


def test_guard_rule_tables():
    assert tables.rule_label("per_step", 0.001) == "per-step FPR 0.1 %"
    assert tables.rule_label("per_episode", 0.05) == "per-episode α = 5 %"
    assert tables.rule_label("cusum", 0.1) == "cusum α = 10 %"
    rows = [{"detector": "KNN", "calibration": c, "target": t, "attack": a, "eps": e,
             "clean_stop_rate": s, "clean_stop_ci95": [s / 2, 2 * s], "realised_step_fpr": f,
             "calibration_samples": n, "crash_rate": k}
            for c, t, s, f, n in (("per_step", 0.01, 0.25, 0.0092, 15689),
                                  ("per_episode", 0.05, 0.05, 0.0015, 400))
            for a, e, k in (("none", 0.0, 0.04), ("speed", 3.0, 0.0), ("brake", 3.0, 0.125))]
    assert tables.guard_rules_table(rows, ["brake", "speed", "lane_change"], 3.0)[2:] == [
        "| KNN | per-step FPR 1 % | 25.0 [12.5, 50.0] | 0.92 | 15689 steps | 12.5 | 0.0 | – |",
        "| KNN | per-episode α = 5 % | 5.0 [2.5, 10.0] | 0.15 | 400 drives | 12.5 | 0.0 | – |"]
    det = [{"detector": "MCD", "attack": a, "eps": e, "auc": 0.5 + e, "tpr_at_fpr": {"0.01": e}}
           for a in ("speed", "lane_change") for e in (0.02, 0.05, 3.0)]
    assert tables.detection_table_at(det, {"speed": 0.02, "lane_change": 0.05}, [0.01]) == [
        ("| detector | speed AUC (ε = 0.02) | lane_change AUC (ε = 0.05) | speed TPR@0.01 | "
        "lane_change TPR@0.01 |"), "|---|---|---|---|---|",
        "| MCD | 0.520 | 0.550 | 0.02 | 0.05 |"]
