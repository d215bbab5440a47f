"""Two runs cell by cell against the first one's intervals (jaxguard/studies/compare.py,
experiments/compare_runs.py)."""

import json

from helpers import cli_fails

from experiments import compare_runs
from jaxguard.studies import compare


def _res(rate, stop, auc, bp_rate):
    return {"crash_rate": [{"attack": "speed", "eps": 0.02, "rate": rate, "ci95": [0.45, 0.55]},
                           {"attack": "none", "eps": 0.0, "rate": 0.05, "ci95": None}],
            "guarded": [{"detector": "OCSVM", "calibration": "per_episode", "target": 0.05,
                         "attack": "speed", "eps": 0.02, "crash_rate": 0.4,
                         "crash_rate_ci95": [0.35, 0.45], "stop_rate": stop,
                         "stop_rate_ci95": [0.1, 0.2]}],
            "detection": [{"detector": "KNN", "attack": "speed", "eps": 0.02, "auc": auc}],
            "breaking_point": [{"attack": "speed", "eps50_interp": 0.02,
                                "eps50_interp_ci95": [0.019, 0.021], "crash_rate": bp_rate,
                                "ci95": [0.45, 0.55], "guarded": [], "detection": []}]}


def test_rates_inside_and_outside_the_old_intervals(tmp_path, capsys):
    old = _res(0.5, 0.15, 0.6, 0.5)
    same = compare.within_intervals(old, old)
    assert (same["rates"], same["inside"], same["moved"], same["auc_max_change"]) == (5, 5, 0, 0)
    new = _res(0.56, 0.12, 0.63, 0.5)
    s = compare.within_intervals(old, new)
    assert (s["inside"], s["moved"]) == (4, 2) and abs(s["auc_max_change"] - 0.03) < 1e-12
    assert s["outside"] == [{"row": ["crash_rate", "speed", 0.02], "rate": "rate", "new": 0.56,
                             "old": 0.5, "old_ci95": [0.45, 0.55]}]
    gone = dict(new, guarded=[])
    assert compare.within_intervals(old, gone)["missing"] == [
        ["guarded", "OCSVM", "per_episode", 0.05, "speed", 0.02]]
    for name, res in (("a", old), ("b", old), ("c", new)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(res))
    a, b, c = (str(tmp_path / n) for n in "abc")
    assert compare_runs.main([a, b, "--json", str(tmp_path / "cmp.json")]) == 0
    assert json.loads((tmp_path / "cmp.json").read_text())[0]["inside"] == 5
    assert compare_runs.main([a, c]) == 1
    assert "outside: ['crash_rate', 'speed', 0.02] rate 0.56" in capsys.readouterr().out
    cli_fails(compare_runs.main, [a], capsys, "OLD NEW pairs")
    cli_fails(compare_runs.main, [a, str(tmp_path / "nowhere")], capsys, "results.json")
