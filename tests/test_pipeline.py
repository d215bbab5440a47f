"""The pipeline under the studies (jaxguard/studies/pipeline.py): ε50 on constructed curves with
known answers (and the same answer in every study), the guard fitted on the detector_fit stream
and calibrated on the calibration stream of a tiny real run, the noise control's norm and keys,
the seed streams, and the one validation error from the library to argparse's exit 2."""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cli_fails

import jaxguard
from jaxguard import calibration, seeds
from jaxguard.studies import defences, operating, pipeline, render, security
from jaxguard.studies.pipeline import ConfigError

# --------------------------------------------------------------------------- ε50


def test_eps50_is_the_smallest_budget_strictly_over_half():
    hit = pipeline.eps50([(0.0, 0.0), (0.01, 0.5), (0.02, 0.51), (0.05, 0.9), (0.1, 0.3)])
    # 0.5 itself is not over half; the dip at 0.1 after it does not matter
    assert hit == pipeline.Eps50(0.02, 0.51, 2, 0.1, None)
    # any order: the smallest budget, not the first point, and its index in the input
    hit = pipeline.eps50([(0.1, 0.7), (0.05, 0.6), (0.0, 0.0)])
    assert (hit.eps, hit.rate, hit.index, hit.max_eps) == (0.05, 0.6, 1, 0.1)
    # the clean point counts: a policy that crashes clean breaks at 0
    assert pipeline.eps50([(0.0, 0.8), (1.0, 1.0)]).eps == 0.0
    # two points at one budget: the first
    assert pipeline.eps50([(0.5, 0.9), (0.5, 0.6)]).index == 0


def test_eps50_none_says_where_the_curve_peaked():
    hit = pipeline.eps50([(0.0, 0.0), (1.0, 0.5), (0.5, 0.5), (3.0, 0.2)])
    assert (hit.eps, hit.rate, hit.index, hit.max_eps) == (None, None, None, 3.0)
    # the highest rate, at its smallest budget among ties
    assert hit.note == "no budget of the grid exceeds 50 % (the most: 50.0 % at eps = 0.5)"
    assert pipeline.eps50([(0.1, 0.25)], over="crashes more than 50 % of drives").note == (
        "no budget of the grid crashes more than 50 % of drives (the most: 25.0 % at eps = 0.1)")
    assert pipeline.eps50([(0.1, float("nan"))]).eps is None  # NaN is not over half
    empty = pipeline.eps50([])
    assert empty.eps is None and empty.max_eps is None and "no budget" in empty.note


def test_every_study_reads_one_curve_the_same():
    """The sweep's breaking point, the security study's and the defences' ε50 of one curve."""
    grid = (0.0, 0.01, 0.02, 0.05, 0.1)
    for rates, want in [((0.05, 0.2, 0.5, 0.51, 0.4), 0.05), ((0.05, 0.3, 0.4, 0.5, 0.2), None),
                        ((0.05, 0.9, 1.0, 1.0, 1.0), 0.01)]:
        crash = [{"attack": "speed", "eps": e, "rate": r, "episodes": 100, "ci95": [r, r]}
                 for e, r in zip(grid, rates)]
        extra = [{**crash[0], "eps": 2 * e, "rate": 1.0} for e in grid]  # every 2·ε50
        assert operating.breaking_point("speed", crash, extra, [], [])["eps50"] == want
        curves = [{"detector": "KNN", "attacker": "adaptive", "attack": "all", "eps": e,
                   "success": r, "target_rate": r} for e, r in zip(grid, rates)]
        (sec,) = [r for r in security.breaking_points(curves) if r["detector"] == "KNN"]
        assert sec["eps50"] == want
        cells = [{"row": "none", "attacker": "paper", "attack": "speed", "eps": e,
                  "crash_rate": r} for e, r in zip(grid[1:], rates[1:])]
        (dfc,) = defences.eps50_rows(cells, ["none"], ["speed"])
        assert dfc["eps50"] == want and dfc["max_eps"] == 0.1
        # each study's rows keep their keys
        assert set(dfc) == {"row", "attacker", "attack", "eps50", "crash_rate", "max_eps"}
        assert set(sec) == {"detector", "attacker", "measure", "eps50", "rate", "note"}


# --------------------------------------------------------------------------- the guard


@pytest.fixture(scope="module")
def tiny_streams():
    """The shipped policy's first clean drives of the detector_fit and calibration streams of
    seed 1, on 4 slots (both keeping everything: one compiled step serves the two)."""
    pol = jaxguard.load_policy()
    keep = {"slots": 4, "keep_hidden": True, "keep_trajectory": True}
    (fit,) = pipeline.run_call(pol, pipeline.clean_call("detector_fit", 24, 1, **keep))
    (cal,) = pipeline.run_call(pol, pipeline.clean_call("calibration", 20, 1, **keep))
    return pol, fit, cal


@pytest.mark.slow
def test_the_guard_is_fitted_on_detector_fit_and_calibrated_on_calibration(tiny_streams):
    pol, fit, cal = tiny_streams
    streams = pipeline.seed_streams(1, 4)
    # the drives came from their own streams, so the guard never sees an evaluated scene
    assert set(np.unique(fit["seed"])) <= set(range(*streams["detector_fit"].as_list()))
    assert set(np.unique(cal["seed"])) <= set(range(*streams["calibration"].as_list()))
    guards = pipeline.fit_guards(pol, ["KNN", "PCA"], fit["z_sample"], cal["obs_seq"], 1)
    assert list(guards) == ["KNN", "PCA"]
    real = ~np.isnan(cal["obs_seq"]).any(axis=(2, 3))
    np.testing.assert_array_equal(real.sum(1), cal["length"])
    for name, g in guards.items():
        assert g.calib_scores.shape == real.shape and np.all(np.isnan(g.calib_scores[~real]))
        # every received step scored by the detector fitted on the detector_fit states alone
        direct = np.asarray(g.score_fn(pol.hidden(jnp.asarray(cal["obs_seq"][real]))))
        np.testing.assert_allclose(g.calib_scores[real], direct, rtol=1e-5, atol=1e-6)
        ref = pipeline.fit_detectors([name], fit["z_sample"], 1)[name]
        np.testing.assert_allclose(np.asarray(ref.score_fn(jnp.asarray(fit["z_sample"]))),
                                   np.asarray(g.score_fn(jnp.asarray(fit["z_sample"]))))
        # any rule of jaxguard.calibration, on those scores
        per_ep = g.rule("per_episode", 0.05)
        assert per_ep == calibration.per_episode(g.calib_scores, 0.05)
        stopped = np.mean(np.nanmax(g.calib_scores, axis=1) > per_ep.threshold)
        assert stopped <= 0.05
        assert g.rule("per_step", 0.2) == calibration.per_step(g.calib_scores, 0.2)
    with pytest.raises(ValueError, match="too few"):  # 20 drives are too few for α = 1 %
        guards["KNN"].rule("per_episode", 0.01)


def test_calibrator_covers_every_mode_and_refuses_others():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(200, 40))
    scores[np.arange(40) >= rng.integers(5, 41, 200)[:, None]] = np.nan
    for mode in pipeline.CALIBRATIONS:
        target = 0.05
        rule = pipeline.calibrate(scores, mode, target)
        assert rule.target == target and rule.samples > 0
        if mode in pipeline.SEQUENTIAL:
            # standardised on every 4th drive, calibrated on the others
            held = np.arange(200) % pipeline.STANDARDIZE_EVERY != 0
            assert rule.samples == held.sum() and rule.statistic.name == mode
    with pytest.raises(ValueError, match="unknown calibration 'magic'.*per_step, per_episode"):
        pipeline.calibrator(scores, "magic")


def test_seed_streams_are_disjoint_and_named():
    s = pipeline.seed_streams(3, 5)
    assert list(s) == list(pipeline.STREAMS) == ["detector_fit", "calibration", "evaluation"]
    assert s["evaluation"].as_list() == [13_000_000, 13_000_005]
    seeds.check_disjoint(s)
    call = pipeline.clean_call("calibration", 7, 3, keep_trajectory=True)
    assert call.conditions == pipeline.CLEAN and call.episodes == 7
    assert call.kwargs == {"seed": 33_000_000, "keep_trajectory": True}


# --------------------------------------------------------------------------- the noise control


def test_noise_attack_has_the_budgets_norm_and_a_key_per_row():
    obs = jnp.zeros((6, 5, 4)).at[:, :, 0].set(0.3)
    eps = jnp.array([0.0, 0.01, 0.05, 0.1, 0.5, 1.0], jnp.float32)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(jnp.arange(6))
    x = pipeline.noise_attack(None, obs, None, eps, keys)  # the model and target are unused
    d = np.linalg.norm(np.asarray(x - obs).reshape(6, -1), axis=1)
    np.testing.assert_allclose(d, np.asarray(eps), rtol=1e-5, atol=1e-7)
    # a row's noise is its key's alone, whatever batch it runs in
    np.testing.assert_array_equal(np.asarray(pipeline.noise_attack(None, obs[2:3], None,
                                                                   eps[2:3], keys[2:3])),
                                  np.asarray(x[2:3]))
    same = jnp.full(6, 0.5, jnp.float32)
    rows = np.asarray(pipeline.noise_attack(None, obs, None, same, keys) - obs).reshape(6, -1)
    assert len({tuple(np.round(r, 6)) for r in rows}) == 6  # other keys, other directions


# --------------------------------------------------------------------------- validation


def test_config_error_names_the_field_and_the_flag():
    e = ConfigError("guard_fprs", ": rates must lie in (0, 1), got [1.0]")
    assert isinstance(e, ValueError) and e.field == "guard_fprs"
    assert str(e) == "guard_fprs: rates must lie in (0, 1), got [1.0]"
    assert e.flag_message == "--guard-fprs: rates must lie in (0, 1), got [1.0]"
    with pytest.raises(ConfigError) as info:
        pipeline.check_executor("dask", None, None, None)
    assert info.value.field == "executor" and "one of local, ray, got 'dask'" in str(info.value)
    for args, field in (((("local", "auto", None, None)), "ray_address"),
                        (("local", None, 0, None), "workers"), (("ray", None, 2, 0), "block")):
        with pytest.raises(ConfigError) as info:
            pipeline.check_executor(*args)
        assert info.value.field == field
    pipeline.check_executor("ray", "auto", 2, 8)


def test_cli_errors_exit_2_naming_the_flag(capsys):
    parser = argparse.ArgumentParser(prog="p")

    def main(argv):
        with pipeline.cli_errors(parser):
            raise ConfigError(argv[0], " must be >= 1, got 0")

    cli_fails(main, ["train_samples"], capsys, "p: error: --train-samples must be >= 1, got 0")

    def other(argv):
        with pipeline.cli_errors(parser):
            raise ValueError("plain words")

    cli_fails(other, [], capsys, "p: error: plain words")


@pytest.mark.parametrize("make, field", [
    (lambda: security.SecurityConfig(fpr=1.0), "fpr"),
    (lambda: security.SecurityConfig(attacks=("swerve",)), "attacks"),
    (lambda: security.SecurityConfig(closed_loop_lam="big"), "closed_loop_lam"),
    (lambda: security.SecurityConfig(executor="dask"), "executor"),
    (lambda: defences.DefencesConfig(robust_guard="knn"), "robust_guard"),
    (lambda: defences.DefencesConfig(noise_speed_ms=-1.0), "noise_speed_ms"),
    (lambda: defences.DefencesConfig(seed=-1), "seed"),
    (lambda: render.validate(render.RenderConfig(eps=0.0)), "eps"),
    (lambda: render.validate(render.RenderConfig(detector="SVM")), "detector"),
])
def test_every_study_raises_the_one_error(make, field):
    with pytest.raises(ConfigError) as info:
        make()
    assert info.value.field == field and str(info.value).startswith(field)


def _outcomes(rate, n=4):
    """``n`` outcomes, ``round(rate * n)`` of them True."""
    k = round(rate * n)
    return np.array([True] * k + [False] * (n - k))


def test_eps50_on_the_curve_has_known_values():
    """The interpolated ε50 on curves with a known answer: linear in log ε between the points
    around 50 % (√2 between 1 and 2 at rates 0.25 → 0.75), linear in ε from the clean point,
    a dip pooled away (pool adjacent violators) before the crossing is read, None where the
    curve never crosses or the clean run already does; the interval holds the point and
    narrows with more drives; a curve without its clean point is refused."""
    got = pipeline.eps50_interpolated({0.0: _outcomes(0), 1.0: _outcomes(0.25),
                                       2.0: _outcomes(0.75)})
    assert got["eps50_interp"] == pytest.approx(2 ** 0.5)
    got = pipeline.eps50_interpolated({0.0: _outcomes(0), 0.1: _outcomes(1.0)})
    assert got["eps50_interp"] == pytest.approx(0.05)
    got = pipeline.eps50_interpolated({0.0: _outcomes(0, 10), 1.0: _outcomes(0.6, 10),
                                       2.0: _outcomes(0.4, 10), 3.0: _outcomes(1.0, 10)})
    assert got["eps50_interp"] == pytest.approx(2.0)  # 0.6, 0.4 pool to 0.5: not over
    none = pipeline.eps50_interpolated({0.0: _outcomes(0), 1.0: _outcomes(0.5)})
    assert none == {"eps50_interp": None, "eps50_interp_ci95": None}
    clean = pipeline.eps50_interpolated({0.0: _outcomes(0.75), 1.0: _outcomes(1.0)})
    assert clean["eps50_interp"] is None
    widths = []
    for n in (100, 10000):
        c = {0.0: _outcomes(0.05, n), 0.01: _outcomes(0.3, n), 0.02: _outcomes(0.55, n),
             0.05: _outcomes(0.9, n)}
        r = pipeline.eps50_interpolated(c, seed=3)
        lo, hi = r["eps50_interp_ci95"]
        assert lo <= r["eps50_interp"] <= hi
        widths.append(hi - lo)
        assert r == pipeline.eps50_interpolated(c, seed=3)  # seeded
    assert widths[1] < widths[0] / 3
    with pytest.raises(ValueError, match="clean point eps = 0"):
        pipeline.eps50_interpolated({1.0: _outcomes(1.0)})
