import json

import pytest

from experiments import adaptive, evaluate, parity, train


def _fails(main, argv, capsys, *needles):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, err


def test_evaluate_bad_input(capsys, tmp_path):
    _fails(evaluate.main, ["--backend", "carla"], capsys, "invalid choice: 'carla'")
    _fails(evaluate.main, ["--episodes", "0"], capsys, "--episodes must be >= 1, got 0")
    _fails(evaluate.main, ["--policy", str(tmp_path / "x.msgpack")], capsys, "not found")
    _fails(evaluate.main, ["--policy", "fastest"], capsys, "fastest")


def test_train_bad_input(capsys, tmp_path):
    _fails(train.main, ["--gamma", "2", "--run-dir", str(tmp_path)], capsys,
           "gamma must lie in [0, 1], got 2.0")
    _fails(train.main, ["--minibatches", "3", "--run-dir", str(tmp_path)], capsys, "divisible")
    _fails(train.main, ["--backend", "x"], capsys, "invalid choice")
    assert not any(tmp_path.iterdir())  # nothing written before the error


def test_parity_bad_input(capsys):
    _fails(parity.main, ["--policies", "slower,fast"], capsys, "unknown ['fast']")
    _fails(parity.main, ["--highway-episodes", "0"], capsys, "counts must be >= 1")
    _fails(parity.main, ["--highway-episodes", "fast=3"], capsys, "not in --policies")


def test_adaptive_bad_input(capsys, tmp_path):
    out = ["--out", str(tmp_path / "o")]
    _fails(adaptive.main, ["--detectors", "SVM"] + out, capsys, "neither a differentiable")
    _fails(adaptive.main, ["--surrogate-temperature", "0"] + out, capsys, "must be > 0")
    _fails(adaptive.main, ["--eps", "1,-2"] + out, capsys, "must be finite and >= 0")
    _fails(adaptive.main, ["--closed-loop-detectors", "PCA", "--detectors", "KNN"] + out,
           capsys, "--closed-loop-detectors 'PCA'")
    _fails(adaptive.main, ["--closed-loop-lam", "big"] + out, capsys, "a number or 'auto'")
    _fails(adaptive.main, ["--convergence-eps", "0"] + out, capsys, "--convergence-eps")
    _fails(adaptive.main, ["--attacks", "none"] + out, capsys, "'none' has no target")
    assert not (tmp_path / "o").exists()  # nothing written before the error


def test_adaptive_small_run(tmp_path):
    """The whole security evaluation at toy size: every file, every attacker, the convergence
    rows and the closed loop, with success never above the target rate."""
    out = tmp_path / "adv"
    argv = ["--detectors", "KNN", "--eps", "0,1", "--attacks", "brake,speed", "--rows", "8",
            "--clean-episodes", "60", "--train-samples", "40", "--steps", "10",
            "--restarts", "1", "--lams", "0.3", "--closed-loop-episodes", "2",
            "--closed-loop-eps", "1", "--convergence-eps", "1", "--out", str(out)]
    assert adaptive.main(argv) == 0
    for f in ("results.json", "curves.csv", "security_curves.png", "REPORT.md"):
        assert (out / f).stat().st_size > 0, f
    res = json.loads((out / "results.json").read_text())
    got = {(c["attacker"], c["eps"]) for c in res["curves"] if c["attack"] == "all"}
    assert got == {(a, e) for a in adaptive.ATTACKERS for e in (0.0, 1.0)}
    for c in res["curves"]:
        if c["attacker"] != "gaussian_noise":
            assert 0 <= c["success"] <= c["target_rate"] <= 1
    assert [c["budget"] for c in res["convergence"]] == [1, 2, 4]
    assert {(r["attacker"], r["attack"]) for r in res["closed_loop"]} == {
        (a, b) for a in ("plain", "adaptive") for b in ("none", "brake", "speed")}
    assert "Convergence" in (out / "REPORT.md").read_text()


@pytest.mark.parametrize("mod", [adaptive, evaluate, parity, train])
def test_help_documents_every_flag(mod):
    parser = mod.build_parser()
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help and len(action.help) > 5, action.dest
