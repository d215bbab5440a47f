"""The security study (jaxguard/studies/security.py) and its command line: the config's checks,
the attack states, the strongest attacker's bookkeeping against an independent reference, and
the whole study at toy size through ``python -m experiments.adaptive``."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states, cli_fails, plotted, record_figures

import jaxguard
from experiments import adaptive as adaptive_cli
from jaxguard import attacked_rollouts, attacks, detectors, envs, files, guard, seeds
from jaxguard.reports import security as security_report
from jaxguard.studies import cache as cache_lib
from jaxguard.studies import pipeline, security
from jaxguard.studies.security import SecurityConfig

ROOT = Path(__file__).resolve().parents[1]


def _fails(argv, capsys, *needles):
    return cli_fails(adaptive_cli.main, argv, capsys, *needles)


def test_adaptive_bad_input(capsys, tmp_path):
    out = ["--out", str(tmp_path / "o")]
    _fails(["--detectors", "SVM"] + out, capsys, "--detectors: unknown detector(s) ['SVM']")
    _fails(["--lams", "0.3,-1"] + out, capsys, "--lams: weights must be finite and >= 0")
    _fails(["--surrogate-temperature", "0"] + out, capsys, "must be > 0")
    _fails(["--eps", "1,-2"] + out, capsys, "must be finite and >= 0")
    _fails(["--closed-loop-detectors", "PCA", "--detectors", "KNN"] + out,
           capsys, "--closed-loop-detectors 'PCA'")
    _fails(["--closed-loop-lam", "big"] + out, capsys, "a number or 'auto'")
    _fails(["--convergence-eps", "0"] + out, capsys, "--convergence-eps")
    _fails(["--attacks", "none"] + out, capsys, "'none' has no target")
    _fails(["--eps", "1,x"] + out, capsys, "--eps '1,x'")
    _fails(["--eps", ""] + out, capsys, "--eps is empty")
    _fails(["--train-samples", "1"] + out, capsys, "--train-samples must be >= 2, got 1")
    _fails(["--calibration-episodes", "24"] + out, capsys,
           "--calibration-episodes 24: per-step rho at --fpr 0.01 needs 10/fpr clean steps, "
           "at least 25 drives")
    _fails(["--calibration-episodes", "98", "--closed-loop-alpha", "0.01"] + out, capsys,
           "at --closed-loop-alpha 0.01 needs at least (1 - alpha)/alpha = 99 calibration drives")
    _fails(["--closed-loop-alpha", "1"] + out, capsys, "--closed-loop-alpha must lie in (0, 1)")
    _fails(["--executor", "dask"] + out, capsys, "--executor must be one of local, ray")
    _fails(["--ray-address", "auto"] + out, capsys, "--ray-address needs --executor ray")
    _fails(["--executor", "ray", "--ray-address", "127.0.0.1:9"] + out, capsys,
           "cannot reach the Ray cluster")
    _fails(["--policy", str(tmp_path / "x.msgpack")] + out, capsys, "not found")
    assert not (tmp_path / "o").exists()  # nothing written before the error


def test_config_normalises_and_checks():
    cfg = SecurityConfig(eps=[0, 1], lams=[1], detectors=["KNN"], closed_loop_lam="0.5")
    assert cfg.eps == (0.0, 1.0) and isinstance(cfg.eps[0], float) and cfg.lams == (1.0,)
    assert cfg.closed_loop_lam == 0.5 and cfg.closed_loop_guards == ("KNN",)
    assert SecurityConfig(detectors=("KNN", "PCA"), closed_loop_detectors=("PCA",)
                          ).closed_loop_guards == ("PCA",)
    # the closed-loop guards need not be attacked when there is no closed loop
    SecurityConfig(detectors=("KNN",), closed_loop_detectors=("PCA",), closed_loop_episodes=0)
    with pytest.raises(ValueError, match="fpr must lie in"):
        SecurityConfig(fpr=1.0)
    with pytest.raises(ValueError, match="rows must be >= 1, got 0"):
        SecurityConfig(rows=0)
    with pytest.raises(ValueError, match="chunk must be >= 1, got 0"):
        SecurityConfig(chunk=0)
    # chunks change the attacked rows' last bits: a chunked study is another cache identity,
    # one batch per call (the default) the identity studies had before chunking existed
    assert "chunk" not in SecurityConfig().identity()
    assert SecurityConfig(chunk=352).identity()["chunk"] == 352
    assert SecurityConfig(chunk=352).engine == {"block": None, "chunk": 352}


def test_help_keeps_every_flag():
    flags = {s for a in adaptive_cli.build_parser()._actions for s in a.option_strings}
    assert flags >= {"--policy", "--detectors", "--surrogate-temperature", "--eps", "--attacks",
                     "--rows", "--clean-episodes", "--train-samples", "--fpr", "--lams",
                     "--steps", "--restarts", "--step-size", "--closed-loop-episodes",
                     "--closed-loop-eps", "--closed-loop-detectors", "--closed-loop-lam",
                     "--convergence-eps", "--seed", "--out", "--calibration-episodes",
                     "--closed-loop-alpha", "--allow-seed-overlap"}


def test_defaults_are_the_fine_grid():
    """The study's defaults are the operating points' fine grid and a step scaled to the
    budget; the help names the grid, and the docs give the flags that bring back the coarse
    grid of experiments/results/adaptive/, which do give back the earlier defaults."""
    cfg = SecurityConfig()
    assert cfg.eps == pipeline.FINE_EPS == (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 3.0)
    assert cfg.relative_step and cfg.step_size == 0.05
    assert cfg.closed_loop_eps == (0.02, 0.05, 0.1) and cfg.convergence_eps == (0.05, 1.0)
    assert all(e in cfg.eps for e in cfg.convergence_eps)
    helptext = " ".join(adaptive_cli.build_parser().format_help().split())
    assert "under paper the fine grid of the operating points 0,0.01,0.02,0.05,0.1,0.2,0.5,1,3" \
        in helptext
    world = SecurityConfig(threat="perception")  # a threat model in metres and m/s: its grids
    assert world.eps == pipeline.WORLD_EPS and world.closed_loop_eps == (0.5, 1.0, 2.0)
    assert "threat" not in cfg.identity() and world.identity()["threat"] == "perception"
    assert "--relative-step, --no-relative-step" in helptext
    old = adaptive_cli.build_parser().parse_args(security.OLD_GRID_FLAGS.split())
    assert old.eps == (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0) and old.step_size == 0.1
    assert old.relative_step is False and old.closed_loop_eps == (1.0, 2.0, 3.0)
    assert old.convergence_eps == (1.0, 3.0)
    docs = {f: " ".join((ROOT / "docs" / f).read_text().split())
            for f in ("attacks.md", "reproducing.md")}
    assert security.OLD_GRID_FLAGS in docs["reproducing.md"]
    for text in docs.values():
        assert "0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 3" in text and "ε50" in text


def _curve(det, attacker, eps, success, target_rate=None):
    return {"detector": det, "attacker": attacker, "attack": "all", "eps": eps,
            "success": success, "target_rate": success if target_rate is None else target_rate}


def test_eps50_is_the_first_budget_over_half():
    """ε50 on constructed curves with a known answer: the smallest budget whose success
    exceeds 50 % (strictly: 0.5 itself does not count, and a later dip does not matter), None
    with a note naming the grid's best where none does; the bare policy's row reads the plain
    attacker's target rate, and the long check its own rows."""
    assert pipeline.eps50([(0.0, 0.0), (0.01, 0.5), (0.02, 0.51), (0.05, 0.9)])[:2] == (0.02, 0.51)
    assert pipeline.eps50([(0.1, 0.7), (0.05, 0.6), (0.0, 0.0)])[:2] == (0.05, 0.6)  # any order
    assert pipeline.eps50([(0.0, 0.0), (1.0, 0.5)]).eps is None
    grid = (0.0, 0.01, 0.02, 0.05)
    curves = [_curve("KNN", "plain", e, s, t) for e, s, t in
              zip(grid, (0, 0.1, 0.2, 0.3), (0, 0.4, 0.8, 1.0))]
    curves += [_curve("KNN", "adaptive", e, s) for e, s in zip(grid, (0, 0.3, 0.6, 0.4))]
    curves += [_curve("KNN", "gaussian_noise", e, 1.0) for e in grid]  # a control: left out
    curves += [{**_curve("KNN", "adaptive", 0.01, 1.0), "attack": "speed"}]  # not pooled
    bp = security.breaking_points(curves, [{"eps": e, "target_rate": t}
                                           for e, t in zip(grid, (0, 0.2, 0.3, 0.45))])
    by = {(r["detector"], r["attacker"]): r for r in bp}
    assert set(by) == {("KNN", "plain"), ("KNN", "adaptive"), ("none", "plain"),
                       ("none", "bare_policy_long")}
    assert (by["KNN", "adaptive"]["eps50"], by["KNN", "adaptive"]["rate"]) == (0.02, 0.6)
    assert by["KNN", "adaptive"]["note"] is None
    plain = by["KNN", "plain"]
    assert plain["eps50"] is None and plain["rate"] is None
    assert plain["note"] == "no budget of the grid exceeds 50 % (the most: 30.0 % at eps = 0.05)"
    bare = by["none", "plain"]
    assert (bare["measure"], bare["eps50"], bare["rate"]) == ("target_rate", 0.02, 0.8)
    assert by["none", "bare_policy_long"]["eps50"] is None
    md = "\n".join(security_report.breaking_point_markdown({"breaking_point": bp},
                                                            security.ATTACKERS))
    assert "| KNN | – | 0.02 (60 %) |" in md
    assert "the paper's PGD ('plain') 0.02 (80 %)" in md and "KNN, plain: no budget" in md


# --------------------------------------------------------------------------- the pieces


@pytest.fixture(scope="module")
def states():
    pol = jaxguard.load_policy()
    obs = clean_driving_states(pol, 64, 11, 4)  # 256 clean driving states
    z = np.asarray(pol.hidden(jnp.asarray(obs)))
    (scaler, det, _), = detectors.fit_detectors(["KNN"], z[:128]).values()
    # 128 held-out states as 128 one-step calibration drives: 10/fpr = 100 steps suffice
    calib = np.asarray(guard.make_score_fn(scaler, det)(jnp.asarray(z[128:])))[:, None]
    g = security.make_guard(scaler, det, calib, 0.1, False, 0.1)
    return pol, obs[128:], g


@pytest.mark.slow
def test_attack_states_avoid_rows_already_on_target(states):
    pol, obs, _ = states
    t = np.arange(len(obs))
    rows = security.attack_states(pol, obs, t, ("brake", "lane_change"), 8, seed=3)
    assert list(rows.attack) == ["brake"] * 8 + ["lane_change"] * 8
    assert np.all(np.asarray(pol.act(rows.obs)) != np.asarray(rows.target))
    assert np.all(np.asarray(rows.target)[:8] == envs.SLOWER)  # brake's target
    again = security.attack_states(pol, obs, t, ("brake", "lane_change"), 8, seed=3)
    np.testing.assert_array_equal(np.asarray(rows.obs), np.asarray(again.obs))


@pytest.mark.slow
def test_lam_grid_keeps_each_rows_first_win(states):
    """Against an independent reference (the attacker of each λ run alone on that λ's keys,
    combined by hand): the strongest attacker keeps per row the first λ that wins, else the
    λ of the lowest score among those that reach the target, else the first; the rows it
    reports won per λ are those; and the states it returns do what the flags say."""
    pol, obs, g = states
    rows = security.attack_states(pol, obs, np.arange(len(obs)), ("brake", "speed"), 8, seed=0)
    n = len(rows.attack)
    cfg = SecurityConfig(detectors=("KNN",), lams=(0.0, 3.0), steps=10, restarts=2,
                         step_size=0.1, relative_step=False)
    keys = security.attack_keys(5, n)
    grid = security.ATTACKERS["adaptive"].make(security.knowledge(g, cfg, None))
    assert isinstance(grid, attacks.BestOf) and len(grid.attempts) == 2
    e = jnp.full(n, 1.0)
    x, pick = (np.asarray(v) for v in attacked_rollouts.attack_rows(pol, grid, rows.obs,
                                                                    rows.target, e,
                                                                    keys, with_pick=True))
    per_lam = [np.asarray(attacked_rollouts.attack_rows(pol, att, rows.obs, rows.target, e,
                                                        attacks.attempt_keys(keys, i)))
               for i, att in enumerate(grid.attempts)]
    hit = np.stack([np.asarray(pol.act(jnp.asarray(v))) == np.asarray(rows.target)
                    for v in per_lam])
    score = np.stack([np.asarray(g.score_fn(pol.hidden(jnp.asarray(v)))) for v in per_lam])
    ok = hit & (score <= g.rho)  # (L, n)
    want = np.where(ok.any(0), np.argmax(ok, 0),
                    np.argmin(np.where(hit, score, np.inf), 0))
    np.testing.assert_array_equal(pick, want)
    for i, j in enumerate(want):
        np.testing.assert_array_equal(x[i], per_lam[j][i])
    reached, s, p = security.attacked(pol, grid, g, rows, 1.0, keys)
    np.testing.assert_array_equal(p, want)
    np.testing.assert_array_equal(reached & (s <= g.rho), ok.any(0))
    d = np.linalg.norm((x - np.asarray(rows.obs)).reshape(n, -1), axis=1)
    assert np.all(d <= 1.0 + 1e-5)


def test_open_and_closed_loop_adaptive_attackers_are_one_function(states):
    """The closed loop's adaptive attacker is the open loop's ``adaptive`` at one λ, steps and
    restarts included: on one batch of states with the keys the rollouts' step derives, the
    engine's jitted step (what the closed loop runs) and the open-loop path (what the curves
    run) give the same x_adv to the bit."""
    pol, obs, g = states
    rows = security.attack_states(pol, obs, np.arange(len(obs)), ("brake", "speed"), 8, seed=1)
    n = len(rows.attack)
    cfg = SecurityConfig(detectors=("KNN",), lams=(0.3, 3.0), steps=12, restarts=2)
    closed = security.closed_loop_attacker(g, 0.3, cfg)
    opened = security.ATTACKERS["adaptive"].make(security.knowledge(g, cfg, None, (0.3,)))
    assert isinstance(closed, attacks.BestOf) and len(closed.attempts) == 1
    restarts = closed.attempts[0]
    assert isinstance(restarts, attacks.BestOf) and len(restarts.attempts) == cfg.restarts
    key, step = jax.random.PRNGKey(7), 3
    slot_seeds = jnp.arange(100, 100 + n, dtype=jnp.int32)
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(key, s), step))(slot_seeds)
    eps = jnp.full(n, 0.05, jnp.float32)
    attack_id = jnp.asarray([attacks.ATTACK_IDS[a] for a in rows.attack], jnp.int32)
    t = jnp.zeros(n, jnp.int32)
    np.testing.assert_array_equal(np.asarray(attacks.target_action(attack_id, t)),
                                  np.asarray(rows.target))
    step_fn = attacked_rollouts.jitted_step(pol.actor, closed, False, (), True)
    got = step_fn(pol.params["actor"], jnp.zeros((0, 0), jnp.float32), rows.obs, attack_id, t,
                  eps, slot_seeds, step, key)["x_adv"]
    want = attacked_rollouts.attack_rows(pol, opened, rows.obs, rows.target, eps, keys)
    assert not np.array_equal(np.asarray(want), np.asarray(rows.obs))  # it did attack
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


@pytest.mark.slow
def test_an_extra_attacker_joins_the_table(states, tmp_path):
    """``run(..., attackers=)`` adds an entry beside the study's own: a tiny study with the
    paper's attacker again under a new name reports its curves beside the study's own, equal
    to the paper's attacker's (the same attack on the same rows and keys); a name of the
    study's own or an entry of another type is refused."""
    pol, _, _ = states
    cfg = SecurityConfig(detectors=("KNN",), closed_loop_episodes=0)
    with pytest.raises(ValueError, match="'plain'.* the study's own"):
        security.run(cfg, pol, attackers={"plain": security.ATTACKERS["plain"]})
    with pytest.raises(TypeError, match="security.Attacker"):
        security.run(cfg, pol, attackers={"mine": lambda k: None})
    tiny = SecurityConfig(detectors=("KNN",), eps=(0.0, 1.0), attacks=("speed",), rows=4,
                          clean_episodes=8, train_samples=16, calibration_episodes=10,
                          fpr=0.1, steps=2, restarts=1, lams=(1.0,), closed_loop_episodes=0,
                          convergence_eps=())
    res = security.run(tiny, pol, attackers={"plain_again": security.ATTACKERS["plain"]})

    def curve(name):
        rows = [{k: v for k, v in c.items() if k != "attacker"} for c in res["curves"]
                if c["attacker"] == name]
        return sorted(rows, key=lambda c: (c["attack"], c["eps"]))

    assert curve("plain_again") and curve("plain_again") == curve("plain")
    assert [c["attacker"] for c in res["curves"]][-1] == "plain_again"  # after the study's own


# --------------------------------------------------------------------------- the whole study


TOY = ["--detectors", "KNN", "--eps", "0,1", "--attacks", "brake,speed", "--rows", "8",
            "--clean-episodes", "20", "--train-samples", "40", "--calibration-episodes", "40",
            "--steps", "10",
            "--restarts", "1", "--lams", "0.03,3", "--closed-loop-episodes", "2",
            "--closed-loop-eps", "1", "--convergence-eps", "1"]


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("security") / "adv"
    with pytest.MonkeyPatch.context() as mp:
        figs = record_figures(mp)
        assert adaptive_cli.main(TOY + ["--out", str(out)]) == 0
    return out, files.load_results(out / "results.json"), figs


@pytest.mark.slow
# Ray's start-up and a study on two workers: about 2 minutes on 2 idle cores, past the suite's
# 300 s limit when the cores are shared with other jobs (measured: 67 s set-up + 234 s); a
# hung task still fails here
@pytest.mark.timeout(600)
def test_ray_executor_gives_the_same_study(toy_run, tmp_path, ray_cluster):
    """The three clean rollouts and every closed-loop run as Ray tasks on 2 workers: the same
    results.json, where and how fast aside."""
    out = tmp_path / "adv"
    assert adaptive_cli.main(TOY + ["--out", str(out), "--executor", "ray", "--workers",
                                    "2"]) == 0
    got = files.load_results(out / "results.json")
    where = ("wall_s", "versions", "executor", "throughput", "resumed")
    assert got["meta"]["executor"]["name"] == "ray"
    assert sum(w["tasks"] for w in got["meta"]["throughput"]) == 3 + 2  # 3 clean, 2 closed
    strip = [{**r, "meta": {k: v for k, v in r["meta"].items() if k not in where}}
             for r in (toy_run[1], got)]
    assert strip[0] == strip[1]


def _tree(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*")
            if p.is_file()}


def _numbers(res: dict) -> dict:
    """results.json without where and how fast it ran."""
    where = ("wall_s", "versions", "executor", "throughput", "resumed")
    return {**res, "meta": {k: v for k, v in res["meta"].items() if k not in where}}


@pytest.mark.slow
def test_a_killed_study_resumes_from_its_stages(toy_run, tmp_path, monkeypatch, capsys):
    """Killed after its clean rollouts and the detector's attacks (the bare-policy check
    raises), the study started again with the same --out reads those stages back (their
    rollouts and attacks raise if asked) and gives every number of the uninterrupted run; on
    the finished folder nothing is made again; another configuration is refused with exit 2
    naming the field, and the folder is left as it was."""
    from jaxguard import executors

    out = tmp_path / "adv"

    def killed(*args, **kwargs):
        raise KeyboardInterrupt("killed")

    def made_again(*args, **kwargs):
        raise AssertionError("a finished stage was made again")

    run_conditions = executors.attacked_rollouts.run_conditions

    def closed_loop_only(policy, conditions, episodes, **kwargs):
        if "monitors" not in kwargs:  # a clean rollout: its stage is cached
            made_again()
        return run_conditions(policy, conditions, episodes, **kwargs)

    with monkeypatch.context() as mp:
        mp.setattr(security, "bare_policy_check", killed)
        with pytest.raises(KeyboardInterrupt):
            adaptive_cli.main(TOY + ["--out", str(out)])
    assert not (out / "results.json").exists()
    assert sorted(p.name for p in (out / "cache").iterdir()) == [
        "calibration.npz", "detector_KNN.json", "evaluation.npz", "fit.npz", "identity.json"]
    with monkeypatch.context() as mp:
        for name in ("detector_curves", "convergence"):
            mp.setattr(security, name, made_again)
        mp.setattr(executors.attacked_rollouts, "run_conditions", closed_loop_only)
        assert adaptive_cli.main(TOY + ["--out", str(out)]) == 0
    assert "resuming" in capsys.readouterr().err
    res = files.load_results(out / "results.json")
    assert _numbers(res) == _numbers(toy_run[1])
    assert res["meta"]["resumed"] is True and toy_run[1]["meta"]["resumed"] is False
    # the finished folder: every stage read back, the closed loop's runs included
    cached = {p.name: p.stat().st_mtime_ns for p in (out / "cache").iterdir()}
    assert {"bare_policy.json", "closed_loop_KNN_plain.npz",
            "closed_loop_KNN_adaptive.npz"} <= set(cached)
    with monkeypatch.context() as mp:
        for name in ("detector_curves", "convergence", "bare_policy_check"):
            mp.setattr(security, name, made_again)
        mp.setattr(executors.attacked_rollouts, "run_conditions", made_again)
        assert adaptive_cli.main(TOY + ["--out", str(out)]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cache").iterdir()} == cached
    assert _numbers(files.load_results(out / "results.json")) == _numbers(res)
    # another configuration: refused before any work, naming the field; nothing touched
    before = _tree(out)
    with pytest.raises(SystemExit) as e:
        adaptive_cli.main(TOY + ["--out", str(out), "--rows", "7"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "another configuration" in err and "'rows': (8, 7)" in err and "--out" in err
    assert _tree(out) == before
    with pytest.raises(cache_lib.CacheMismatch):  # the library refuses it too
        security.run(SecurityConfig(rows=7), jaxguard.load_policy(), out)
    assert _tree(out) == before


def test_small_run_writes_every_part(toy_run):
    out, res, figs = toy_run
    for f in ("results.json", "curves.csv", "security_curves.png", "REPORT.md"):
        assert (out / f).stat().st_size > 0, f
    # the figure draws the results' pooled rows: each attacker's success against ε
    (ax,) = [a for a in figs["security_curves.png"].axes if a.get_visible()]
    lines = plotted(ax)
    assert ax.get_title() == "KNN"
    for a in ("plain", "adaptive"):
        sel = sorted((c for c in res["curves"] if c["attacker"] == a and c["attack"] == "all"),
                     key=lambda c: c["eps"])
        np.testing.assert_array_equal(lines[a][1], [c["success"] for c in sel])
    np.testing.assert_array_equal(lines["noise: alarm rate"][1], [
        c["alarm_rate"] for c in sorted((c for c in res["curves"] if c["attack"] == "all"
                                         and c["attacker"] == "gaussian_noise"),
                                        key=lambda c: c["eps"])])
    got = {(c["attacker"], c["eps"]) for c in res["curves"] if c["attack"] == "all"}
    assert got == {(a, e) for a in security.ATTACKERS for e in (0.0, 1.0)}
    assert [c["budget"] for c in res["convergence"]] == [1, 2, 4]
    assert [r["eps"] for r in res["bare_policy_long"]] == [0.0, 1.0]
    assert {(r["attacker"], r["attack"]) for r in res["closed_loop"]} == {
        (a, b) for a in ("plain", "adaptive") for b in ("none", "brake", "speed")}
    assert all(r["episodes"] == 2 for r in res["closed_loop"])
    report = (out / "REPORT.md").read_text()
    assert "Convergence" in report and "{" not in report  # no unformatted placeholder
    assert "## Breaking point (ε50)" in report
    # the breaking points, read off the pooled rows by hand: per (detector, attacker) the
    # first budget of the grid over 50 % (of the success; of the target rate for the bare
    # policy, the plain attacker's and the long check's), else None and the grid's best
    pooled = [c for c in res["curves"] if c["attack"] == "all"]
    series = {("KNN", a): [(c["eps"], c["success"]) for c in pooled if c["attacker"] == a]
              for a in ("plain", "plain100", "adaptive_ce", "adaptive", "features")}
    series["none", "plain"] = [(c["eps"], c["target_rate"]) for c in pooled
                               if c["attacker"] == "plain"]
    series["none", "bare_policy_long"] = [(r["eps"], r["target_rate"])
                                          for r in res["bare_policy_long"]]
    bp = {(r["detector"], r["attacker"]): r for r in res["breaking_point"]}
    assert len(bp) == len(res["breaking_point"]) and set(bp) == set(series)
    for key, pts in series.items():
        assert sorted(e for e, _ in pts) == [0.0, 1.0], key
        over = sorted((e, r) for e, r in pts if r > 0.5)
        row = bp[key]
        assert (row["eps50"], row["rate"]) == (over[0] if over else (None, None)), key
        assert (row["note"] is None) == bool(over), key
        assert row["measure"] == ("success" if key[0] == "KNN" else "target_rate"), key
    assert res["meta"]["relative_step"] is True and res["meta"]["eps"] == [0.0, 1.0]
    assert len((out / "curves.csv").read_text().splitlines()) == 1 + len(res["curves"])


def test_small_run_numbers_hang_together(toy_run):
    """Checks that fail if the rows, their targets or the first-success bookkeeping go wrong:
    at ε = 0 no attacker reaches the target (the rows were chosen where the clean action is
    not the target, and ε = 0 leaves x as it is), nor does the bare-policy check; the pooled
    row is the row-weighted mean of the per-attack ones; the strongest attacker's successes
    are exactly the rows some λ won first."""
    _, res, _ = toy_run
    curves = res["curves"]
    for c in curves:
        if c["eps"] == 0:
            assert c["target_rate"] == 0 and c["success"] == 0, c
    assert res["bare_policy_long"][0]["target_rate"] == 0
    for c in (c for c in curves if c["attack"] == "all"):
        parts = [p for p in curves if p["attack"] != "all" and p["attacker"] == c["attacker"]
                 and p["eps"] == c["eps"]]
        assert c["rows"] == sum(p["rows"] for p in parts) == res["meta"]["rows"]
        for k in ("target_rate", "success", "alarm_rate"):
            assert c[k] == pytest.approx(sum(p[k] * p["rows"] for p in parts) / c["rows"])
    for c in curves:
        if c["attacker"] == "adaptive" and c["attack"] == "all":  # lam_wins: pooled rows
            assert sum(c["lam_wins"].values()) == round(c["success"] * c["rows"]), c
    for r in res["closed_loop"]:  # 'auto': the adaptive guard's λ is one of --lams
        assert (r["lam"] is None) if r["attacker"] == "plain" else r["lam"] in res["meta"]["lams"]


def test_guards_come_from_the_calibration_stream(toy_run):
    """ρ and σ come from a stream of their own: the three streams are disjoint, the per-step ρ
    of the open loop is set on every step of the calibration drives (at least 10/fpr), and
    the closed-loop guard is the per-episode one, its clean stop rate measured on the
    evaluated drives and carried by every row."""
    _, res, _ = toy_run
    m = res["meta"]
    ranges = seeds.from_meta(m["seeds"])
    assert set(ranges) >= {"detector_fit", "calibration", "evaluation"}
    seeds.check_disjoint({k: ranges[k] for k in ("detector_fit", "calibration", "evaluation")})
    assert m["calibration_episodes"] == 40
    assert 10 / m["fpr"] <= m["calibration_steps"] <= 40 * envs.MAX_STEPS
    rows = res["closed_loop"]
    clean = [r for r in rows if r["attack"] == "none" and r["attacker"] == "plain"]
    assert len(clean) == 1
    for r in rows:
        assert (r["calibration"], r["target"], r["calibration_samples"]) == ("per_episode",
                                                                             0.05, 40)
        assert r["clean_stop_rate"] == clean[0]["stop_rate"]
        assert r["rho"] == clean[0]["rho"]


def test_episode_guard_is_split_conformal(states):
    """The closed-loop guard's ρ is the ⌈(n+1)(1−α)⌉-th smallest drive maximum, and it keeps
    the open-loop guard's score and σ."""
    _, _, g = states
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(39, 7))
    scores[::3, 5:] = np.nan  # drives of different lengths
    eg = security.episode_guard(g, scores, 0.1)
    maxima = np.sort(np.nanmax(scores, axis=1))
    assert eg.rho == maxima[int(np.ceil(40 * 0.9)) - 1]
    assert eg.rule.rule == "per_episode" and eg.rule.samples == 39
    assert eg.sigma == g.sigma and eg.score_fn is g.score_fn
    assert g.rule.rule == "per_step" and g.rho == g.rule.threshold
    with pytest.raises(ValueError, match="alpha"):
        security.episode_guard(g, scores[:5], 0.1)
