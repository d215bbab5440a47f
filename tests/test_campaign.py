"""Batched attacked rollouts and the sweep command line."""

import json

import numpy as np
import pytest

import jaxguard
from experiments import sweep
from jaxguard import campaign
from jaxguard.campaign import Condition


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batched_equals_one_by_one(policy):
    conds = [Condition("none", 0.0), Condition("brake", 2.0), Condition("lane_change", 0.5)]
    together = campaign.run_conditions(policy, conds, 5, slots=2, seed=3, keep_hidden=True)
    for c, rec in zip(conds, together):
        alone = campaign.run_conditions(policy, [c], 5, slots=2, seed=3, keep_hidden=True)[0]
        _same(rec, alone)
    # and the whole thing is reproducible
    _same(together[1], campaign.run_conditions(policy, conds, 5, slots=2, seed=3,
                                               keep_hidden=True)[1])


def test_records(policy):
    conds = [Condition("none", 0.0), Condition("speed", 1.0)]
    clean, speed = campaign.run_conditions(policy, conds, [6, 4], slots=3, keep_hidden=True)
    assert len(clean["crashed"]) == 6 and len(speed["crashed"]) == 4
    assert np.all(np.isnan(clean["target_frac"])) and np.all(clean["mean_delta"] == 0)
    assert np.all((speed["target_frac"] >= 0) & (speed["target_frac"] <= 1))
    assert np.all(speed["mean_delta"] <= 1.0 + 1e-5) and speed["mean_delta"].mean() > 0.5
    assert np.all((clean["length"] >= 1) & (clean["length"] <= 40))
    assert np.all(clean["sample_t"] < clean["length"])
    assert clean["z_sample"].shape == (6, 2 * policy.hidden_size)
    assert np.all(np.abs(clean["z_sample"]) <= 1)  # tanh activations
    # an episode that did not crash ran the full 40 steps
    assert np.all(np.r_[clean["length"], speed["length"]][~np.r_[clean["crashed"],
                                                                 speed["crashed"]]] == 40)
    # a speed attack drives faster than the clean agent
    assert speed["mean_speed"].mean() > clean["mean_speed"].mean()


def test_conditions_and_errors(policy):
    conds = campaign.sweep_conditions(["brake", "speed"], [0, 1.0, 2.0])
    assert [c.name for c in conds] == ["none", "brake@1", "brake@2", "speed@1", "speed@2"]
    with pytest.raises(ValueError, match="unknown attack 'swerve'"):
        Condition("swerve", 1.0)
    with pytest.raises(ValueError, match="eps must be finite and >= 0"):
        Condition("brake", -1.0)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        campaign.run_conditions(policy, conds, 0)


@pytest.mark.parametrize("argv, message", [
    (["--attacks", "swerve"], "unknown attack 'swerve'"),
    (["--eps", "0,-0.5"], "budgets must be finite and >= 0"),
    (["--eps", "0,abc"], "could not convert"),
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--step-size", "0"], "--step-size must be > 0"),
    (["--policy", "nope.msgpack"], "nope"),
])
def test_sweep_bad_flags_fail_before_work(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        sweep.main(argv + ["--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.json").exists()


def test_sweep_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit):
        sweep.main(["--out", str(blocker / "sub")])
    assert "is not a writable folder" in capsys.readouterr().err


SMALL = ["--episodes", "4", "--clean-episodes", "24", "--train-samples", "10", "--eps", "0,1,3",
         "--attacks", "brake,lane_change", "--slots", "2", "--detectors", "KNN,PCA",
         "--guard-detectors", "KNN", "--no-progress"]


def _numbers(res):
    return {k: res[k] for k in ("crash_rate", "detection", "guarded")}


def test_sweep_small_run(tmp_path):
    out = tmp_path / "sw"
    assert sweep.main(SMALL + ["--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res) >= {"meta", "crash_rate", "detection", "guarded"}
    assert {"backend", "policy", "episodes", "seed", "wall_s", "versions"} <= set(res["meta"])
    cells = {(r["attack"], r["eps"]): r for r in res["crash_rate"]}
    assert set(cells) == {("none", 0.0), ("brake", 0.0), ("brake", 1.0), ("brake", 3.0),
                          ("lane_change", 0.0), ("lane_change", 1.0), ("lane_change", 3.0)}
    for (a, e), r in cells.items():
        assert r["episodes"] == (24 if e == 0 else 4)
        assert 0 <= r["ci95"][0] <= r["rate"] <= r["ci95"][1] <= 1
    assert cells[("brake", 0.0)]["same_as"] == "none"
    assert cells[("brake", 0.0)]["crashes"] == cells[("none", 0.0)]["crashes"]
    det = {(r["detector"], r["attack"], r["eps"]) for r in res["detection"]}
    assert det == {(d, a, e) for d in ("KNN", "PCA") for a in ("brake", "lane_change")
                   for e in (1.0, 3.0)}
    for r in res["detection"]:
        assert 0 <= r["auc"] <= 1 and set(r["tpr_at_fpr"]) == {"0.01", "0.05", "0.1"}
        assert r["n_clean"] == 14 and r["n_attacked"] == 4
    g = res["guarded"]
    assert {(r["fpr"], r["attack"]) for r in g} >= {(0.1, "none"), (0.001, "lane_change")}
    for r in g:
        assert {"detector", "fpr", "attack", "eps", "episodes", "crash_rate", "stop_rate"} <= set(r)
        assert r["crash_rate"] <= r["crash_rate_unguarded"]  # the guard never adds a crash
        assert r["crash_rate"] + r["stop_rate"] <= 1 + 1e-12
    csv = (out / "crash_rate.csv").read_text().splitlines()
    assert csv[0].startswith("attack,eps,episodes,crashes,rate") and len(csv) == 8
    for name in ("crash_rate.png", "roc.png", "auc_vs_eps.png", "guarded.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    for name in ("detection.csv", "guarded.csv", "auc_table.md", "auc_table.csv", "REPORT.md"):
        assert (out / name).stat().st_size > 0, name
    report = (out / "REPORT.md").read_text()
    assert "envpool" in report and "seed 0" in report and "Crash rate" in report

    # Started again on the finished folder: everything comes from the cache, same numbers.
    assert sweep.main(SMALL + ["--out", str(out)]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["meta"]["resumed"] and _numbers(again) == _numbers(res)


def test_sweep_resume_after_kill_and_refuse_changes(tmp_path, capsys):
    import subprocess
    import sys
    import time

    killed, whole = tmp_path / "killed", tmp_path / "whole"
    cmd = [sys.executable, "-m", "experiments.sweep", *SMALL]
    proc = subprocess.Popen(cmd + ["--out", str(killed)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    marker = killed / "cache" / "group_none.npz"
    deadline = time.time() + 300
    while not marker.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    proc.kill()
    proc.wait()
    assert marker.exists() and not (killed / "results.json").exists()
    assert sweep.main(SMALL + ["--out", str(killed)]) == 0
    assert sweep.main(SMALL + ["--out", str(whole)]) == 0
    a = json.loads((killed / "results.json").read_text())
    b = json.loads((whole / "results.json").read_text())
    assert a["meta"]["resumed"] and not b["meta"]["resumed"]
    assert _numbers(a) == _numbers(b)
    # another configuration in the same folder is refused, and nothing is overwritten
    before = (whole / "results.json").read_bytes()
    with pytest.raises(SystemExit) as e:
        sweep.main(SMALL + ["--out", str(whole), "--seed", "1"])
    assert e.value.code == 2
    assert "another configuration" in capsys.readouterr().err
    assert (whole / "results.json").read_bytes() == before
