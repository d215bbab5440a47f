"""The sweep study (jaxguard.studies.sweep) and its command line (experiments/sweep.py)."""

import dataclasses
import json

import numpy as np
import pytest

import jaxguard
from experiments import evaluate as evaluate_cli
from experiments import sweep as sweep_cli
from jaxguard import calibration, cli, detectors, files, guard, seeds
from jaxguard.policy import SHIPPED_POLICY
from jaxguard.studies import pipeline, sweep
from jaxguard.studies.pipeline import ConfigError
from jaxguard.studies.sweep import SweepConfig
from tests.helpers import SMALL_CHUNK, plotted, record_figures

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


def test_the_budget_grids():
    """The default grid is the paper's plus the small budgets where the agent breaks; ``--eps
    paper`` is the paper's alone; ``--quick`` keeps a grid with budgets below 0.5; a threat
    model in world units has a grid in metres and m/s and relative steps, unless given."""
    parser = sweep_cli.build_parser()
    assert parser.parse_args([]).eps is None  # the config's: the threat model's grid
    assert SweepConfig().eps == pipeline.DEFAULT_EPS == (
        0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
    assert SweepConfig().relative_step is False and "threat" not in SweepConfig().identity()
    assert SweepConfig().noise_control is False and "noise_control" not in SweepConfig().identity()
    world = SweepConfig(threat="perception")
    assert world.eps == pipeline.WORLD_EPS and world.relative_step is True
    assert world.identity()["threat"] == "perception"
    assert SweepConfig(threat="perception", eps=(0.0, 1.0), relative_step=False).eps == (0.0, 1.0)
    assert {0.5, 3.0} <= set(SweepConfig.quick("perception")["eps"])
    assert SweepConfig.quick("paper") == SweepConfig.QUICK
    assert parser.parse_args(["--eps", "paper"]).eps == pipeline.PAPER_EPS == (
        0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
    assert parser.parse_args(["--eps", "0,0.05"]).eps == (0.0, 0.05)
    assert set(pipeline.PAPER_EPS) < set(pipeline.DEFAULT_EPS)
    quick = SweepConfig.QUICK["eps"]
    assert min(e for e in quick if e > 0) < 0.5 and {0.5, 3.0} <= set(quick)
    assert "paper" in parser.format_help()


def test_the_scoring_plan():
    """All the detectors score only the calibration and clean drives and the operating curves'
    cells; the guards alone every other cell, the breaking point's included."""
    cfg = SweepConfig(detectors=("KNN", "PCA", "HBOS"), guard_detectors=("KNN",),
                      eps=(0.0, 0.1, 0.5, 3.0), attacks=("brake", "speed"))
    cells = [("none", 0.0)] + [(a, e) for a in cfg.attacks for e in (0.1, 0.5, 3.0)]
    plan = sweep.score_plan(cfg, cells, [("speed", 0.2)])
    assert plan == [(["KNN", "PCA", "HBOS"], ["calibration", ("none", 0.0), ("brake", 0.5),
                                              ("brake", 3.0), ("speed", 0.5), ("speed", 3.0)]),
                    (["KNN"], [("brake", 0.1), ("speed", 0.1), ("speed", 0.2)])]
    # no budget for the curves: the guards score everything, and nothing more
    cfg = dataclasses.replace(cfg, curve_eps=(2.0,))
    assert cfg.curve_detectors == () and cfg.needs_trajectories
    assert sweep.score_plan(cfg, cells, []) == [(["KNN"], ["calibration", *cells])]


def test_the_default_config_is_the_protocol():
    """``SweepConfig()`` is the documented protocol, the command line's defaults included: the
    paper's eleven detectors and the three guards, on the default grid with 1000 episodes."""
    cfg = SweepConfig()
    assert cfg.detectors == tuple(detectors.NAMES) and len(cfg.detectors) == 11
    assert cfg.guard_detectors == ("OCSVM", "MCD", "ABOD")
    assert (cfg.episodes, cfg.train_samples, cfg.steps, cfg.step_size) == (1000, 500, 20, 0.1)
    assert cfg.chunk == 352 and cfg.identity()["chunk"] == 352  # bits that hang on no grid
    assert sweep.validate(cfg) == cfg
    parser = sweep_cli.build_parser()
    args = parser.parse_args([])
    lists = {n: sweep_cli.detector_words(parser, n, getattr(args, n))
             for n in sweep_cli.DETECTOR_FLAGS}
    assert dataclasses.replace(cli.dataclass_from_args(SweepConfig, args, **lists)) == cfg


def test_identity_and_seed_streams():
    cfg = SweepConfig(episodes=10, clean_episodes=20, eps=(0.0, 1.0), workers=3)
    ident = cfg.identity()
    assert "workers" not in ident and ident["eps"] == [0.0, 1.0]
    assert "allow_seed_overlap" not in ident
    # neither the workers nor the overlap permission change a number
    assert cfg == dataclasses.replace(cfg, workers=1, allow_seed_overlap=True)
    # the stream width is a constant: not derived from the grid, the episodes or the backend
    for c in (cfg, SweepConfig(episodes=1000), SweepConfig(backend="highway-env", episodes=10)):
        assert c.slots == seeds.WIDTH
        assert {k: r.as_list() for k, r in c.seed_streams().items()} == {
            "detector_fit": [20_000_000, 20_000_064], "calibration": [30_000_000, 30_000_064],
            "evaluation": [10_000_000, 10_000_064]}
    r = SweepConfig(seed=3, slots=5).seed_streams()["evaluation"]
    assert (r.first, r.last) == (13_000_000, 13_000_005)


@pytest.mark.parametrize("change, field, message", [
    ({"eps": ()}, "eps", " is empty"),
    ({"eps": (0.0, float("inf"))}, "eps", "budgets must be finite"),
    ({"eps": (1.0, 1.0)}, "eps", "duplicate budgets"),
    ({"attacks": ("none",)}, "attacks", "'none' is always run"),
    ({"attacks": ("swerve",)}, "attacks", "unknown attack 'swerve'"),
    ({"attacks": ("brake", "brake")}, "attacks", "duplicate attacks"),
    ({"detectors": ("KNN", "SVM")}, "detectors", "unknown detector(s) ['SVM']"),
    ({"guard_fprs": (0.1, 1.0)}, "guard_fprs", "rates must lie in (0, 1), got [1.0]"),
    ({"slots": 0}, "slots", " must be >= 1, got 0"),
    ({"seed": 2117}, "seed", " must be <= 2116 (each seed stream spans"),
    ({"slots": 10**6 + 1}, "slots", " must be <= 1000000 (a seed stream's span), got 1000001"),
    ({"workers": 0}, "workers", " must be >= 1, got 0"),
    ({"block": 0}, "block", " must be >= 1, got 0"),
    ({"render_eps": 0.0}, "render_eps", " must be finite and > 0, got 0.0"),
    ({"render_eps": 1.0, "guard_detectors": ()}, "render_eps", " needs a guard detector"),
    ({"render_eps": 1.0, "guard_detectors": ("KNN",), "calibration_episodes": 10}, "render_eps",
     " needs --calibration-episodes >= 19"),
    ({"detectors": ("KNN",), "train_samples": 1}, "train_samples", " must be >= 2"),
    ({"calibration_episodes": 1}, "calibration_episodes", " must be >= 2, got 1"),
    ({"calibrations": ("per_step", "magic")}, "calibrations",
     "per_step, per_episode, cusum, window_mean, cusum_moments, window_mean_moments"),
    ({"calibrations": ()}, "calibrations", " is empty"),
    ({"guard_alphas": (0.05, 1.5)}, "guard_alphas", "rates must lie in (0, 1), got [1.5]"),
    ({"curve_eps": (-1.0,)}, "curve_eps", "budgets must be finite and >= 0"),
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
    cfg = SweepConfig(detect_eps=0.7, train_samples=10**6, detectors=(), guard_detectors=())
    assert sweep.validate(cfg) is cfg
    with pytest.raises(ConfigError, match="detect_eps"):  # the protocol's detectors use it
        sweep.validate(dataclasses.replace(cfg, detectors=("KNN",)))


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
    (["--train-samples", "1"], "--train-samples must be >= 2"),
    (["--chunk", "0"], "--chunk must be >= 1, got 0"),
    (["--eps", "papers"], "(a comma list of budgets or one of: paper, none)"),
    (["--calibrations", "per_step,magic"], "--calibrations: 'per_step,magic' must be distinct"),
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
         "--guard-detectors", "KNN", "--calibration-episodes", "30", "--no-progress", *SMALL_CHUNK]


@pytest.mark.slow
def test_a_cell_is_the_same_bits_alone_and_inside_the_default_grid(tmp_path):
    """By default (chunks of 352 rows) the sweep's speed cell at ε = 0.02, run alone (64
    rows a step) and inside the default grid's eleven budgets (704 rows), records the same
    drives bit for bit: crash flags, lengths, speeds, ‖δ‖, the sampled δ and hidden state."""
    common = ["--episodes", "64", "--clean-episodes", "2", "--attacks", "speed",
              "--detectors", "none", "--guard-detectors", "none", "--no-noise-control",
              "--no-progress"]
    recs = {}
    for name, eps in (("alone", ["--eps", "0,0.02"]), ("grid", [])):
        assert sweep_cli.main(common + eps + ["--out", str(tmp_path / name)]) == 0
        group, _ = files.load_records(tmp_path / name / "cache" / "group_speed.npz")
        recs[name] = group[0] if name == "alone" else group[1]  # the grid's second budget
    assert len(recs["alone"]["crashed"]) == 64 and recs["alone"]["mean_delta"].any()
    for key in recs["alone"]:
        np.testing.assert_array_equal(recs["alone"][key], recs["grid"][key], err_msg=key)


def _numbers(res):
    return {k: res[k] for k in ("crash_rate", "breaking_point", "detection", "guarded",
                                "operating_curves")}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """One fresh run of SMALL: its folder, its results as first written and the figures it
    drew (the tests below read it; the first one also resumes in it)."""
    out = tmp_path_factory.mktemp("small") / "sw"
    with pytest.MonkeyPatch.context() as mp:
        figs = record_figures(mp)
        assert sweep_cli.main(SMALL + ["--out", str(out)]) == 0
    return out, files.load_results(out / "results.json"), figs


def test_small_run(small_run):
    out, res, figs = small_run
    assert set(res) >= {"meta", "crash_rate", "breaking_point", "detection", "guarded",
                        "operating_curves"}
    assert {"backend", "policy", "episodes", "seed", "wall_s", "versions"} <= set(res["meta"])
    assert res["meta"]["config"] == json.loads((out / "config.json").read_text())
    assert res["meta"]["policy_sha256"] == files.sha256(SHIPPED_POLICY)
    # The seed streams: stage A on detector_fit, stage B (clean and attacked) on evaluation,
    # pairwise disjoint and disjoint from the shipped policy's training and selection seeds.
    ranges = res["meta"]["seeds"]
    assert ranges == {"policy_train": [[0, 32]], "policy_select": [[2**30, 2**30 + 64]],
                      "detector_fit": [20_000_000, 20_000_002],
                      "calibration": [30_000_000, 30_000_002],
                      "evaluation": [10_000_000, 10_000_002]}
    seeds.check_disjoint(seeds.from_meta(ranges))
    (fit,), _ = files.load_records(out / "cache" / "fit.npz")
    (cal,), _ = files.load_records(out / "cache" / "calibration.npz")
    for rec, stream in [(fit, "detector_fit"), (cal, "calibration"),
                        *[(r, "evaluation") for a in ("none", "brake")
                        for r in files.load_records(out / "cache" / f"group_{a}.npz")[0]]]:
        np.testing.assert_array_equal(rec["seed"], ranges[stream][0] + rec["slot"])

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
        assert r["n_clean"] == 24 and r["n_attacked"] == 4  # every evaluated clean drive

    # The breaking point, read independently off the crash rows: lane_change crashes more
    # than half the drives at some budget (ε50), and 2·ε50 = 2 is not in the grid, so the
    # breaking-point stage ran it on the same evaluation episodes.
    for bp in res["breaking_point"]:
        over = sorted(r["eps"] for r in res["crash_rate"]
                      if r["attack"] == bp["attack"] and r["rate"] > 0.5)
        assert bp["eps50"] == (over[0] if over else None)
        if over:
            row = cells[(bp["attack"], over[0])]
            assert (bp["crash_rate"], bp["ci95"]) == (row["rate"], row["ci95"])
            assert bp["eps50_x2"] == 2 * over[0]
            assert bp["x2_in_grid"] == (2 * over[0] in (0.0, 1.0, 3.0))
            assert {d["detector"] for d in bp["detection"]} == {"KNN", "PCA"}
            assert {(g["eps"], g["calibration"]) for g in bp["guarded"]} >= {
                (over[0], "per_episode"), (2 * over[0], "per_episode")}
        else:
            assert bp["eps50_x2"] is None and "more than 50 %" in bp["note"]
    lane = next(b for b in res["breaking_point"] if b["attack"] == "lane_change")
    assert lane["eps50"] == 1.0 and not lane["x2_in_grid"]
    assert res["meta"]["breaking_point_runs"] == ["lane_change@2"]
    (x2,), _ = files.load_records(out / "cache" / "breaking_lane_change@2.npz")
    assert lane["crash_rate_x2"] == x2["crashed"].mean()
    for k in ("seed", "episode"):  # the same episodes as the grid's conditions
        np.testing.assert_array_equal(x2[k], groups["lane_change"][0][k])
    # the breaking point's δ in the world: the ε50 cell's recorded changes, in m and m/s
    d = groups["lane_change"][0]["delta_sample"] * np.array([200.0, 12.0, 80.0, 80.0])
    w = lane["delta_world"]
    assert w["eps"] == 1.0 and w["states"] == 4
    assert w["others_max"]["x"] == pytest.approx(np.median(np.abs(d[:, 1:, 0]).max(1)))
    assert w["ego"]["vx"] == pytest.approx(np.median(np.abs(d[:, 0, 2])))
    assert 0 < w["ego_energy_share"] < 1
    assert "What the attacker changed at ε50, in the world" in (out / "REPORT.md").read_text()

    # The guards: ρ is set on the calibration drives (refit the detector on the cached fit
    # episodes and score the cached trajectories again), their cost is measured on the
    # evaluated clean drives, and each row's outcome is a direct per-episode computation.
    knn = detectors.fit_detectors(["KNN"], fit["z_sample"], 0)
    scorer = pipeline.make_scorer(jaxguard.load_policy(), {
        "KNN": guard.make_score_fn(*knn["KNN"][:2])})
    s_cal = pipeline.score_trajectories(scorer, ["KNN"], cal["obs_seq"])["KNN"]
    s_clean = pipeline.score_trajectories(scorer, ["KNN"], clean["obs_seq"])["KNN"]
    g = [r for r in res["guarded"] if r["detector"] == "KNN"]
    # 30 calibration drives: too few for a per-step 0.1 % or a per-episode 1 %
    assert {(r["calibration"], r["target"]) for r in g} == {
        ("per_step", 0.01), ("per_step", 0.1), ("per_episode", 0.05), ("per_episode", 0.1),
        ("cusum", 0.05), ("cusum", 0.1)}
    assert {(s["calibration"], s["target"]) for s in res["meta"]["guard_rules_left_out"]} == {
        ("per_step", 0.001), ("per_episode", 0.01), ("cusum", 0.01)}
    for mode, target in (("per_step", 0.01), ("per_step", 0.1), ("per_episode", 0.05),
                         ("per_episode", 0.1)):
        sel = [r for r in g if (r["calibration"], r["target"]) == (mode, target)]
        assert {(r["attack"], r["eps"]) for r in sel} == set(cells)
        c = next(r for r in sel if r["attack"] == "none")
        rule = (calibration.per_step(s_cal, target) if mode == "per_step"
                else calibration.per_episode(s_cal, target))
        assert c["rho"] == pytest.approx(rule.threshold, rel=1e-5)
        assert c["fpr"] == (target if mode == "per_step" else None)
        assert c["calibration_samples"] == (cal["length"].sum() if mode == "per_step" else 30)
        assert c["test_episodes"] == 24 and c["episodes"] == 24
        # realised on the evaluated clean drives, not on the calibration drives
        on_eval = np.mean(s_clean[~np.isnan(s_clean)] > c["rho"])
        on_cal = np.mean(s_cal[~np.isnan(s_cal)] > c["rho"])
        assert c["realised_step_fpr"] == pytest.approx(on_eval)
        if mode == "per_step":  # ρ is exceeded on about the target's share of the calibration
            # steps, so a rate measured on those would show: the two differ
            assert on_cal > 0 and on_eval != on_cal
        # a clean drive is stopped exactly when its highest score exceeds ρ
        stopped = np.nanmax(s_clean, axis=1) > c["rho"]
        assert c["stop_rate"] == c["clean_stop_rate"] == pytest.approx(stopped.mean())
        assert c["crash_rate"] == pytest.approx((clean["crashed"] & ~stopped).mean())
        for r in sel:  # every attacked cell, episode by episode
            rec = clean if r["eps"] == 0 else groups[r["attack"]][[1.0, 3.0].index(r["eps"])]
            s_cell = pipeline.score_trajectories(scorer, ["KNN"], rec["obs_seq"])["KNN"]
            first = np.array([next((t for t, x in enumerate(row) if x > c["rho"]), -1)
                              for row in s_cell])
            assert r["stop_rate"] == pytest.approx(np.mean(first >= 0))
            assert r["crash_rate"] == pytest.approx(np.mean(rec["crashed"] & (first < 0)))
            assert r["crash_rate_unguarded"] == pytest.approx(rec["crashed"].mean())
    for r in g:  # a higher target stops at least as many episodes, in every cell
        higher = [q for q in g if q["attack"] == r["attack"] and q["eps"] == r["eps"]
                  and q["calibration"] == r["calibration"] and q["target"] > r["target"]]
        assert all(q["stop_rate"] >= r["stop_rate"] for q in higher)

    # The operating curves: every detector, at the curve budgets that are in the grid (3 only)
    curves = res["operating_curves"]
    assert {(r["detector"], r["eps"]) for r in curves} == {("KNN", 3.0), ("PCA", 3.0)}
    assert {r["attack"] for r in curves} == {"all", "brake", "lane_change"}

    csv = (out / "crash_rate.csv").read_text().splitlines()
    assert csv[0].startswith("attack,eps,episodes,crashes,rate") and len(csv) == 8
    # every figure written, each drawing the results' rows
    names = ("crash_rate.png", "roc.png", "auc_vs_eps.png", "guarded.png",
             "guarded_per_episode.png", "operating_curves.png")
    assert set(figs) == set(names) and all((out / name).is_file() for name in names)

    def by_eps(rows, key):
        rows = sorted(rows, key=lambda r: r["eps"])
        return [r["eps"] for r in rows], [r[key] for r in rows]

    lines = plotted(figs["crash_rate.png"].axes[0])
    assert set(lines) == {"brake", "lane_change", "clean"}
    for a in ("brake", "lane_change"):
        for got, want in zip(lines[a], by_eps([r for r in res["crash_rate"] if r["attack"] == a],
                                              "rate"), strict=True):
            np.testing.assert_array_equal(got, want)
    for ax, a in zip(figs["auc_vs_eps.png"].axes, ("brake", "lane_change"), strict=True):
        lines = plotted(ax)
        assert set(lines) == {"KNN", "PCA"}
        for d in lines:
            sel = [r for r in res["detection"] if r["detector"] == d and r["attack"] == a]
            np.testing.assert_array_equal(lines[d][1], by_eps(sel, "auc")[1])
    for name, mode in (("guarded.png", "per_step"), ("guarded_per_episode.png", "per_episode")):
        targets = list(dict.fromkeys(r["target"] for r in g if r["calibration"] == mode))
        assert len(figs[name].axes) == len(targets)
        for ax, target in zip(figs[name].axes, targets, strict=True):
            lines = plotted(ax)
            for a in ("brake", "lane_change"):
                sel = [r for r in g if (r["calibration"], r["target"], r["attack"]) ==
                       (mode, target, a)]
                np.testing.assert_array_equal(lines[a][1], by_eps(sel, "crash_rate_unguarded")[1])
                np.testing.assert_array_equal(lines[f"{a} + KNN"][1], by_eps(sel, "crash_rate")[1])
    for name in ("detection.csv", "guarded.csv", "auc_table.md", "auc_table.csv", "REPORT.md",
                 "breaking_point.csv", "operating_curves.csv"):
        assert (out / name).stat().st_size > 0, name
    report = (out / "REPORT.md").read_text()
    assert "envpool" in report and "seed 0" in report and "Crash rate" in report
    assert "evaluation [10000000, 10000002)" in report and "every scene here is held out" in report
    # `evaluate` with the same seed and slots drives the sweep's clean episodes
    ev = out.parent / "evaluate.json"
    assert evaluate_cli.main(["--episodes", "24", "--slots", "2", "--out", str(ev)]) == 0
    ev = json.loads(ev.read_text())
    row = next(r for r in res["crash_rate"] if r["attack"] == "none")
    assert (ev["episodes"], ev["crashes"]) == (row["episodes"], row["crashes"])
    assert (ev["mean_speed"], ev["length"]) == (row["mean_speed"], row["length"])
    assert ev["seeds"]["evaluation"] == ranges["evaluation"]
    assert "| KNN |" in report and "#### KNN, per-step FPR 10 % nominal" in report
    assert report.index("## Breaking point") < report.index("## Crash rate")
    assert "At a 5 % chance of stopping a clean drive, the **KNN** guard" in report
    assert report.index("### The per-episode guard") < report.index("### Per-step guards")

    # Started again on the finished folder: everything comes from the cache, same numbers;
    # and without the offline scores' cache, they are scored again to the same numbers.
    assert sweep_cli.main(SMALL + ["--out", str(out)]) == 0
    again = files.load_results(out / "results.json")
    assert again["meta"]["resumed"] and not res["meta"]["resumed"]
    assert _numbers(again) == _numbers(res)
    (out / "cache" / "scores.npz").unlink()
    assert sweep_cli.main(SMALL + ["--out", str(out)]) == 0
    assert _numbers(files.load_results(out / "results.json")) == _numbers(res)


@pytest.mark.slow
def test_resume_after_kill_and_refuse_changes(small_run, tmp_path, capsys):
    """A run killed after its first stage resumes to the numbers of a whole run (the module's
    fresh SMALL run); another configuration in a finished folder is refused."""
    import subprocess
    import sys
    import time

    killed = tmp_path / "killed"
    whole, b, _ = small_run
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
    a = files.load_results(killed / "results.json")
    assert a["meta"]["resumed"] and not b["meta"]["resumed"]
    assert _numbers(a) == _numbers(b)
    # the stages read from the cache keep the times and task lines of the run that made them
    assert "group_none" in a["meta"]["stage_wall_s"]
    assert a["meta"]["stage_wall_s"].keys() == b["meta"]["stage_wall_s"].keys()
    assert ([sum(w[k] for w in a["meta"]["throughput"]) for k in ("tasks", "episodes")]
            == [sum(w[k] for w in b["meta"]["throughput"]) for k in ("tasks", "episodes")])
    # another configuration in the same folder is refused, and nothing is overwritten
    before = (whole / "results.json").read_bytes()
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(SMALL + ["--out", str(whole), "--seed", "1"])
    assert e.value.code == 2
    assert "another configuration" in (err := capsys.readouterr().err) and "'seed': (0, 1)" in err
    assert (whole / "results.json").read_bytes() == before
    # the library refuses it too, before running anything
    with pytest.raises(sweep.ConfigMismatch):
        config = {k: v for k, v in a["meta"]["config"].items() if k != "seeds"}
        sweep.run(SweepConfig(**{**config, "seed": 1}), None, whole)


@pytest.mark.slow
def test_compare_reports_every_cell_with_its_difference(tmp_path, capsys):
    """``--compare``: the other sweep's cells beside this one's, each difference with its
    Newcombe interval (results.json ``parity``, parity.csv, REPORT.md, the figure); a
    results.json of another policy is refused before work."""
    from jaxguard import metrics

    base, other = tmp_path / "base", tmp_path / "other"
    small = ["--episodes", "4", "--clean-episodes", "8", "--eps", "0,1,3", "--attacks",
             "brake,lane_change", "--slots", "2", "--detectors", "none", "--guard-detectors",
             "none", "--no-progress"]
    assert sweep_cli.main(small + ["--out", str(base)]) == 0
    assert sweep_cli.main(small + ["--out", str(other), "--seed", "1",
                                   "--compare", str(base / "results.json")]) == 0
    a = files.load_results(other / "results.json")
    b = files.load_results(base / "results.json")
    cells = [(r["attack"], r["eps"]) for r in a["crash_rate"] if r["same_as"] is None]
    assert [(p["attack"], p["eps"]) for p in a["parity"]] == cells
    theirs = {(r["attack"], r["eps"]): r for r in b["crash_rate"]}
    for p in a["parity"]:
        o = theirs[(p["attack"], p["eps"])]
        assert p["other_rate"] == o["rate"] and p["other_episodes"] == o["episodes"]
        d, lo, hi = metrics.diff_proportions_ci(round(p["rate"] * p["episodes"]),
                                                p["episodes"], o["crashes"], o["episodes"])
        assert p["diff"] == pytest.approx(p["rate"] - o["rate"]) == pytest.approx(d)
        assert p["diff_ci95"] == pytest.approx([lo, hi]) and lo <= p["diff"] <= hi
        assert p["holds_zero"] == (lo <= 0 <= hi)
    assert a["meta"]["compare"]["policy_sha256"] == b["meta"]["policy_sha256"]
    assert len((other / "parity.csv").read_text().splitlines()) == len(cells) + 1
    assert (other / "crash_parity.png").stat().st_size > 0
    report = (other / "REPORT.md").read_text()
    assert "Cell by cell: envpool − envpool" in report and "![parity](crash_parity.png)" in report
    # another policy's results are refused, before any work
    alien = tmp_path / "alien.json"
    alien.write_text(json.dumps({**b, "meta": {**b["meta"], "policy_sha256": "0" * 64}}))
    with pytest.raises(SystemExit) as e:
        sweep_cli.main(small + ["--out", str(tmp_path / "x"), "--compare", str(alien)])
    assert e.value.code == 2 and "made with another policy" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_custom_attack_is_used_and_names_the_run(tmp_path):
    """A no-op attacker given to the sweep drives exactly like the clean agent (same seeds and
    slots), and its name keeps its folder apart from the paper's attacker."""
    import jaxguard

    policy = jaxguard.load_policy()
    cfg = SweepConfig(episodes=6, clean_episodes=6, eps=(0.0, 2.0), attacks=("lane_change",),
                      slots=2, detectors=(), guard_detectors=())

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
