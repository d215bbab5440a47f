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
