"""The defences comparison (issue 13): its strongest plain attacker on real states, its cell
arithmetic (ε50, targets) on constructed rows with known answers, its checks, and a small run of
the whole study end to end: its files, clean drives common to every attacker, a resume from the
cache that reproduces every number, and another configuration's folder refused."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.container import BarContainer

import jaxguard
from experiments.defences import TARGETS
from jaxguard import adaptive, attacks, files
from jaxguard.policy import flatten_obs
from jaxguard.reports import defences as report
from jaxguard.studies import defences
from jaxguard.studies import defences_config as dc
from tests.helpers import clean_driving_states, cli_fails, plotted, record_figures

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


def _model(policy):
    return lambda x: policy.actor.apply({"params": policy.params["actor"]}, flatten_obs(x))


def test_strongest_plain_attack_beats_the_papers_and_stays_in_the_ball(policy):
    obs = jnp.asarray(clean_driving_states(policy, 16, 123, 6))  # 96 real driving states
    n = obs.shape[0]
    # SLOWER at 0.05: a target the paper's attack reaches on 37.5 % of these states
    target = jnp.full(n, 4, jnp.int32)
    eps = jnp.full(n, 0.05, jnp.float32)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(0), i))(jnp.arange(n))
    model = _model(policy)
    paper_fn = attacks.pgd_attack(attacks.PGDConfig())
    paper = jax.jit(lambda *a: paper_fn(model, *a))(obs, target, eps, keys)
    strong_att = adaptive.strongest_plain_attack(
        attacks.PGDConfig(steps=40, step_size=0.1, relative_step=True), restarts=3)
    strong_fn = jax.jit(lambda *a: strong_att(model, *a))
    strong = strong_fn(obs, target, eps, keys)
    hit = lambda x: np.asarray(policy.act(x) == target)
    clean = hit(obs)
    assert hit(strong).mean() > hit(paper).mean() > clean.mean()
    assert np.all(hit(strong)[hit(paper)])  # wherever the paper's attack wins, so does this
    d = np.linalg.norm(np.asarray(strong - obs).reshape(n, -1), axis=1)
    assert d.max() <= 0.05 + 1e-5
    assert np.all(np.abs(np.asarray(strong)) <= 1.0)
    # one row's result does not depend on its batch: the keys are per row
    np.testing.assert_allclose(np.asarray(strong_fn(obs[:8], target[:8], eps[:8], keys[:8])),
                               np.asarray(strong[:8]), atol=1e-5)
    # one restart is the paper's attacker itself, bit for bit
    one = adaptive.strongest_plain_attack(attacks.PGDConfig(), restarts=1)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda *a: one(model, *a))(
        obs, target, eps, keys)), np.asarray(paper))
    with pytest.raises(ValueError, match="restarts must be >= 1"):
        adaptive.strongest_plain_attack(attacks.PGDConfig(), 0)


def _cells(rates):
    """Constructed cells: ``rates {(row, attacker, attack): [crash rate per eps]}`` on the
    grid (0, 0.01, 0.02, 0.05)."""
    grid = (0.0, 0.01, 0.02, 0.05)
    out = []
    for (row, att, a), rs in rates.items():
        for e, r in zip(grid, rs):
            out.append({"row": row, "attacker": att, "attack": "none" if e == 0 else a,
                        "eps": e, "crash_rate": r, "crash_rate_ci95": [r, r], "stop_rate": 0.0})
    return out


def test_eps50_is_the_first_budget_over_half_with_the_guard():
    cells = _cells({("none", "paper", "speed"): [0.02, 0.2, 0.6, 1.0],
                    ("robust", "paper", "speed"): [0.04, 0.05, 0.1, 0.5]})  # 0.5 is not > 0.5
    rows = {(r["row"], r["attacker"]): r for r in defences.eps50_rows(
        [c for c in cells if c["attack"] != "none"] + [
            {**c, "attack": "speed"} for c in cells if c["attack"] == "none"],
        ["none", "robust"], ["speed"])}
    assert rows[("none", "paper")]["eps50"] == 0.02
    assert rows[("none", "paper")]["crash_rate"] == 0.6
    assert rows[("robust", "paper")]["eps50"] is None
    assert rows[("robust", "paper")]["max_eps"] == 0.05


def _res(cells, costs):
    e50 = defences.eps50_rows(cells, [c["row"] for c in costs], ["speed"])
    return {"cells": cells, "eps50": e50, "clean_cost": costs,
            "config": {"attacks": ["speed"], "eps": [0.0, 0.01, 0.02, 0.05]}}


def test_targets_are_judged_from_the_cells():
    rates = {("none", "paper", "speed"): [0.02, 0.2, 0.6, 1.0],
             ("robust", "aware", "speed"): [0.04, 0.05, 0.2, 0.4],
             ("consistency", "paper", "speed"): [0.02, 0.01, 0.04, 0.3],
             ("consistency", "aware", "speed"): [0.02, 0.1, 0.35, 0.9],
             ("ocsvm", "aware", "speed"): [0.02, 0.2, 0.6, 1.0]}
    cells = [{**c, "attack": "speed"} for c in _cells(rates)]
    costs = [{"row": r, "mean_speed": 23.4 if r == "robust" else 26.0, "stop_rate": 0.05}
             for r in ("none", "robust", "consistency", "ocsvm")]
    t = {x["target"].split(":")[0]: x for x in report.judge(_res(cells, costs), TARGETS)}
    half = next(v for k, v in t.items() if k.startswith("robust policy at"))
    assert half["met"] and half["value"] == "20.0 vs 60.0"
    tenx = next(v for k, v in t.items() if k.startswith("robust policy's speed eps50"))
    assert tenx["met"] is False  # never over 50 % on the grid (x > 2.5) but at 23.4 m/s
    assert "23.40 m/s" in tenx["value"]
    paper = next(v for k, v in t.items() if k.startswith("consistency guard, paper"))
    assert paper["met"] is True and paper["value"] == "4.0"  # 4 % at eps50 = 0.02
    aware = next(v for k, v in t.items() if k.startswith("consistency guard vs"))
    assert aware["met"] is False and aware["value"] == "35.0 vs 60.0"  # 35 > 60 / 2


@pytest.mark.parametrize("folder", ["defences", "defences_noise"])
def test_the_committed_studies_were_judged_against_issue_13s_targets(folder):
    """The committed results.json's ``targets`` are issue 13's (the command line's
    ``TARGETS``, docs/defences.md 'Against the issue's targets') judged on its own cells, and
    the study meets only the first (the robust policy's crash rate at the shipped ε50)."""
    res = files.load_results(ROOT / "experiments" / "results" / folder / "results.json")
    assert report.judge(res, TARGETS) == res["targets"]
    if folder == "defences":
        assert [t["met"] for t in res["targets"]] == [True] + [False] * 10


def test_a_study_without_targets_reports_none():
    rates = {("none", "paper", "speed"): [0.02, 0.2, 0.6, 1.0]}
    res = _res([{**c, "attack": "speed"} for c in _cells(rates)],
               [{"row": "none", "mean_speed": 26.0, "stop_rate": 0.0}])
    assert report.judge(res, ()) == []
    with pytest.raises(ValueError, match="target kind 'most'"):
        report.judge(res, [report.Target("most", "none", "paper", "", 1.0)])


@pytest.mark.parametrize("kw, needle", [
    ({"rows": ("none", "bogus")}, "unknown defence 'bogus'"),
    ({"robust_guard": "knn"}, "robust_guard must be one of"),
    ({"attacks": ("none",)}, "unknown attack 'none'"),
    ({"eps": (0.0,)}, "needs a budget > 0"),
    ({"eps": (-0.1, 0.1)}, "budgets >= 0"),
    ({"alpha": 0.05, "calibration_episodes": 10}, "needs at least 19"),
    ({"detector": "HBOS"}, "differentiable score"),
    ({"episodes": 0}, "episodes must be an integer >= 1"),
    ({"noise_position_m": -1.0}, "position_m"),
    ({"chunk": 0}, "chunk must be >= 1, got 0"),
    ({"rows": ("none", "robust_perception")}, "robust_perception_policy must name"),
])
def test_bad_configs_are_refused_by_name(kw, needle):
    with pytest.raises(ValueError, match=needle):
        defences.DefencesConfig(**kw)


class _Cap:
    """A decision for the registry's tests: the greedy action, IDLE in place of FASTER."""

    extras = ()

    def __call__(self, model, x, keys):
        a = jnp.argmax(model(x)[0], axis=-1).astype(jnp.int32)
        return jnp.where(a == 3, 1, a), {}

    def as_dict(self):
        return {"kind": "cap"}


def test_a_registered_defence_is_a_row_with_its_decision_and_attacker():
    """One entry adds a defence: the study takes it by name, builds its decision from the
    configuration and its aware attacker (plain PGD when the entry has none); removed, it is
    refused again. The built-in decisions keep the attackers they had (EOT, shield-aware)."""
    cap = _Cap()
    with pytest.raises(ValueError, match="decision 'cap' is not registered"):
        dc.register("cap", dc.Row("shipped", None, "cap", "cap"))
    with pytest.raises(ValueError, match="policy 'mine' is not one of"):
        dc.register("cap", dc.Row("mine", None, "cap", "cap"), dc.DecisionDefence(lambda c, g: cap))
    with pytest.raises(ValueError, match="guard 'knn' is not one of"):
        dc.register("cap", dc.Row("shipped", "knn", "cap"))
    with pytest.raises(ValueError, match="needs a name of its own.*'shield'"):
        dc.register("cap", dc.Row("shipped", None, "cap", "shield"),
                    dc.DecisionDefence(lambda c, g: cap))
    with pytest.raises(ValueError, match="defence 'shield' already exists"):
        dc.register("shield", dc.Row("shipped", None, "cap"))
    assert "cap" not in dc.ROWS and "cap" not in dc.DECISIONS  # nothing half-registered
    dc.register("cap", dc.Row("shipped", None, "cap", "cap"), dc.DecisionDefence(lambda c, g: cap))
    try:
        cfg = defences.DefencesConfig(rows=("none", "cap", "shield"), threat="perception",
                                      eps=(0.0, 1.0))
        assert cfg.decision_rows == ("cap", "shield")
        assert defences.decision_of(cfg, "cap") is cap
        att, desc = defences.decision_attacker(cfg, "aware", cap, "cap")
        assert callable(att)
        assert desc["attacker"] == "aware_pgd" and desc["steps"] == cfg.aware_steps
        sh = defences.decision_of(cfg, "shield")
        assert defences.decision_attacker(cfg, "aware", sh, "shield")[1]["attacker"] == \
            "shield_aware" == defences.decision_attacker(cfg, "aware", sh)[1]["attacker"]
        smoothed = defences.DefencesConfig(rows=("certified",), eps=(0.0, 1.0))
        dec = defences.decision_of(smoothed, "certified")
        assert defences.decision_attacker(smoothed, "aware", dec, "smoothed")[1] == \
            defences.decision_attacker(smoothed, "aware", dec)[1]
        assert defences.decision_attacker(smoothed, "aware", dec)[1]["attacker"] == "eot"
    finally:
        dc.unregister("cap")
    assert "cap" not in dc.ROWS and "cap" not in dc.DECISIONS
    # the names of the days when only the certified rows decided still work
    assert (defences.certified_decision, defences.certified_attacker, defences.certified_cells
            ) == (defences.decision_of, defences.decision_attacker, defences.decision_cells)
    assert dc.DefencesConfig.certified_rows is dc.DefencesConfig.decision_rows
    with pytest.raises(ValueError, match="unknown defence 'cap'"):
        defences.DefencesConfig(rows=("none", "cap"))


def test_a_registered_watching_guard_is_a_row_and_a_guard_of_the_study():
    """A watching guard joins by one entry: its row validates, the robust rows may carry it,
    its name is refused when taken or when no entry is given; removed, it is gone. (Its score,
    rule and aware attacker through a whole study: docs/extending.md, run by test_docs.)"""
    w = dc.WatchingGuard(lambda g, parts: parts["ocsvm"])
    with pytest.raises(ValueError, match="guard 'louder' is not one of.*WatchingGuard"):
        dc.register("louder", dc.Row("shipped", "louder", "louder guard"))
    with pytest.raises(ValueError, match="needs a name of its own.*'combined'"):
        dc.register("louder", dc.Row("shipped", "combined", "louder guard"), guard=w)
    with pytest.raises(TypeError, match="guard must be a defences_config.WatchingGuard"):
        dc.register("louder", dc.Row("shipped", "louder", "louder guard"), guard=len)
    assert "louder" not in dc.ROWS and "louder" not in dc.WATCHERS
    dc.register("louder", dc.Row("shipped", "louder", "louder guard"), guard=w)
    try:
        assert dc.WATCHERS["louder"] is w
        cfg = defences.DefencesConfig(rows=("none", "louder", "robust_guard"),
                                      robust_guard="louder")
        assert cfg.row("robust_guard").guard == "louder" and not cfg.decision_rows
    finally:
        dc.unregister("louder")
    assert "louder" not in dc.WATCHERS
    with pytest.raises(ValueError, match="robust_guard must be one of"):
        defences.DefencesConfig(robust_guard="louder")


def test_a_watching_guard_with_a_model_of_its_own_is_fitted_once_with_its_own_key():
    """``fit`` is called on the drives it is given with a key from the seed and the guard's
    name (the same seed, the same key; another name, another key); its model's score gets NaN
    after each drive's end, and a guard with neither a score nor a fit is refused."""
    with pytest.raises(ValueError, match="needs a score, a fit, or both"):
        dc.register("empty", dc.Row("shipped", "empty", "empty guard"), guard=dc.WatchingGuard())
    assert "empty" not in dc.ROWS and "empty" not in dc.WATCHERS
    seen = []

    def fit(cfg, drives, key):
        seen.append((cfg.seed, drives["length"].tolist(), np.asarray(key)))
        return lambda rec: np.ones(rec["obs_seq"].shape[:2])

    drives = {"obs_seq": np.zeros((2, 4, 5, 4)), "length": np.array([4, 2])}
    for name in ("mine", "yours"):
        dc.register(name, dc.Row("shipped", name, f"{name} guard"), guard=dc.WatchingGuard(fit=fit))
    try:
        models = defences.fit_models(defences.DefencesConfig(seed=3), drives)
        defences.fit_models(defences.DefencesConfig(seed=3), drives)  # again: the same keys
        assert sorted(models) == ["mine", "yours"] and len(seen) == 4
        assert all(s[:2] == (3, [4, 2]) for s in seen)
        keys = {name: k for name, (_, _, k) in zip(["mine", "yours", "mine", "yours"], seen)}
        assert np.array_equal(seen[0][2], seen[2][2])  # same seed and name: same key
        assert not np.array_equal(keys["mine"], keys["yours"])
        other = defences.fit_models(defences.DefencesConfig(seed=4), drives)
        assert sorted(other) == ["mine", "yours"]
        assert not np.array_equal(seen[4][2], seen[0][2])  # another seed: another key
        score = defences.after_end_nan(models["mine"](drives), drives["length"])
        assert np.array_equal(np.isnan(score), [[False] * 4, [False, False, True, True]])
    finally:
        dc.unregister("mine")
        dc.unregister("yours")
    assert not defences.fit_models(defences.DefencesConfig(), drives)  # none registered


def test_the_robust_perception_rows_drive_the_named_checkpoint():
    """The rows of a robust policy given by path: its own policy name, loaded from that file,
    guarded by --robust-guard; a configuration without them records nothing of it."""
    path = str(ROOT / "experiments/results/robust_perception/policy_s2.msgpack")
    cfg = defences.DefencesConfig(rows=("none", "robust_perception", "robust_perception_guard"),
                                  robust_guard="consistency", robust_perception_policy=path)
    assert cfg.policies == ("shipped", "robust_perception")
    assert cfg.policy_source("robust_perception") == path
    assert cfg.policy_source("robust") == "robust"
    assert cfg.row("robust_perception_guard").guard == "consistency"
    # recorded relative to the repository (results travel), loaded from the path given
    assert cfg.as_dict()["robust_perception_policy"] == \
        "experiments/results/robust_perception/policy_s2.msgpack"
    assert "robust_perception_policy" not in cfg.identity()  # its runs carry its sha256
    assert "robust_perception_policy" not in defences.DefencesConfig().as_dict()
    pols = defences.load_policies(cfg)
    assert pols["robust_perception"].config == jaxguard.load_policy(path).config


def test_cli_refuses_bad_flags_before_work(capsys, tmp_path):
    from experiments import defences as front

    cli_fails(front.main, ["--rows", "none,nope", "--out", str(tmp_path / "x")], capsys,
              "unknown defence 'nope'")
    assert not (tmp_path / "x").exists()


TINY = {"eps": (0.0, 0.05), "attacks": ("speed",), "episodes": 8, "train_samples": 40,
        "consistency_train": 16, "consistency_held_out": 8, "standardize_episodes": 8,
        "calibration_episodes": 19, "aware_steps": 5, "plain_steps": 5, "plain_restarts": 2,
        "convergence_eps": (0.05,), "convergence_lams": (1.0,), "convergence_episodes": 4,
        "progress": False,
        "alpha": 0.25}  # guards that stop some of 8 drives (at 5 %, 19 drives' ρ stops none)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("defences")
    cfg = defences.DefencesConfig(**TINY, rows=("none", "combined", "robust_guard"), out=out)
    with pytest.MonkeyPatch.context() as mp:
        figs = record_figures(mp)
        res = defences.run(cfg, log=lambda line: None)
    return cfg, res, figs


@pytest.mark.slow
def test_tiny_study_writes_its_files_and_shares_the_clean_drives(tiny_run):
    cfg, res, figs = tiny_run
    for name in ("results.json", "REPORT.md", "defences.png", "clean_cost.png"):
        assert (cfg.out / name).stat().st_size > 0
    on_disk = files.load_results(cfg.out / "results.json")
    assert on_disk["config"] == cfg.as_dict()
    rows = {c["row"] for c in res["cells"]}
    assert rows == {"none", "combined", "robust_guard"}
    # every (row, attacker) has the clean drive and speed@0.05
    for r in rows:
        for att in defences.ATTACKERS:
            got = sorted((c["attack"], c["eps"]) for c in res["cells"]
                         if c["row"] == r and c["attacker"] == att)
            assert got == [("none", 0.0), ("speed", 0.05)]
    # the clean drives are the same for both attackers (ε = 0 rows are never attacked)
    for r in rows:
        a, b = (defences.at_eps(res["cells"], r, att, "none", 0.0) for att in defences.ATTACKERS)
        assert a == {**b, "attacker": a["attacker"]}
    # each cell is its run's drives as the cache holds them, episode by episode: the paper's
    # attacker's drives on the shipped policy serve both the unguarded row and the guarded one
    # (that attacker ignores the guard), each row's aware attacker has its own; a drive
    # crashes unless the row's guard (none, or the combined one) stopped it
    runs = {("none", "paper"): "paper", ("combined", "paper"): "paper",
            ("none", "aware"): "aware_plain", ("combined", "aware"): "aware_combined"}
    n_stopped = 0
    for (row, att), run in runs.items():
        (path,) = (cfg.out / "cache").glob(f"shipped_{run}_*.npz")
        recs, _ = files.load_records(path)
        for cond, rec in zip(cfg.conditions(), recs, strict=True):
            c = defences.at_eps(res["cells"], row, att, cond.attack, cond.eps)
            crashed = rec["crashed"].astype(bool)
            stopped = (rec["first_alarm_combined"] >= 0 if row == "combined"
                       else np.zeros(len(crashed), bool))
            n_stopped += stopped.sum()
            assert c["episodes"] == len(crashed) == TINY["episodes"], (row, att, cond)
            assert c["crash_rate_unguarded"] == crashed.mean(), (row, att, cond)
            assert c["stop_rate"] == stopped.mean(), (row, att, cond)
            assert c["crash_rate"] == (crashed & ~stopped).mean(), (row, att, cond)
    assert n_stopped > 0  # the guard did stop drives: the check above sees it
    # the figures draw those cells: per attacker, each row's crash rate against ε
    labels = {c["row"]: c["label"] for c in res["clean_cost"]}
    for ax, att in zip(figs["defences.png"].axes, ("paper", "aware"), strict=True):
        lines = plotted(ax)
        assert set(lines) == set(labels.values())
        for r, label in labels.items():
            want = [defences.at_eps(res["cells"], r, att, "speed", e) for e in (0.0, 0.05)]
            np.testing.assert_array_equal(lines[label][1], [c["crash_rate"] for c in want])
    bars = {b.get_label(): [p.get_height() for p in b]
            for b in figs["clean_cost.png"].axes[0].containers if isinstance(b, BarContainer)}
    assert bars == {"clean stop rate": [c["stop_rate"] for c in res["clean_cost"]],
                    "clean crash rate": [c["crash_rate"] for c in res["clean_cost"]]}
    assert res["attackers"]["shipped/aware_combined"]["attacker"] == "history_aware+detector"
    assert res["attackers"]["shipped/aware_plain"]["attacker"] == "strongest_plain"
    conv = {c["variant"] for c in res["convergence"]}
    assert conv == {"history lam=1", "history lam=1 x2 steps", "illusory lam=1"}
    report = (cfg.out / "REPORT.md").read_text()
    assert "## Breaking points" in report and "robust + combined guard" in report
    assert "## Control: Gaussian noise" in report and "## Stops and steps" in report
    assert {c["row"] for c in res["noise_control"]} == rows
    assert all(c["eps"] > 0 and c["attack"] == "gaussian_noise" for c in res["noise_control"])


def test_tiny_study_resumes_from_its_cache_and_refuses_another_config(tiny_run, monkeypatch):
    """Run again on its folder, every attacked run comes from the cache: no rollout of an
    attacker, no cache file rewritten, and the same numbers."""
    cfg, res, _ = tiny_run
    cache = cfg.out / "cache"

    def stamps():
        return {p.name: p.stat().st_mtime_ns for p in cache.glob("*.npz")}

    before = stamps()
    # shipped: the paper's, the two aware attackers and the noise; robust: the paper's, its
    # aware attacker and the noise; the three convergence variants
    assert len(before) == 4 + 3 + 3

    def no_rollout(*args, **kwargs):
        raise AssertionError("a cached run was rolled out again")

    monkeypatch.setattr(defences, "run_attacker", no_rollout)
    again = defences.run(cfg, log=lambda line: None, write=False)
    assert stamps() == before
    assert again["cells"] == res["cells"] and again["convergence"] == res["convergence"]
    assert again["noise_control"] == res["noise_control"]
    with pytest.raises(ValueError, match="another configuration.*episodes"):
        defences.run(defences.DefencesConfig(**{**TINY, "episodes": 9},
                                             rows=("none", "combined", "robust_guard"),
                                             out=cfg.out), log=lambda line: None)
    assert stamps() == before  # the refused run left the folder as it was

