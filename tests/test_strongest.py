"""The strongest attacker of a table (jaxguard.metrics.strongest_rows and its ε50) and the
studies that report it: the sweep runs every named attack with its own attacker (the
schedules' numbers unchanged beside them), the defences study and the security study's closed
loop add theirs; a learned set of adversaries picks, per row, the one trained nearest its ε."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxguard import adversary, attackers, envs, files, metrics, shield, smoothing
from jaxguard import policy as policy_lib
from jaxguard.studies import defences, pipeline, security, sweep
from jaxguard.studies.defences import DefencesConfig
from jaxguard.studies.security import SecurityConfig
from jaxguard.studies.sweep import SweepConfig


def _row(attack, eps, rate, **kw):
    return {"attack": attack, "eps": eps, "rate": rate, "ci95": [rate - 0.1, rate + 0.1],
            "episodes": 100, **kw}


def test_strongest_rows_take_the_worst_attacker_of_each_cell():
    rows = [_row("speed", 0.5, 0.2), _row("mad", 0.5, 0.3), _row("speed", 1.0, 0.6),
            _row("mad", 1.0, 0.6), _row("speed", 0.0, 0.05), _row("critic", 2.0, 0.9)]
    got = metrics.strongest_rows(rows)
    assert [(r["eps"], r["which"], r["crash_rate"]) for r in got] == [
        (0.5, "mad", 0.3), (1.0, "speed", 0.6), (2.0, "critic", 0.9)]  # ties: the first
    assert all(r["attack"] == "strongest" and r["episodes"] == 100 for r in got)
    (b,) = metrics.strongest_eps50(got)
    assert (b["eps50"], b["which"], b["crash_rate"]) == (1.0, "speed", 0.6)
    # never above any one attacker's ε50
    for a in ("speed", "mad"):
        own = metrics.eps50([(r["eps"], r["rate"]) for r in rows if r["attack"] == a])
        assert own.eps is None or b["eps50"] <= own.eps
    # per cell (a defence, a guard): each its own curve
    by = metrics.strongest_rows([{**r, "row": "a"} for r in rows]
                                + [{**_row("speed", 0.5, 0.7), "row": "b"}], cell=("row",))
    assert {(r["row"], r["eps"]) for r in by} == {("a", 0.5), ("a", 1.0), ("a", 2.0),
                                                  ("b", 0.5)}
    assert metrics.strongest_eps50([r for r in by if r["row"] == "b"], cell=("row",))[0][
        "eps50"] == 0.5
    none = metrics.strongest_eps50(metrics.strongest_rows([_row("speed", 1.0, 0.4)]))
    assert none[0]["eps50"] is None and "40.0 %" in none[0]["note"]


@pytest.mark.slow
def test_the_sweep_runs_each_attack_with_its_own_attacker_and_reports_the_strongest(tmp_path):
    """Beside MAD, the physical and a timed attack, the speed schedule's drives are the bits
    of a sweep of speed alone; each untargeted group ran its own attacker (its drives differ),
    and the strongest rows are the per-ε maximum of the crash table."""
    policy = policy_lib.load_policy()
    base = {"episodes": 16, "clean_episodes": 8, "eps": (0.0, 2.0), "slots": 8,
            "detectors": (), "guard_detectors": (), "threat": "perception"}
    many = ("speed", "mad", "physical", "timed:speed:3")
    res = sweep.run(SweepConfig(attacks=many, **base), policy, tmp_path / "many",
                    progress=False)
    sweep.run(SweepConfig(attacks=("speed",), **base), policy, tmp_path / "one",
              progress=False)
    load = lambda d, g: files.load_records(tmp_path / d / "cache" / f"{g}.npz")[0]
    for a, b in zip(load("many", "group_speed"), load("one", "group_speed")):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(load("many", "group_mad")[0]["mean_delta"],
                              load("many", "group_speed")[0]["mean_delta"])
    assert (tmp_path / "many" / "cache" / "group_timed_speed_3.npz").exists()
    crash = [r for r in res["crash_rate"] if r["attack"] != "none" and r["same_as"] is None]
    for s in res["strongest"]:
        cell = [r for r in crash if r["eps"] == s["eps"]]
        assert s["crash_rate"] == max(r["rate"] for r in cell)
        assert s["which"] == next(r["attack"] for r in cell if r["rate"] == s["crash_rate"])
    bp = res["strongest_breaking_point"]
    assert bp["units"] == "m and m/s" and "eps50_interp" in bp
    timed = [r for r in crash if r["attack"] == "timed:speed:3"]
    assert all(r["target_frac"] is None for r in timed)
    report = (tmp_path / "many" / "REPORT.md").read_text()
    assert "The strongest attacker of the table" in report
    assert (tmp_path / "many" / "strongest.csv").read_text().startswith("attack,eps,")


def test_the_studies_refuse_what_they_cannot_run():
    with pytest.raises(pipeline.ConfigError, match="learned"):
        sweep.validate(SweepConfig(attacks=("speed", "learned:/nowhere/a.msgpack")))
    with pytest.raises(pipeline.ConfigError, match="K must be"):
        sweep.validate(SweepConfig(attacks=("timed:speed:0",)))
    with pytest.raises(pipeline.ConfigError, match="at least one schedule"):
        defences.validate(DefencesConfig(attacks=("mad",)))
    with pytest.raises(pipeline.ConfigError, match="at least one schedule"):
        security.validate(SecurityConfig(attacks=("mad", "critic")))
    cfg = DefencesConfig(attacks=("speed", "mad", "timed:lane_change:4"))
    assert defences.scheduled(cfg) == ["speed"]
    assert defences.untargeted(cfg) == ["mad", "timed:lane_change:4"]
    assert SecurityConfig(attacks=("mad", "speed")).scheduled == ("speed",)


def test_defences_strongest_names_attacker_and_attack():
    cells = [{"row": "none", "attacker": "paper", "attack": "speed", "eps": 1.0,
              "crash_rate": 0.4, "crash_rate_ci95": [0.3, 0.5], "episodes": 200},
             {"row": "none", "attacker": "aware", "attack": "speed", "eps": 1.0,
              "crash_rate": 0.7, "crash_rate_ci95": [0.6, 0.8], "episodes": 200},
             {"row": "none", "attacker": "paper", "attack": "none", "eps": 0.0,
              "crash_rate": 0.05, "crash_rate_ci95": [0.0, 0.1], "episodes": 200},
             {"row": "shield", "attacker": "paper", "attack": "mad", "eps": 1.0,
              "crash_rate": 0.1, "crash_rate_ci95": [0.0, 0.2], "episodes": 200}]
    got = {r["row"]: r for r in defences.strongest_rows(cells)}
    assert got["none"]["which"] == "aware/speed" and got["none"]["crash_rate"] == 0.7
    assert got["shield"]["which"] == "paper/mad"


def test_the_security_closed_loop_runs_each_untargeted_attack_blind(monkeypatch):
    pol = policy_lib.load_policy()
    cfg = SecurityConfig(attacks=("speed", "mad", "timed:speed:2"), closed_loop_eps=(1.0,),
                         closed_loop_episodes=8)
    g = security.Guard(lambda z: jnp.zeros(z.shape[0]), 0.5, 1.0, None, None)
    calls = security.untargeted_calls(g, cfg, pol)
    assert [a for a, _ in calls] == ["mad", "timed:speed:2"]
    for a, call in calls:
        assert [c.attack for c in call.conditions] == ["none", a]
        assert call.kwargs.get("history", False) == attackers.needs_history(a)
    assert [c.attack for c in security.closed_loop_conditions(cfg)] == ["none", "speed"]


@pytest.fixture(scope="module")
def victim():
    return policy_lib.load_policy("shipped")


def _save_tiny(victim, path, eps):
    adversary.train(adversary.AdversaryConfig(eps=eps, total_steps=512, num_envs=8,
                                              num_steps=64, minibatches=2, seed=int(eps * 10)),
                    path, victim=victim, progress=False)


def test_a_learned_set_attacks_each_row_with_the_adversary_of_the_nearest_budget(
        tmp_path, victim):
    for e in (0.5, 2.0):
        _save_tiny(victim, tmp_path / f"adv_e{e:g}", e)
    pattern = str(tmp_path / "adv_e{eps}.msgpack")
    assert sorted(adversary.expand(pattern)) == [0.5, 2.0]
    geo = None
    both = adversary.learned_attack(pattern, geo)
    lo = adversary.learned_attack(tmp_path / "adv_e0.5.msgpack", geo)
    hi = adversary.learned_attack(tmp_path / "adv_e2.msgpack", geo)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.uniform(-0.2, 0.2, (4, 5, 4)), jnp.float32)
    eps = jnp.array([0.3, 0.9, 1.1, 5.0], jnp.float32)  # nearest in log ε: 0.5 0.5 2 2
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    model = lambda x: victim._actor(x)
    got = np.asarray(both(model, obs, None, eps, keys))
    want_lo = np.asarray(lo(model, obs, None, eps, keys))
    want_hi = np.asarray(hi(model, obs, None, eps, keys))
    np.testing.assert_array_equal(got[:2], want_lo[:2])
    np.testing.assert_array_equal(got[2:], want_hi[2:])
    assert attackers.check(f"learned:{pattern}")
    assert len(adversary.digest(pattern)) == 64
    with pytest.raises(FileNotFoundError, match="no adversary matches"):
        adversary.expand(str(tmp_path / "none_e{eps}.msgpack"))


def test_the_adversary_trains_against_the_shielded_agent(victim):
    """Behind the shield the victim's actions in training are the shield's on what it
    received: the env's actions equal ``shield.act`` of the perturbed observation."""
    cfg = adversary.AdversaryConfig(eps=1.0, shield=1.09)
    dec = cfg.decision(envs.PAPER_SCENARIO)
    assert isinstance(dec, shield.Shield) and dec.r == 1.09
    real = cfg.realiser(envs.PAPER_SCENARIO)
    sent = []

    class Env:
        num_envs = 4

        def reset(self):
            return obs

        def step(self, action):
            sent.append(np.asarray(action))
            return obs, np.ones(4, np.float32), np.zeros(4, bool), np.zeros(4, bool), {
                "crashed": np.zeros(4, bool), "speed": np.zeros(4, np.float32)}

        def close(self):
            pass

    with envs.VecEnv("envpool", 4, 7) as e:
        obs = e.reset()
    venv = adversary.VictimEnv(Env(), victim, 1.0, real, 5.0, decision=dec)
    venv.reset()
    raw = np.random.default_rng(1).normal(0, 2, (4, 20)).astype(np.float32)
    venv.step(raw)
    x = np.asarray(adversary.perturb(jnp.asarray(raw), jnp.asarray(obs),
                                     jnp.full((4,), 1.0), real.geometry))
    agent = np.asarray(victim.act(jnp.asarray(x)))
    np.testing.assert_array_equal(sent[0], dec.act(x, agent))
    with pytest.raises(ValueError, match="shield must be a radius"):
        adversary.AdversaryConfig(shield=-1.0).validate()


def test_the_shield_study_takes_a_learned_adversary_counted_for_every_schedule(tmp_path,
                                                                                victim):
    from jaxguard.studies import shield as shield_study

    with pytest.raises(pipeline.ConfigError, match="learned:PATH"):
        shield_study.ShieldConfig(attackers=("pgd", "nope"))
    with pytest.raises(pipeline.ConfigError, match="no adversary"):
        shield_study.ShieldConfig(attackers=("learned:/nowhere/a.msgpack",))
    _save_tiny(victim, tmp_path / "a", 1.0)
    name = f"learned:{tmp_path / 'a.msgpack'}"
    assert shield_study.ShieldConfig(attackers=("pgd", name)).attackers[1] == name
    res = {"attacked": [
        {"attacker": "pgd", "attack": "speed", "eps": 1.0, "r": 1.09,
         "crash": {"rate": 0.1, "ci95": [0.0, 0.2]}},
        {"attacker": "pgd", "attack": "lane_change", "eps": 1.0, "r": 1.09,
         "crash": {"rate": 0.05, "ci95": [0.0, 0.1]}},
        {"attacker": name, "attack": name, "eps": 1.0, "r": 1.09,
         "crash": {"rate": 0.08, "ci95": [0.0, 0.2]}}]}
    got = {r["schedule"]: r for r in shield_study.strongest(res)}
    assert set(got) == {"speed", "lane_change"}  # the learned one is no schedule of its own
    assert got["speed"]["which"] == "pgd" and got["lane_change"]["which"] == name


def test_the_certified_guard_ends_the_adversarys_drive_as_a_stop(victim):
    """Behind the certified guard a stopping row's step is void: its drive ends there (the
    slot's next drive begins, as the failsafe's would), the adversary's episode terminates
    with minus the drive's remaining steps and no crash; the other rows step as without the
    guard; the guard's stops are the steps certified below r."""
    cfg = adversary.AdversaryConfig(eps=1.0, certified_r=0.5, smoothing_n0=8, smoothing_n=64)
    dec = cfg.decision(envs.PAPER_SCENARIO)
    assert (dec.sigma, dec.n0, dec.n) == (0.5, 8, 64)
    real = cfg.realiser(envs.PAPER_SCENARIO)
    plan = {2: np.array([True, False, False, False]), 3: np.array([True, False, True, False])}
    t = {"now": 0}

    def stops(extras):
        assert extras["top_count"].shape == (4,)
        t["now"] += 1
        return plan.get(t["now"] - 1, np.zeros(4, bool))

    raw = np.random.default_rng(1).normal(0, 1, (4, 20)).astype(np.float32)
    T = envs.PAPER_SCENARIO.max_steps
    with envs.VecEnv("envpool", 4, 7) as guarded, envs.VecEnv("envpool", 4, 7) as bare, \
            envs.VecEnv("envpool", 4, 7) as ref:
        g = adversary.VictimEnv(guarded, victim, 1.0, real, 5.0, decision=dec, stops=stops)
        b = adversary.VictimEnv(bare, victim, 1.0, real, 5.0, decision=dec)
        g.reset(), b.reset()
        ref.reset()
        for step in range(4):
            og, ag, tg, _, ig = g.step(raw)
            ob, ab, *_ = b.step(raw)
            stop = plan.get(step, np.zeros(4, bool))
            np.testing.assert_array_equal(ig["stopped"], stop)
            live = ~stop & (step < 2 or np.array([False, True, True, True]))
            np.testing.assert_array_equal(og[live], ob[live])
            np.testing.assert_array_equal(ag[live], ab[live])
            assert tg[stop].all() and not ig["crashed"][stop].any()
            if step == 2:  # row 0 stops after driving two steps; it starts its next drive
                ref.step(np.full(4, envs.IDLE))
                first = ref.reset_slots(np.array([True, False, False, False]))
                np.testing.assert_array_equal(og[0], first[0])
                assert ag[0] == -(T - 2)
            if step == 3:  # row 0 stops again at its new drive's first step, row 2 at its 4th
                assert ag[0] == -T and ag[2] == -(T - 3)
    R = smoothing.radii(np.array([[64], [60], [40]]), 64, 0.001, 0.5)[:, 0]
    np.testing.assert_array_equal(cfg.stops({"top_count": np.array([64, 60, 40])}), R < 0.5)
    rec = {"crashed": np.array([1, 1, 0]), "top_count_seq": np.array(
        [[64, 64, np.nan], [64, 30, 64], [64, 64, 64]], np.float64)}
    np.testing.assert_array_equal(cfg.guarded_crashes(rec), [True, False, False])
    assert adversary.AdversaryConfig().stops({}) is None
    for bad, match in (({"certified_r": 0.0}, "certified_r must be a radius"),
                       ({"certified_r": 1.0, "shield": 1.0}, "one defence"),
                       ({"certified_r": 1.0, "smoothing_n": 0}, "smoothing_n must be"),
                       ({"certified_r": 1.0, "smoothing_beta": 1.5}, "smoothing_beta"),
                       # 256 draws certify at most 0.966 (sigma 0.5): every drive would stop
                       ({"certified_r": 1.09}, "beyond the largest radius 256 draws")):
        with pytest.raises(ValueError, match=match):
            adversary.AdversaryConfig(**bad).validate()
