"""The learned adversary (jaxguard.adversary): its perturbation stays in the threat set and
reaches all of it, its Gaussian head's density is the textbook one, PPO trains it on a probe
where the victim crashes when pushed to FASTER, and its checkpoint round-trips and runs as
``learned:PATH`` in the rollouts and the command line."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxguard import adversary, attacked_rollouts, attackers, attacks, envs, threats
from jaxguard import policy as policy_lib
from jaxguard.studies import cache as cache_lib
from tests.probe_envs import ProbeEnv


def _scene(rng, n):
    x0 = np.zeros((n, 5, 4), np.float32)
    x0[:, :3] = rng.uniform(-0.2, 0.2, (n, 3, 4))  # the ego and two others; two rows absent
    return x0


def test_perturb_stays_in_the_perception_set_and_reaches_every_point_of_it():
    scn = envs.PAPER_SCENARIO
    geo = threats.get("perception").on(scn)
    scale = np.asarray(threats.scenario_scale(scn))
    rng = np.random.default_rng(0)
    x0 = _scene(rng, 64)
    eps = np.full(64, 1.5, np.float32)
    raw = rng.normal(0, 3, (64, 20)).astype(np.float32)
    x = np.asarray(adversary.perturb(jnp.asarray(raw), jnp.asarray(x0), jnp.asarray(eps), geo))
    u = (x - x0) * scale
    assert np.all(np.sqrt((u ** 2).sum((1, 2))) <= 1.5 * (1 + 1e-5))
    touched = np.zeros((5, 4), bool)
    touched[1:3] = True
    assert np.all(x[:, ~touched] == x0[:, ~touched])  # the ego and the absent rows
    assert np.abs(u[:, touched]).max() > 0.5
    # a point inside the set: raw = atanh(u / ε) on the touched entries gives it exactly
    want = np.zeros((64, 5, 4), np.float32)
    d = rng.normal(size=(64, 2, 4))
    d *= (rng.uniform(0.1, 0.9, (64, 1, 1)) * 1.5 / np.sqrt((d ** 2).sum((1, 2), keepdims=True)))
    want[:, 1:3] = d
    raw = np.arctanh(want / 1.5).reshape(64, 20).astype(np.float32)
    x = np.asarray(adversary.perturb(jnp.asarray(raw), jnp.asarray(x0), jnp.asarray(eps), geo))
    np.testing.assert_allclose((x - x0) * scale, want, atol=1e-4)


def test_perturb_in_the_paper_threat_model_is_the_normalised_l2_ball():
    rng = np.random.default_rng(1)
    x0 = jnp.asarray(_scene(rng, 32))
    raw = jnp.asarray(rng.normal(0, 3, (32, 20)), jnp.float32)
    eps = jnp.full((32,), 0.1, jnp.float32)
    x = np.asarray(adversary.perturb(raw, x0, eps, None))
    n = np.sqrt(((x - np.asarray(x0)) ** 2).sum((1, 2)))
    assert np.all(n <= 0.1 * (1 + 1e-5)) and np.all(n > 0.09)  # tanh ≈ ±1: on the sphere
    assert x.min() >= -1 and x.max() <= 1


def test_gaussian_head_density_and_entropy_are_the_textbook_ones():
    rng = np.random.default_rng(2)
    a, mean = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    log_std = rng.normal(0, 0.3, 3)
    got = adversary.gaussian_logp(jnp.asarray(a), jnp.asarray(mean), jnp.asarray(log_std))
    want = stats.norm.logpdf(a, mean, np.exp(log_std)).sum(-1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
    np.testing.assert_allclose(float(adversary.gaussian_entropy(jnp.asarray(log_std))),
                               stats.norm.entropy(0, np.exp(log_std)).sum(), rtol=1e-5)


class _FasterCrashes(ProbeEnv):
    """A one-step bandit over real scenes where the victim crashes iff it takes FASTER."""

    def step(self, action):
        out = super().step(action)
        out[4]["crashed"] = out[2] & (np.asarray(action) == envs.FASTER)
        return out


@pytest.fixture(scope="module")
def victim():
    return policy_lib.load_policy("shipped")


@pytest.fixture(scope="module")
def scenes(victim):
    with envs.VecEnv("envpool", 8, 123) as e:
        obs = [e.reset()] + [e.step(np.full(8, envs.IDLE))[0] for _ in range(3)]
    obs = np.concatenate(obs)
    return obs[np.asarray(victim.act(obs)) != envs.FASTER]  # none goes FASTER clean


@pytest.mark.slow
def test_ppo_trains_the_adversary_to_push_the_victim_where_it_crashes(victim, scenes):
    env = _FasterCrashes(16, lambda rng, n, t: scenes[rng.integers(0, len(scenes), n)],
                         lambda o, a, t: np.ones(len(a)), horizon=1)
    cfg = adversary.AdversaryConfig(eps=0.3, threat="paper", total_steps=16 * 16 * 30,
                                    num_envs=16, num_steps=16, lr=1e-3)
    params, hist = adversary.train(cfg, victim=victim, env=env, progress=False)
    first = hist[0]["victim_crash_rate"]
    assert hist[-1]["victim_crash_rate"] > first + 0.3
    # the deterministic adversary (its mean action) sends most scenes to FASTER
    adv = adversary.Adversary(params, {"dim": 20, "config": {"hidden": cfg.hidden}})
    obs = jnp.asarray(scenes)
    x = adversary.perturb(adv.raw(obs), obs, jnp.full((len(scenes),), 0.3), None)
    assert float(np.mean(np.asarray(victim.act(x)) == envs.FASTER)) > 0.7


@pytest.fixture(scope="module")
def saved(tmp_path_factory, victim):
    out = tmp_path_factory.mktemp("adv") / "shipped_e0.5"
    params, _ = adversary.train(
        adversary.AdversaryConfig(eps=0.5, total_steps=1024, num_envs=8, num_steps=64,
                                  minibatches=2), out, victim=victim, progress=False)
    return out, params


def test_checkpoint_round_trips_and_records_what_made_it(saved, victim):
    out, params = saved
    mp, js = adversary.checkpoint_paths(out)
    assert mp.name == "shipped_e0.5.msgpack" and js.name == "shipped_e0.5.json"
    meta = json.loads(js.read_text())
    assert meta["format"] == adversary.FORMAT and meta["eps"] == 0.5
    assert meta["victim_sha256"] == policy_lib.policy_sha256("shipped")
    assert meta["train_seeds"] == [[50_000_000, 50_000_008]]
    adv = adversary.load(mp)
    obs = jnp.asarray(_scene(np.random.default_rng(3), 4))
    np.testing.assert_array_equal(np.asarray(adv.raw(obs)), np.asarray(
        adversary.Adversary(params, meta).raw(obs)))


def test_load_refuses_what_is_not_an_adversary(tmp_path):
    with pytest.raises(FileNotFoundError, match="train_adversary"):
        adversary.load(tmp_path / "none")
    (tmp_path / "p.msgpack").write_bytes(b"")
    (tmp_path / "p.json").write_text(json.dumps({"format": "jaxguard-policy/1"}))
    with pytest.raises(ValueError, match="not a jaxguard adversary"):
        adversary.load(tmp_path / "p")


def test_learned_attack_runs_in_the_rollouts_within_its_budget(saved, victim):
    out, _ = saved
    name = f"learned:{out}.msgpack"
    geo = threats.get("perception").on(envs.PAPER_SCENARIO)
    attack = attackers.make(name, victim, geometry=geo)
    assert attack is adversary.learned_attack(f"{out}.msgpack", geo)  # memoised: one compile
    (rec,) = attacked_rollouts.run_conditions(victim, [attacked_rollouts.Condition(name, 0.5)], 8,
                                              slots=8,
                                              seed=seeds_first(), attack=attack, keep_hidden=True)
    assert np.all(np.isnan(rec["target_frac"]))  # no schedule's target
    scale = np.asarray(threats.scenario_scale(envs.PAPER_SCENARIO))
    u = rec["delta_sample"] * scale
    assert np.all(np.sqrt((u ** 2).sum((1, 2))) <= 0.5 * (1 + 1e-4))
    assert attacks.check_attack(name, attacks.NAMED) == name
    with pytest.raises(ValueError, match="learned:PATH"):
        attacks.check_attack("learned", attacks.NAMED)
    with pytest.raises(FileNotFoundError):
        attackers.check("learned:/nowhere/adv.msgpack")


def seeds_first():
    from jaxguard import seeds

    return seeds.STREAMS["evaluation"]


def test_stage_files_of_a_learned_attack_are_one_file_name(tmp_path):
    c = cache_lib.RunCache(tmp_path / "cache", {"a": 1}, what="test")
    p = c.path("group_learned:runs/adv/x.msgpack")
    assert p.parent == tmp_path / "cache" and "/" not in p.name and ":" not in p.name
    assert c.path("breaking_speed@4_lane_change@4").name == "breaking_speed@4_lane_change@4.npz"


def test_a_retrained_adversary_names_new_stages(saved, tmp_path):
    """A study's cached stage of a learned adversary is named by its weights too: the same
    checkpoint gives the same name, one retrained under the same path another (its stale
    records are not read back); a schedule's stage keeps its name."""
    (out, params), name = saved, f"learned:{tmp_path / 'a.msgpack'}"
    for src, suffix in zip(adversary.checkpoint_paths(out), (".msgpack", ".json")):
        (tmp_path / f"a{suffix}").write_bytes(src.read_bytes())
    first = attackers.stage_key(name)
    assert first.startswith(name + "#") and attackers.stage_key(name) == first
    other = jax.tree_util.tree_map(lambda a: a + 1.0, params)
    adversary.save(tmp_path / "a", other, adversary.AdversaryConfig(eps=0.5), victim_sha256=None,
                   history=[], train_seeds=None, dim=20, obs_dim=20)
    assert attackers.stage_key(name) != first
    assert attackers.stage_key("speed") == "speed" and attackers.stage_key("mad") == "mad"


def test_the_command_scans_and_keeps_the_strongest(tmp_path, monkeypatch, capsys):
    from experiments import train_adversary

    rates = iter([0.25, 0.5])
    monkeypatch.setattr(train_adversary, "crash_rate", lambda *a, **k: next(rates))
    out = tmp_path / "a.e1"
    assert train_adversary.main(["--total-steps", "512", "--num-envs", "8", "--minibatches",
                                 "2", "--out", str(out), "--scan", "lr=3e-4,1e-3",
                                 "--no-progress"]) == 0
    scan = json.loads((tmp_path / "a.e1.scan.json").read_text())
    assert scan["tried"] == 2 and scan["kept"] == 1
    assert scan["runs"][1]["scan"] == {"lr": 0.001}
    assert (tmp_path / "a.e1.msgpack").read_bytes() == \
        (tmp_path / "a.e1-scan1.msgpack").read_bytes()
    assert "2 tried" in capsys.readouterr().out


@pytest.mark.parametrize("argv, match", [
    (["--scan", "foo=1"], "unknown field 'foo'"),
    (["--scan", "lr="], "lists no value"),
    (["--eps", "-1"], "eps must be finite and > 0"),
    (["--threat", "nope"], "invalid choice"),
    (["--victim", "/nowhere.msgpack"], "--victim"),
])
def test_the_command_refuses_bad_settings_by_name(tmp_path, capsys, argv, match):
    from experiments import train_adversary

    with pytest.raises(SystemExit) as e:
        train_adversary.main([*argv, "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    assert match in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing written


def test_pa_ad_cross_entropy_actor_is_the_targeted_pgd_for_a_one_hot_director(victim, scenes):
    """A director that points at one action: the CE actor is the paper's targeted PGD to the
    bit (its target policy is one-hot up to round-off, the CE the same loss)."""
    geo = threats.get("perception").on(envs.PAPER_SCENARIO)
    real = adversary.AdversaryConfig(kind="pa_ad").realiser(envs.PAPER_SCENARIO)
    assert real.geometry == geo and real.pgd.relative_step
    n = len(scenes)
    obs, eps = jnp.asarray(scenes), jnp.full((n,), 1.5, jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    model = lambda x: victim._actor(x)
    raw = jnp.tile(jax.nn.one_hot(envs.FASTER, 5) * 20.0, (n, 1))
    got = real(model, raw, obs, eps, keys)
    want = attacks.pgd_attack(real.pgd, geometry=geo)(
        model, obs, jnp.full((n,), envs.FASTER, jnp.int32), eps, keys)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


@pytest.mark.slow
def test_ppo_trains_the_pa_ad_director_to_the_action_that_crashes(victim, scenes):
    env = _FasterCrashes(16, lambda rng, n, t: scenes[rng.integers(0, len(scenes), n)],
                         lambda o, a, t: np.ones(len(a)), horizon=1)
    cfg = adversary.AdversaryConfig(kind="pa_ad", eps=1.5, total_steps=16 * 16 * 40,
                                    num_envs=16, num_steps=16, lr=1e-3)
    params, hist = adversary.train(cfg, victim=victim, env=env, progress=False)
    assert hist[-1]["victim_crash_rate"] > hist[0]["victim_crash_rate"] + 0.15
    # its mean action points at FASTER on most scenes
    adv = adversary.Adversary(params, {"dim": 5, "config": {"hidden": cfg.hidden}})
    assert float(np.mean(np.argmax(np.asarray(adv.raw(jnp.asarray(scenes))), -1)
                         == envs.FASTER)) > 0.6
