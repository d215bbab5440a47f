"""The sweep study (jaxguard.studies.sweep) and its command line (experiments/sweep.py)."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import sweep as sweep_cli
from jaxguard import cli, detectors, files
from jaxguard.policy import SHIPPED_POLICY
from jaxguard.studies import detection, sweep
from jaxguard.studies.sweep import ConfigError, SweepConfig

# --------------------------------------------------------------------------- the config


def test_every_field_is_documented_and_has_its_flag():
    docs = cli.field_docs(SweepConfig)
    fields = [f.name for f in dataclasses.fields(SweepConfig)]
    assert set(docs) == set(fields), set(fields) - set(docs)
    parser = sweep_cli.build_parser()
    for f in dataclasses.fields(SweepConfig):
        if f.name == "policy_sha256":  # set from the policy file, not a flag
            continue
        default = parser.get_default(f.name)
        if f.name in sweep_cli.DETECTOR_FLAGS:  # a word on the command line
            assert default == sweep_cli.DETECTOR_FLAGS[f.name]
        else:  # one place for every default: the field's
            assert default == f.default, f.name
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help and len(action.help) > 5, action.dest


def test_command_line_builds_the_config():
    parser = sweep_cli.build_parser()
    args = parser.parse_args(["--eps", "0,2", "--attacks", "speed", "--no-random-start",
                              "--relative-step", "--slots", "3", "--workers", "2",
                              "--detectors", "all", "--guard-detectors", "none",
                              "--guard-fprs", "0.2"])
    lists = {n: sweep_cli.detector_words(parser, n, getattr(args, n))
             for n in sweep_cli.DETECTOR_FLAGS}
    cfg = cli.dataclass_from_args(SweepConfig, args, **lists)
    assert cfg.eps == (0.0, 2.0) and cfg.attacks == ("speed",)
    assert not cfg.random_start and cfg.relative_step and cfg.slots == 3 and cfg.workers == 2
    assert cfg.detectors == tuple(detectors.NAMES) and cfg.guard_detectors == ()
    assert cfg.guard_fprs == (0.2,) and cfg.episodes == SweepConfig.episodes
    assert cfg.pgd.random_start is False and cfg.pgd.relative_step is True


def test_identity_and_resolved_slots():
    cfg = SweepConfig(episodes=10, clean_episodes=20, eps=(0.0, 1.0), workers=3)
    ident = cfg.identity()
    assert "workers" not in ident and ident["eps"] == [0.0, 1.0]
    assert cfg == dataclasses.replace(cfg, workers=1)  # workers change no number
    # 1 clean + 3 attacks x 1 eps > 0 = 4 conditions; envpool: ~1024 slots in all, capped at
    # the episodes needed
    assert cfg.resolved().slots == 20
    assert SweepConfig(episodes=1000).resolved().slots == -(-1024 // 19)  # 1 + 3 x 6
    assert SweepConfig(slots=5).resolved().slots == 5
    assert SweepConfig(backend="highway-env", episodes=10).resolved().slots == 4


@pytest.mark.parametrize("change, field, message", [
    ({"eps": ()}, "eps", " is empty"),
    ({"eps": (0.0, float("inf"))}, "eps", "budgets must be finite"),
    ({"eps": (1.0, 1.0)}, "eps", "duplicate budgets"),
    ({"attacks": ("none",)}, "attacks", "'none' is always run"),
    ({"attacks": ("swerve",)}, "attacks", "unknown attack 'swerve'"),
    ({"attacks": ("brake", "brake")}, "attacks", "duplicate attacks"),
    ({"detectors": ("KNN", "SVM")}, "detectors", "unknown detector(s) ['SVM']"),
    ({"guard_fprs": (0.1, 1.0)}, "guard_fprs", "rates must lie in (0, 1), got [1.0]"),
    ({"slots": -1}, "slots", " must be >= 0, got -1"),
    ({"workers": 0}, "workers", " must be >= 1, got 0"),
    ({"detectors": ("KNN",), "train_samples": 30, "clean_episodes": 30}, "train_samples",
     "must lie in (0, clean_episodes = 30), got 30"),
    ({"detectors": ("KNN",), "detect_eps": 0.7}, "detect_eps", "must be one of the budgets"),
    ({"step_size": float("nan")}, "step_size", "must be > 0"),
    ({"backend": "carla"}, "backend", "'carla' is not one of"),
])
def test_validate_names_the_field(change, field, message):
    with pytest.raises(ConfigError) as e:
        sweep.validate(dataclasses.replace(SweepConfig(), **change))
    assert e.value.field == field and message in str(e.value)
    assert str(e.value).startswith(field)


def test_validate_checks_only_what_is_used():
    # without detectors, detect_eps and train_samples are not used, so not checked
    cfg = SweepConfig(detect_eps=0.7, train_samples=10**6)
    assert sweep.validate(cfg) is cfg


# --------------------------------------------------------------------------- the command line


@pytest.mark.parametrize("argv, message", [
    (["--attacks", "swerve"], "unknown attack 'swerve'"),
    (["--attacks", "brake,none"], "--attacks: 'none' is always run"),
    (["--eps", "0,-0.5"], "--eps: budgets must be finite and >= 0"),
    (["--eps", "0,abc"], "could not convert"),
    (["--eps", ","], "--eps is empty"),
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--step-size", "0"], "--step-size must be > 0"),
    (["--clean-episodes", "1"], "--clean-episodes must be >= 2, got 1"),
    (["--detectors", "KNN,SVM"], "--detectors: unknown detector(s) ['SVM']"),
    (["--guard-detectors", " , "], "--guard-detectors is empty"),
    (["--fprs", "0.5,2"], "--fprs: rates must lie in (0, 1), got [2.0]"),
    (["--detect-eps", "0.7"], "--detect-eps 0.7 must be one of the budgets > 0 in eps"),
    (["--train-samples", "1500"], "--train-samples must lie in (0, clean_episodes = 1500)"),
    (["--backend", "carla"], "invalid choice: 'carla'"),
    (["--compare", "missing.json"], "--compare 'missing.json' is not a readable results.json"),
    (["--policy", "nope.msgpack"], "nope"),
])
def test_bad_flags_fail_before_work(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(argv + ["--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.json").exists()
    assert not (tmp_path / "o" / "config.json").exists()


def test_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(["--out", str(blocker / "sub")])
    assert e.value.code == 2
    assert "--out" in (err := capsys.readouterr().err) and "is not a writable folder" in err


# --------------------------------------------------------------------------- small runs


SMALL = ["--episodes", "4", "--clean-episodes", "24", "--train-samples", "10", "--eps", "0,1,3",
         "--attacks", "brake,lane_change", "--slots", "2", "--detectors", "KNN,PCA",
         "--guard-detectors", "KNN", "--no-progress"]


def _numbers(res):
    return {k: res[k] for k in ("crash_rate", "detection", "guarded")}


def test_small_run(tmp_path):
    out = tmp_path / "sw"
    assert sweep_cli.main(SMALL + ["--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res) >= {"meta", "crash_rate", "detection", "guarded"}
    assert {"backend", "policy", "episodes", "seed", "wall_s", "versions"} <= set(res["meta"])
    assert res["meta"]["config"] == json.loads((out / "config.json").read_text())
    assert res["meta"]["policy_sha256"] == files.sha256(SHIPPED_POLICY)

    # crash rows are the cached records' counts, ε = 0 cells the clean run
    (clean,), _ = files.load_records(out / "cache" / "group_none.npz")
    groups = {a: files.load_records(out / "cache" / f"group_{a}.npz")[0]
              for a in ("brake", "lane_change")}
    cells = {(r["attack"], r["eps"]): r for r in res["crash_rate"]}
    assert set(cells) == {("none", 0.0), ("brake", 0.0), ("brake", 1.0), ("brake", 3.0),
                          ("lane_change", 0.0), ("lane_change", 1.0), ("lane_change", 3.0)}
    for (a, e), r in cells.items():
        rec = clean if e == 0 else groups[a][[1.0, 3.0].index(e)]
        assert r["episodes"] == len(rec["crashed"]) == (24 if e == 0 else 4)
        assert r["crashes"] == int(rec["crashed"].sum())
        assert 0 <= r["ci95"][0] <= r["rate"] <= r["ci95"][1] <= 1
        assert r["same_as"] == ("none" if e == 0 and a != "none" else None)

    det = {(r["detector"], r["attack"], r["eps"]) for r in res["detection"]}
    assert det == {(d, a, e) for d in ("KNN", "PCA") for a in ("brake", "lane_change")
                   for e in (1.0, 3.0)}
    for r in res["detection"]:
        assert 0 <= r["auc"] <= 1 and set(r["tpr_at_fpr"]) == {"0.01", "0.05", "0.1"}
        assert r["n_clean"] == 14 and r["n_attacked"] == 4

    # The guard: ρ is the (1 − FPR) quantile of the refitted detector's clean test scores,
    # and a clean episode is stopped exactly when its highest score exceeded ρ.
    (stage_a,), _ = files.load_records(out / "cache" / "clean.npz")
    z_train, z_test = detection.split_clean(stage_a["z_sample"], 10, 0)
    knn = detectors.fit_detectors(["KNN"], z_train, 0)
    s = detection.score(knn, "KNN", z_test)
    g = [r for r in res["guarded"] if r["detector"] == "KNN"]
    assert {(r["fpr"], r["attack"], r["eps"]) for r in g} == {
        (f, a, e) for f in (0.001, 0.01, 0.1) for a, e in cells}
    for f_i, fpr in enumerate((0.001, 0.01, 0.1)):
        c = next(r for r in g if r["fpr"] == fpr and r["attack"] == "none")
        rho = np.float32(detectors.threshold_at_fpr(s, fpr))
        assert c["rho"] == pytest.approx(float(rho), rel=1e-6)
        stopped = clean["max_score"][:, 0] > c["rho"]
        assert c["stop_rate"] == pytest.approx(stopped.mean())
        assert c["crash_rate"] == pytest.approx((clean["crashed"] & ~stopped).mean())
    for r in g:  # a lower ρ (higher FPR) stops at least as many episodes, in every cell
        higher = [q for q in g if q["attack"] == r["attack"] and q["eps"] == r["eps"]
                  and q["fpr"] > r["fpr"]]
        assert all(q["stop_rate"] >= r["stop_rate"] for q in higher)

    csv = (out / "crash_rate.csv").read_text().splitlines()
    assert csv[0].startswith("attack,eps,episodes,crashes,rate") and len(csv) == 8
    for name in ("crash_rate.png", "roc.png", "auc_vs_eps.png", "guarded.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    for name in ("detection.csv", "guarded.csv", "auc_table.md", "auc_table.csv", "REPORT.md"):
        assert (out / name).stat().st_size > 0, name
    report = (out / "REPORT.md").read_text()
    assert "envpool" in report and "seed 0" in report and "Crash rate" in report
    assert "| KNN |" in report and "### KNN, per-step FPR 10 %" in report

    # Started again on the finished folder: everything comes from the cache, same numbers.
    assert sweep_cli.main(SMALL + ["--out", str(out)]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["meta"]["resumed"] and not res["meta"]["resumed"]
    assert _numbers(again) == _numbers(res)


def test_resume_after_kill_and_refuse_changes(tmp_path, capsys):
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
    assert sweep_cli.main(SMALL + ["--out", str(killed)]) == 0
    assert sweep_cli.main(SMALL + ["--out", str(whole)]) == 0
    a = json.loads((killed / "results.json").read_text())
    b = json.loads((whole / "results.json").read_text())
    assert a["meta"]["resumed"] and not b["meta"]["resumed"]
    assert _numbers(a) == _numbers(b)
    # another configuration in the same folder is refused, and nothing is overwritten
    before = (whole / "results.json").read_bytes()
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(SMALL + ["--out", str(whole), "--seed", "1"])
    assert e.value.code == 2
    assert "another configuration" in (err := capsys.readouterr().err) and "'seed': (0, 1)" in err
    assert (whole / "results.json").read_bytes() == before
    # the library refuses it too, before running anything
    with pytest.raises(sweep.ConfigMismatch):
        sweep.run(SweepConfig(**{**a["meta"]["config"], "seed": 1}), None, whole)


def test_a_custom_attack_is_used_and_names_the_run(tmp_path):
    """A no-op attacker given to the sweep drives exactly like the clean agent (same seeds and
    slots), and its name keeps its folder apart from the paper's attacker."""
    import jaxguard

    policy = jaxguard.load_policy()
    cfg = SweepConfig(episodes=6, clean_episodes=6, eps=(0.0, 2.0), attacks=("lane_change",),
                      slots=2)

    def no_op(model, obs, target, eps, keys):
        return obs

    with pytest.raises(ValueError, match="needs an attack_name"):
        sweep.run(cfg, policy, tmp_path / "x", attack=no_op)
    res = sweep.run(cfg, policy, tmp_path / "noop", attack=no_op, attack_name="no-op",
                    progress=False)
    assert res["meta"]["config"]["attack_fn"] == "no-op"
    assert "Attack `no-op`" in (tmp_path / "noop" / "REPORT.md").read_text()
    (clean,), _ = files.load_records(tmp_path / "noop" / "cache" / "group_none.npz")
    (attacked,), _ = files.load_records(tmp_path / "noop" / "cache" / "group_lane_change.npz")
    for k in ("crashed", "length", "mean_speed", "return", "seed", "slot"):
        np.testing.assert_array_equal(attacked[k], clean[k], err_msg=k)
    assert np.all(attacked["mean_delta"] == 0)
    with pytest.raises(sweep.ConfigMismatch, match="attack_fn"):
        sweep.run(cfg, policy, tmp_path / "noop", progress=False)
