"""The certified guard in closed loop (jaxguard.smoothing.Smoothed as the engine's decision,
jaxguard/studies/certify.py, experiments/certify.py): a smoothed policy with vanishing noise is
the base policy, drive for drive, every step certified to the largest radius n draws allow; the
guard's offline stop and crash rule on known drives; the attackers who know the smoothing stay
in the threat set and move the soft vote their way; the study writes per r the clean stop rate
with its interval and per attack the crash and stop rates, resumes from its cache, and refuses
bad flags by name."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_driving_states, cli_fails

import jaxguard
from experiments import certify as certify_cli
from jaxguard import attacked_rollouts, attacks, files, seeds, smoothing, threats
from jaxguard.studies import certify


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


def test_a_smoothed_policy_with_vanishing_noise_is_the_base_policy(policy):
    """σ = 1e-7 m and m/s: every draw votes for the base action, so the smoothed drives are the
    base policy's, step for step, and each step's count is n (the radius σ·Φ⁻¹(β^(1/n)))."""
    geo = threats.get("perception").on(policy.scenario())
    dec = smoothing.Smoothed(1e-7, n0=4, n=16, geometry=geo, batch=16)
    first = seeds.stream_start("evaluation", 0)
    conds = [attacked_rollouts.Condition("none", 0.0)]
    (base,) = attacked_rollouts.run_conditions(policy, conds, 6, slots=3, seed=first,
                                               keep_actions=True)
    (sm,) = attacked_rollouts.run_conditions(policy, conds, 6, slots=3, seed=first,
                                             keep_actions=True,
                                             decision=dec)
    for k in ("crashed", "length", "mean_speed", "action_seq"):
        np.testing.assert_array_equal(sm[k], base[k], err_msg=k)
    c = sm["top_count_seq"]
    real = np.arange(c.shape[1])[None] < sm["length"][:, None]
    assert np.all(c[real] == 16) and np.all(np.isnan(c[~real]))
    R = smoothing.radii(c, 16, 1e-3, 1e-7)
    np.testing.assert_allclose(R[real], 1e-7 * 0.38365, rtol=1e-4)  # Φ⁻¹(0.001^(1/16))
    with pytest.raises(ValueError, match="sigma must be a finite number > 0"):
        smoothing.Smoothed(0.0)


def test_the_guard_rule_on_known_drives():
    """A drive stops at its first step with R < r; it crashes guarded only if it crashed and
    never stopped; abstentions (−inf) stop at any r; NaN past the end is no step."""
    R = np.array([[1.0, 0.4, 1.0, np.nan], [1.0, 1.0, 1.0, 1.0], [-np.inf, 1.0, np.nan, np.nan]])
    rec = {"crashed": np.array([True, True, False])}
    np.testing.assert_array_equal(smoothing.first_below(R, 0.5), [1, -1, 0])
    np.testing.assert_array_equal(smoothing.first_below(R, 0.3), [-1, -1, 0])
    g = certify.guarded(rec, R, 0.5)
    assert g["stop"]["rate"] == pytest.approx(2 / 3) and g["crash"]["rate"] == pytest.approx(1 / 3)
    assert g["steps_to_stop"] == pytest.approx(0.5)
    g = certify.guarded(rec, R, 0.3)
    assert g["crash"]["rate"] == pytest.approx(2 / 3)
    assert g["stop"]["ci95"][0] < 1 / 3 < g["stop"]["ci95"][1]


@pytest.mark.slow
def test_the_attackers_who_know_the_smoothing(policy):
    """On real states, both EOT attackers stay inside the perception threat set (world-unit ℓ2
    ≤ ε, the ego row untouched) and move the smoothed policy's soft vote their way: towards
    the target for ``eot``, away from the clean smoothed action for ``abstain``."""
    obs = jnp.asarray(clean_driving_states(policy, 8, 3, 2))
    geo = threats.get("perception").on(policy.scenario())
    model = attacked_rollouts.agent_model(policy.actor, policy.params["actor"])
    keys = jax.random.split(jax.random.PRNGKey(0), len(obs))
    clean = np.asarray(policy.act(obs))
    target = jnp.asarray((clean + 1) % 5, jnp.int32)
    eps = jnp.full(len(obs), 1.0, jnp.float32)
    cfg = attacks.PGDConfig(relative_step=True)
    eta = smoothing._attack_noise(keys, obs, 0.5, 64, geo)
    soft0 = np.asarray(smoothing._mean_softmax(model, obs, eta))
    for aim in ("target", "abstain"):
        attack = smoothing.eot_attack(cfg, 0.5, 16, geo, aim)
        assert smoothing.eot_attack(cfg, 0.5, 16, geo, aim) is attack  # memoised
        x = attack(model, obs, target, eps, keys)
        size = np.asarray(threats.size(geo, x - obs))
        assert np.all(size <= 1.0 + 1e-4) and size.max() > 0.5
        np.testing.assert_array_equal(np.asarray(x)[:, 0], np.asarray(obs)[:, 0])  # the ego
        soft = np.asarray(smoothing._mean_softmax(model, x, eta))
        rows = np.arange(len(obs))
        if aim == "target":
            gain = soft[rows, np.asarray(target)] - soft0[rows, np.asarray(target)]
        else:
            top = soft0.argmax(1)
            gain = soft0[rows, top] - soft[rows, top]
        assert np.mean(gain > 0) >= 0.75 and np.median(gain) > 0, (aim, gain)
    with pytest.raises(ValueError, match="aim must be 'target' or 'abstain'"):
        smoothing.eot_attack(cfg, 0.5, 4, geo, "crash")


TINY = ["--episodes", "4", "--attack-episodes", "4", "--n0", "8", "--n", "64",
        "--eot-draws", "2", "--steps", "2", "--eps", "1", "--attacks", "speed",
        "--radii", "0.1,1", "--no-progress"]


WHO = ",".join((*certify.ATTACKERS, "mad"))
"""The study's own attackers and MAD, a named attack without a schedule, on the base policy."""


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    """The study on TINY with the conservative policy: its folder and results."""
    out = tmp_path_factory.mktemp("certify") / "c"
    assert certify_cli.main(TINY + ["--conservative", "--attackers", WHO, "--out",
                                    str(out)]) == 0
    return out, files.load_results(out / "results.json")


@pytest.mark.slow
def test_the_study_writes_its_rates_and_resumes(tiny_study, capsys):
    """Every part's rates (the conservative policy's too) in results.json and REPORT.md; a rerun
    reads every run back; another configuration's folder is refused by name."""
    out, res = tiny_study
    argv = TINY + ["--conservative", "--attackers", WHO]
    assert {"base", "smoothed", "clean_curve", "attacked", "meta"} <= set(res)
    assert [c["r"] for c in res["clean_curve"]] == [0.1, 1.0]
    for c in res["clean_curve"]:
        assert 0 <= c["stop"]["rate"] <= 1 and len(c["stop"]["ci95"]) == 2
        assert c["stop"]["ci95"][0] <= c["stop"]["rate"] <= c["stop"]["ci95"][1]
    assert [(a["attacker"], a["attack"], a["eps"]) for a in res["attacked"]] == [
        *((name, "speed", 1.0) for name in certify.ATTACKERS), ("mad", "mad", 1.0)]
    mad = res["attacked"][-1]  # its own loss: no target share, but it moves the scene
    assert mad["target_frac"] is None and 0 < mad["mean_delta"] <= 1.0 + 1e-5
    (top,) = res["strongest"]  # every attacker and MAD compete for the cell
    assert top["crash_rate"] == max(a["guarded"]["crash"]["rate"] for a in res["attacked"])
    for a in res["attacked"]:
        assert a["episodes"] == 4 and {"crash", "stop"} <= set(a["guarded"])
        # the guard at r = ε stops where the clean curve at that r would, or more
        assert a["clean_guarded"] == {k: res["clean_curve"][1][k] for k in ("stop", "crash")}
    assert res["meta"]["units"] == "m and m/s" and res["meta"]["config"]["n"] == 64
    for f in ("REPORT.md", "certify.png"):
        assert (out / f).stat().st_size > 0
    (cons,) = res["conservative"]  # one r = ε = 1: its clean drives and every attacker
    assert cons["r"] == 1.0 and cons["decision"]["k_lane"] == 65  # n = 64: never certified
    assert cons["clean"]["episodes"] == 4 and cons["clean"]["lane_share"] == 0
    assert [a["attacker"] for a in cons["attacked"]] == WHO.split(",")
    for a in cons["attacked"]:
        assert a["crash_rise"] == a["crash"]["rate"] - cons["clean"]["crash"]["rate"]
        assert 0 <= a["cautious_share"] <= 1
    report = (out / "REPORT.md").read_text()
    assert "clean stop" in report and "The conservative policy" in report
    capsys.readouterr()
    # a second run reads every run back from the cache: the same numbers
    assert certify_cli.main(argv + ["--out", str(out)]) == 0
    again = files.load_results(out / "results.json")
    assert again["attacked"] == res["attacked"] and again["meta"]["resumed"]
    assert again["conservative"] == res["conservative"]
    assert again["meta"]["stage_wall_s"] == res["meta"]["stage_wall_s"]
    # another configuration's folder is refused by name, before any work
    cli_fails(certify_cli.main, argv + ["--sigma", "0.3", "--out", str(out)], capsys, "sigma")


def test_the_defences_comparisons_certified_rows_drive_as_the_study(tiny_study, tmp_path):
    """The defences comparison's certified rows (python -m experiments.defences --rows
    certified,conservative) with the study's smoothing: their clean drives are the study's,
    drive for drive (the guard's clean stops at r and the conservative policy's crashes and
    speed), and each guarded cell is its cached drives judged at r offline."""
    from jaxguard import files
    from jaxguard.studies import defences

    _, res = tiny_study
    cfg = defences.DefencesConfig(
        threat="perception", rows=("certified", "conservative"), eps=(0.0, 1.0),
        attacks=("speed",), episodes=4, certified_r=1.0, smoothing_n0=8, smoothing_n=64,
        eot_draws=2, aware_steps=2, progress=False, out=tmp_path / "d")
    d = defences.run(cfg, log=lambda line: None)
    assert cfg.policies == ("smoothing_base",) and "smoothing_base" in d["meta"]["policies"]
    assert d["guards"] == {}  # no hidden-state guard was fitted for the certified rows
    cost = {c["row"]: c for c in d["clean_cost"]}
    at1 = next(c for c in res["clean_curve"] if c["r"] == 1.0)
    assert cost["certified"]["stop_rate"] == at1["stop"]["rate"]
    assert cost["certified"]["crash_rate"] == at1["crash"]["rate"]
    (cons,) = res["conservative"]
    assert cost["conservative"]["crash_rate"] == cons["clean"]["crash"]["rate"]
    assert cost["conservative"]["stop_rate"] == 0.0
    assert cost["conservative"]["mean_speed"] == pytest.approx(cons["clean"]["mean_speed"])
    for c in d["cells"]:
        assert c["certified"] == (c["eps"] <= 1.0)
    (path,) = (cfg.out / "cache").glob("smoothed_aware_*.npz")
    recs, _ = files.load_records(path)
    for cond, rec in zip(cfg.conditions(), recs, strict=True):
        R = smoothing.radii(rec["top_count_seq"], 64, 0.001, 0.5)
        stopped = (R < 1.0).any(axis=1)
        c = defences.at_eps(d["cells"], "certified", "aware", cond.attack, cond.eps)
        assert c["stop_rate"] == stopped.mean()
        assert c["crash_rate"] == (rec["crashed"].astype(bool) & ~stopped).mean()
    assert d["attackers"]["certified/aware"]["attacker"] == "eot"
    report = (cfg.out / "REPORT.md").read_text()
    assert "Certified rows: randomized smoothing" in report
    assert "EOT through the smoothing noise" in report
    with pytest.raises(ValueError, match="certified_r must be a finite number > 0"):
        defences.DefencesConfig(certified_r=0.0)
    with pytest.raises(ValueError, match="smoothing_n must be an integer >= 1"):
        defences.DefencesConfig(smoothing_n=0)
    with pytest.raises(ValueError, match="smoothing_beta must lie in"):
        defences.DefencesConfig(smoothing_beta=1.0)
    # without a certified row the configuration records none of their fields (earlier
    # folders resume)
    assert not set(defences.DefencesConfig().as_dict()) & set(defences.SMOOTHING_FIELDS)


@pytest.mark.parametrize("argv, needle", [
    (["--sigma", "0"], "--sigma must be a finite number > 0"),
    (["--beta", "1.5"], "--beta must lie in (0, 1)"),
    (["--n", "0"], "--n must be an integer >= 1"),
    (["--radii", "0,1"], "--radii must be finite budgets > 0"),
    (["--attackers", "plain,ghost"], "--attackers: ['ghost']"),
    (["--attacks", "none"], "--attacks: ['none']"),
    (["--threat", "nowhere"], "invalid choice: 'nowhere'"),
])
def test_bad_flags_are_refused_by_name(argv, needle, capsys, tmp_path):
    cli_fails(certify_cli.main, argv + ["--out", str(tmp_path / "x")], capsys, needle)
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_eot_restarts_keep_per_row_the_best_attempt(policy):
    """Three EOT runs per row: each row's result is one of the attempts (attempt 0 is the
    single attacker, to the bit), the one the judge ranks best; the judge's soft vote never
    does worse than the first attempt's; one restart is the attacker itself."""
    obs = jnp.asarray(clean_driving_states(policy, 8, 5, 2))
    geo = threats.get("perception").on(policy.scenario())
    model = attacked_rollouts.agent_model(policy.actor, policy.params["actor"])
    keys = jax.random.split(jax.random.PRNGKey(1), len(obs))
    target = jnp.asarray((np.asarray(policy.act(obs)) + 1) % 5, jnp.int32)
    eps = jnp.full(len(obs), 0.5, jnp.float32)
    cfg = attacks.PGDConfig(steps=5, relative_step=True)
    one = smoothing.eot_attack(cfg, 0.5, 4, geo, "target")
    assert smoothing.eot_restarts(cfg, 0.5, 4, geo) is one
    three = smoothing.eot_restarts(cfg, 0.5, 4, geo, restarts=3)
    assert smoothing.eot_restarts(cfg, 0.5, 4, geo, restarts=3) is three  # memoised
    # compiled, as the engine runs them (op by op, the last bits differ from a compiled call)
    x, pick = attacked_rollouts.attack_rows(policy, three, obs, target, eps, keys,
                                            with_pick=True)
    tries = [attacked_rollouts.attack_rows(policy, one, obs, target, eps,
                                           attacks.attempt_keys(keys, i)) for i in range(3)]
    np.testing.assert_array_equal(np.asarray(tries[0]), np.asarray(
        attacked_rollouts.attack_rows(policy, one, obs, target, eps, keys)))
    for r, i in enumerate(np.asarray(pick)):
        np.testing.assert_array_equal(np.asarray(x)[r], np.asarray(tries[i])[r])
    judge = jax.jit(lambda v: smoothing.eot_judge(0.5, geo)(model, v, target))
    won, rank = (np.stack(v) for v in zip(*(judge(t) for t in tries)))
    best = np.where(won.any(0), np.argmax(won, 0), np.argmin(rank, 0))
    np.testing.assert_array_equal(np.asarray(pick), best)
    assert len(set(np.asarray(pick).tolist())) > 1  # the restarts matter on some rows
    # the judge's direction, on draws of its own: the kept rows carry more of the target's
    # soft vote than the first attempt's
    eta = smoothing._attack_noise(jax.random.split(jax.random.PRNGKey(9), len(obs)), obs, 0.5,
                                  256, geo)
    rows = np.arange(len(obs))
    p = [np.asarray(smoothing._mean_softmax(model, v, eta))[rows, np.asarray(target)]
         for v in (x, tries[0])]
    assert p[0].mean() > p[1].mean()
    with pytest.raises(ValueError, match="restarts must be an integer >= 1"):
        smoothing.eot_restarts(cfg, 0.5, 4, geo, restarts=0)
