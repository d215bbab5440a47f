"""Threat models (jaxguard/threats.py): the paper's is PGD's own path, the projection lands on
the threat set, PGD in world units touches only what it may, the world scale is highway-env's
own, and bad threat models are refused by name."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguard
from jaxguard import attacked_rollouts, attacks, envs, files, threats

TOL = 1e-4
"""World units the float32 observation cannot resolve: its step near 0.5 is 2**-24, ×200 m."""


def _rows(seed=0, n=64):
    """Random observations in the box, some vehicles absent (all-zero rows)."""
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-0.5, 0.5, (n, 5, 4)).astype(np.float32)
    x0[rng.random((n, 5)) < 0.3] = 0.0
    return jnp.asarray(x0)


def test_the_paper_threat_model_is_pgds_own_path():
    """``paper`` has no geometry: the attacker it builds is the paper's attacker object itself
    (its bits are the loop's, Foolbox-exact: tests/test_attacks.py)."""
    assert threats.get("paper").geometry() is None and threats.PAPER.is_paper
    assert threats.PAPER.units == "normalised"
    cfg = attacks.PGDConfig()
    assert attacks.pgd_attack(cfg, geometry=threats.PAPER.geometry()) is attacks.pgd_attack(cfg)


@pytest.mark.parametrize("threat", [
    threats.PERCEPTION, threats.LOCALISATION,
    threats.ThreatModel("per_vehicle", rows="others", norm="vehicle", present_only=True),
    threats.ThreatModel("box_xy", features=("x", "y"), norm="box"),
    threats.ThreatModel("normalised_others", rows="others", world=False),
])
def test_projection_lands_on_the_threat_set(threat):
    """For random points: the projected change is within the budget in the threat model's norm
    and units, every untouched entry (rows, features, absent vehicles) is x0's to the bit, and
    a point already inside keeps its touched entries (up to round-off)."""
    geo = threat.geometry(threats.world_scale(4))
    x0 = _rows(1)
    rng = np.random.default_rng(2)
    x = x0 + jnp.asarray(rng.normal(0, 0.2, x0.shape).astype(np.float32))
    eps = jnp.asarray(rng.uniform(0.1, 5.0, len(x0)).astype(np.float32))
    p = threats.project(geo, x0, x, eps)
    assert np.all(np.asarray(threats.size(geo, p - x0)) <= np.asarray(eps) * (1 + 1e-5) + TOL)
    touched = np.asarray(geo.entries(x0)) > 0
    np.testing.assert_array_equal(np.asarray(p)[~touched], np.asarray(x0)[~touched])
    assert touched.any()
    if threat.present_only:  # absent rows stay zero
        absent = ~np.asarray(jnp.any(x0 != 0, axis=-1))
        assert absent.any() and np.all(np.asarray(p)[absent] == 0)
    inside = threats.project(geo, x0, x0 + 0.5 * (p - x0), eps)
    np.testing.assert_allclose(np.asarray(inside), np.asarray(x0 + 0.5 * (p - x0)), atol=1e-6)
    # the random start lands there too
    noise = jax.random.normal(jax.random.PRNGKey(0), (len(x0), 22))
    s = threats.start(geo, x0, eps, noise)
    assert np.all(np.asarray(threats.size(geo, s - x0)) <= np.asarray(eps) * (1 + 1e-5) + TOL)
    np.testing.assert_array_equal(np.asarray(s)[~touched], np.asarray(x0)[~touched])


def test_pgd_in_world_units_touches_only_what_it_may():
    """PGD under ``perception`` on real driving states: the ego row and absent vehicles are
    exactly unchanged, the other vehicles' change is within r in metres and m/s, the box holds,
    and a larger budget reaches the target on at least as many states."""
    pol = jaxguard.load_policy()
    (clean,) = attacked_rollouts.run_conditions(pol, [attacked_rollouts.Condition("none", 0.0)], 64,
                                                slots=16,
                                                keep_hidden=True)
    x0 = jnp.asarray(clean["obs_sample"])
    target = jnp.full(len(x0), envs.FASTER, jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(3), len(x0))
    geo = threats.PERCEPTION.geometry()
    attack = attacks.pgd_attack(attacks.PGDConfig(steps=30, step_size=0.1, relative_step=True),
                                geometry=geo)
    rates = []
    for r in (0.3, 3.0):
        x = attacked_rollouts.attack_rows(pol, attack, x0, target, jnp.full(len(x0), r), keys)
        d = np.asarray(x - x0)
        np.testing.assert_array_equal(d[:, 0], 0.0)  # the ego's own state
        absent = ~np.asarray(jnp.any(x0 != 0, axis=-1))
        np.testing.assert_array_equal(np.asarray(x)[absent], 0.0)
        assert np.all(np.asarray(threats.size(geo, x - x0)) <= r * (1 + 1e-5) + TOL)
        assert np.all(np.abs(np.asarray(x)) <= 1.0)
        rates.append(float(np.mean(np.asarray(pol.act(x)) == np.asarray(target))))
    assert rates[1] >= rates[0] and rates[1] > 0


@pytest.mark.highway_env
@pytest.mark.parametrize("env_id,lanes", [("highway-fast-v0", 3), ("highway-v0", 4)])
def test_world_scale_is_highway_envs_own(env_id, lanes):
    """Move a vehicle in the simulator by 1 m along and across the road and speed it up by
    1 m/s: its normalised observation changes by 1 / scale of that feature, on highway-fast's
    3 lanes and highway-v0's 4 (the scale read off the scenario's config)."""
    scn = envs.scenario(env_id)
    scale = threats.scenario_scale(scn)
    assert scale[1] == pytest.approx(4.0 * lanes)
    # a threat model's geometry on that road carries that scale; the paper's has none
    assert threats.PERCEPTION.on(scn).scale == tuple(float(v) for v in scale)
    assert threats.PAPER.on(scn) is None
    env = envs.make_highway(scn)
    try:
        env.reset(seed=3)
        u = env.unwrapped
        obs_type = u.observation_type
        before = np.asarray(obs_type.observe(), np.float64)
        near = min(u.road.vehicles[1:], key=lambda v: np.linalg.norm(v.position
                                                                       - u.vehicle.position))
        near.position = near.position + np.array([1.0, 0.5])
        near.speed = near.speed + 1.0
        after = np.asarray(obs_type.observe(), np.float64)
    finally:
        env.close()
    moved = np.flatnonzero(np.any(np.abs(after - before) > 1e-9, axis=1))
    assert len(moved) == 1 and moved[0] > 0  # one other vehicle's row, not the ego's
    d = (after - before)[moved[0]]
    heading = near.heading
    want = np.array([1.0, 0.5, np.cos(heading), np.sin(heading)]) / scale
    np.testing.assert_allclose(d, want, rtol=1e-4, atol=1e-7)


def test_world_delta_reads_perturbations_in_metres_and_m_per_s():
    """Known perturbations: the ego moved 0.01 in x (2 m) on every state, one other vehicle
    0.02 in vx (1.6 m/s) and another 0.03 in y (0.36 m): per-feature medians of the ego and
    of the largest other vehicle, the shift, and the ego's share of ‖δ‖²; a 4-lane road
    scales y by 16 m; a malformed array is refused."""
    d = np.zeros((3, 5, 4), np.float32)
    d[:, 0, 0] = 0.01
    d[:, 2, 2] = [0.02, 0.02, 0.0]
    d[:, 3, 1] = [0.03, 0.0, 0.0]
    w = threats.world_delta(d)
    assert w["states"] == 3
    assert w["ego"]["x"] == pytest.approx(2.0) and w["ego"]["vx"] == 0.0
    assert w["others_max"]["vx"] == pytest.approx(1.6) and w["others_max"]["y"] == 0.0
    assert w["others_shift_ms"] == pytest.approx(1.6) and w["others_shift_m"] == 0.0
    energy = 3 * 0.01**2 + 2 * 0.02**2 + 0.03**2
    assert w["ego_energy_share"] == pytest.approx(3 * 0.01**2 / energy, rel=1e-5)
    d[:, 3, 1] = 0.03  # on every state now: 0.36 m on 3 lanes, 0.48 m on 4
    assert threats.world_delta(d)["others_max"]["y"] == pytest.approx(0.36)
    assert threats.world_delta(d, threats.world_scale(lanes=4))["others_max"]["y"] == \
        pytest.approx(0.48)
    with pytest.raises(ValueError, match=r"delta must have shape"):
        threats.world_delta(np.zeros((3, 20)))


def test_bad_threat_models_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown threat model 'radar': expected one of paper"):
        threats.get("radar")
    with pytest.raises(ValueError, match="'none' touches nothing"):
        threats.ThreatModel("none", features=())
    with pytest.raises(ValueError, match="rows must be one of all, ego, others, got 'left'"):
        threats.ThreatModel("t", rows="left")
    with pytest.raises(ValueError, match="features must be distinct names from x, y, vx, vy"):
        threats.ThreatModel("t", features=("x", "heading"))
    with pytest.raises(ValueError, match="norm must be one of l2, vehicle, box, got 'linf'"):
        threats.ThreatModel("t", norm="linf")
    with pytest.raises(ValueError, match="a budget must be a finite number >= 0, got -1"):
        threats.check_budget(-1)
    with pytest.raises(ValueError, match="is taken"):
        threats.register(threats.ThreatModel("paper"))
    assert threats.PERCEPTION.units == "m and m/s"
    meta = threats.PERCEPTION.as_dict(threats.world_scale(3))
    assert meta["name"] == "perception" and meta["world_scale"]["y"] == 12.0


def test_the_sweep_runs_under_a_threat_model(tmp_path, capsys):
    """``--threat perception``: the sweep's budgets are metres and m/s on its grid, its
    results name the threat model and its world scale, the report says so, and a larger
    budget crashes at least as often here; an unknown threat model is refused by name, and a
    folder made under another threat model is refused."""

    from helpers import SMALL_CHUNK, cli_fails

    from experiments import sweep as sweep_cli

    small = ["--episodes", "4", "--clean-episodes", "8", "--eps", "0,1,10", "--attacks", "speed", "--slots", "4",
             "--detectors", "none", "--guard-detectors", "none", "--no-progress", *SMALL_CHUNK]
    out = tmp_path / "sw"
    assert sweep_cli.main(small + ["--threat", "perception", "--out", str(out)]) == 0
    res = files.load_results(out / "results.json")
    t = res["meta"]["threat"]
    assert (t["name"], t["units"], t["rows"]) == ("perception", "m and m/s", "others")
    assert t["world_scale"] == {"x": 200.0, "y": 12.0, "vx": 80.0, "vy": 80.0}
    assert res["meta"]["config"]["threat"] == "perception"
    assert res["meta"]["config"]["relative_step"] is True
    rates = {r["eps"]: r["rate"] for r in res["crash_rate"] if r["attack"] == "speed"}
    assert rates[10.0] >= rates[1.0] and rates[10.0] > rates[0.0]
    # the noise control, on by default in world units: the same budgets and scenes
    noise = {r["eps"]: r for r in res["noise_control"]}
    assert set(noise) == {1.0, 10.0} and all(r["episodes"] == 4 for r in noise.values())
    assert res["meta"]["config"]["noise_control"] is True
    report = (out / "REPORT.md").read_text()
    assert "threat model `perception`" in report and "Budgets are in m and m/s" in report
    cli_fails(sweep_cli.main, small + ["--threat", "radar", "--out", str(tmp_path / "x")],
              capsys, "--threat", "'radar'", "'perception'", "'localisation'")
    assert not (tmp_path / "x").exists()
    cli_fails(sweep_cli.main, small + ["--threat", "localisation", "--out", str(out)], capsys,
              "another configuration", "threat")


def test_the_error_envelope_is_the_cited_stacks():
    """A budget in metres and m/s as multiples of the cited stacks' per-vehicle error
    √(mATE² + mAVE²): CenterPoint's 0.288 m and 0.2155 m/s, BEVFormer-Base's 0.6726 m and
    0.3941 m/s (nuScenes val); no multiple for a threat model that is not a perception one."""
    lidar, camera = threats.ENVELOPES
    assert (lidar.translation_m, lidar.velocity_ms) == (0.2880, 0.2155)
    assert (camera.translation_m, camera.velocity_ms) == (0.6726, 0.3941)
    got = threats.envelope_multiples(1.0, threats.PERCEPTION)
    assert got["lidar"] == pytest.approx(1 / np.hypot(0.288, 0.2155))
    assert got["camera"] == pytest.approx(1 / np.hypot(0.6726, 0.3941))
    assert threats.envelope_multiples(1.0, threats.PAPER) is None
    assert threats.envelope_multiples(1.0, threats.LOCALISATION) is None
    assert threats.envelope_multiples(None, threats.PERCEPTION) is None


@pytest.mark.slow
def test_the_security_study_runs_under_a_threat_model(tmp_path):
    """``--threat perception`` on the security study: its budgets are metres and m/s, every
    attacker (the noise control included) stays on the threat set, and its breaking points
    carry the units and, on the curve, the envelope multiples."""

    from experiments import adaptive as adaptive_cli

    toy = ["--detectors", "KNN", "--eps", "0,2,10", "--attacks", "speed", "--rows", "4",
           "--clean-episodes", "12", "--train-samples", "20", "--calibration-episodes", "20", "--fpr", "0.1",
           "--steps", "5", "--restarts", "1", "--lams", "0.3", "--closed-loop-episodes", "2",
           "--closed-loop-eps", "2", "--convergence-eps", "2", "--threat", "perception"]
    out = tmp_path / "sec"
    assert adaptive_cli.main(toy + ["--out", str(out)]) == 0
    res = files.load_results(out / "results.json")
    assert res["meta"]["threat"]["name"] == "perception" and res["meta"]["eps"] == [0, 2, 10]
    assert {r["units"] for r in res["breaking_point"]} == {"m and m/s"}
    for r in res["breaking_point"]:
        assert (r["eps50_envelopes"] is None) == (r.get("eps50_interp") is None)
    # the noise control in the threat's geometry: the ego row and absent vehicles untouched
    from jaxguard.studies import pipeline

    noise = pipeline.noise_in(threats.PERCEPTION.geometry())
    x0 = _rows(4)
    x = noise(None, x0, None, jnp.full(len(x0), 2.0), jax.random.split(jax.random.PRNGKey(0),
                                                                         len(x0)))
    geo = threats.PERCEPTION.geometry()
    np.testing.assert_array_equal(np.asarray(x)[:, 0], np.asarray(x0)[:, 0])
    sizes = np.asarray(threats.size(geo, x - x0))
    inside = (np.all(np.abs(np.asarray(x)) < 1, axis=(1, 2))  # not clipped, someone present
              & np.any(np.asarray(x0)[:, 1:] != 0, axis=(1, 2)))
    assert inside.sum() > len(x0) // 2
    np.testing.assert_allclose(sizes[inside], 2.0, rtol=1e-4)  # exactly 2 m unless clipped
    assert pipeline.noise_in(None) is pipeline.noise_attack


def test_the_defences_study_takes_a_threat_model():
    """``--threat`` on the defences study: budgets in world units by default, every attacker
    built in the threat model's geometry (the paper's attacker with a relative step there),
    the noise control too; the paper's configuration records no threat (earlier folders
    resume); an unknown threat model is refused by name."""
    from jaxguard.studies import defences, pipeline

    cfg = defences.DefencesConfig(threat="perception", progress=False)
    assert cfg.eps == pipeline.WORLD_EPS and cfg.convergence_eps == (1.0, 2.0)
    assert cfg.as_dict()["threat"] == "perception" and "threat" not in \
        defences.DefencesConfig(progress=False).as_dict()
    geo = defences.geometry_of(cfg)
    assert geo == threats.PERCEPTION.geometry(threats.world_scale(3))
    att, hist, desc = defences.paper_attacker(cfg, None, None)
    assert att is attacks.pgd_attack(attacks.PGDConfig(relative_step=True), geometry=geo)
    assert not hist and desc["relative_step"] is True
    assert pipeline.noise_in(defences.geometry_of(cfg)) is not pipeline.noise_attack
    assert defences.geometry_of(defences.DefencesConfig(progress=False)) is None
    with pytest.raises(ValueError, match="threat 'radar': expected one of paper"):
        defences.DefencesConfig(threat="radar")
